"""Where the networks run: the CPU or a CUDA GPU.

``auto`` (the default everywhere) takes the first CUDA GPU when this PyTorch
build sees one and the CPU otherwise, so the same commands run in real time on
a CPU and faster on a GPU.  Asking for a GPU that is not there is an error that
says so; nothing falls back silently.
"""

from __future__ import annotations

import re

import torch

DEVICES = ("auto", "cpu", "cuda", "cuda:N")


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (or a :class:`torch.device`) as a checked device."""
    if isinstance(name, torch.device):
        name = str(name)
    name = "auto" if name is None else str(name).strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if not re.fullmatch(r"cuda(:\d+)?", name):
        raise ValueError(f"unknown device {name!r}: expected one of {', '.join(DEVICES)}")
    if not torch.cuda.is_available():
        raise RuntimeError(f"device {name!r} asked for, but this PyTorch build sees no CUDA GPU "
                           "(torch.cuda.is_available() is False): use --device cpu or auto")
    device = torch.device(name)
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise RuntimeError(f"device {name!r} asked for, but only {torch.cuda.device_count()} CUDA GPU(s) are visible")
    return device


def describe(device: torch.device) -> str:
    """``cpu`` or ``cuda:0 (NVIDIA H100 ...)`` for logs and benchmark files."""
    if device.type != "cuda":
        return device.type
    index = torch.cuda.current_device() if device.index is None else device.index
    return f"cuda:{index} ({torch.cuda.get_device_name(index)})"


def limit_threads(n: int) -> None:
    """At most ``n`` threads for PyTorch and for OpenCV in this process: campaign processes that share
    the cores (``--jobs``) would otherwise each start a pool as wide as the machine (session 29: with
    OpenCV's pool at one thread a two-eye campaign ran 4.7 % faster, median of four pairs, outcomes
    bit-identical; the microscope's codec then codes both halves of a frame in line, not in a thread of
    its own: 6 % less wall time over four more pairs, frames bit-identical)."""
    import cv2

    torch.set_num_threads(n)
    cv2.setNumThreads(n)
