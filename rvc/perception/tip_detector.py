"""Run-time needle-tip detection at camera rate (paper: needle tip detection).

The tip network is fully convolutional: it tracks the tip on a small crop
around the last estimate, and re-acquires it on the whole frame when the
confidence falls below ``reacquire_below`` (or there is no estimate yet).

With the needle on and in the tissue (contact to hold) a second network of
the same design may track it instead (``tissue_weights``): the tip-retreat
puncture cue (:mod:`rvc.perception.tip_motion`) needs a tracker that loses
the tip once it is inside the blood and falls back to where the needle enters
the vein, and a network that sees the dimmed tip there (as a better-trained one
does) blinds it (models/tip_net.md, run 11).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from rvc.perception.device import resolve_device
from rvc.perception.int8 import int8_supported, quantized, ranges_path
from rvc.perception.tip_net import TipNet, decode, for_inference, image_tensor, inference_bf16
from rvc.perception.weights import load_weights, shared_network
from rvc.types import Frame, TipEstimate

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "models" / "tip_net.pt"
DEFAULT_TISSUE_WEIGHTS = DEFAULT_WEIGHTS.with_name("tip_net_tissue.pt")  # the needle in the tissue (module docstring)


def int8_available(device: torch.device, weights) -> bool:
    """Whether the int8 networks can run for ``weights``: on the CPU, with PyTorch's x86 int8
    kernels, and a ranges file beside each (:func:`~rvc.perception.int8.ranges_path`).  In campaigns
    on an AVX-512 machine the int8 networks did as well as bfloat16 (session 27: 60 / 72 against
    59 / 72 over the paper protocol and eight eyes; held out 1.76 px against 1.74) in 0.4 of the time."""
    return device.type == "cpu" and int8_supported() and all(ranges_path(Path(w)).is_file() for w in weights)


class TipDetector:
    """``roi_px``: side of the tracking crop; 128 keeps the held-out tracking accuracy of 160 (median
    2.35 vs 2.27 px, p95 59 vs 66 px on 300 images tracked from guesses up to 40 px off) at 0.7 of
    its cost, which the 33 ms frame budget needs (issue 3, part 6).  ``int8``: run the network
    quantised with the ranges file beside the weights (:mod:`rvc.perception.int8`), 0.4 of the
    time of bfloat16 (4.3 ms a crop against 11 on one core, session 28), on the CPU only; False: the
    float network (``bf16``: see :func:`~rvc.perception.tip_net.for_inference`), in float32 on a GPU;
    None (the default): int8 where it can run (:func:`int8_available`), float elsewhere.  ``device``: see
    :func:`rvc.perception.device.resolve_device` (default: a CUDA GPU if there is one).
    ``tissue_weights``: the network that tracks the needle on and in the tissue (module docstring;
    None: ``weights`` throughout), loaded and run as ``weights`` is."""

    def __init__(self, weights: Path | None = None, roi_px: int = 128, reacquire_below: float = 0.25,
                 bf16: bool | None = None, int8: bool | None = None, device: str | torch.device | None = None,
                 tissue_weights: Path | None = None):
        if roi_px % 32:
            raise ValueError(f"roi_px must be a multiple of 32, got {roi_px}")
        self.device = resolve_device(device)
        weights = Path(weights or DEFAULT_WEIGHTS)
        if int8 is None:
            int8 = int8_available(self.device, [weights] + ([] if tissue_weights is None else [Path(tissue_weights)]))
        if int8 and self.device.type != "cpu":
            raise ValueError(f"the int8 tip network runs on the CPU only, not on {self.device}: drop int8 or use "
                             "device cpu")
        if int8 and not int8_supported():
            raise RuntimeError("this PyTorch build has no x86 int8 kernels: run the tip network in float")
        self.precision = "int8" if int8 else "bfloat16" if inference_bf16(bf16, self.device) else "float32"
        self.roi_px = roi_px
        self.free_net = self._load(weights, int8, bf16)
        self.tissue_net = self.free_net if tissue_weights is None else self._load(Path(tissue_weights), int8, bf16)
        self.reacquire_below = reacquire_below
        self.last: TipEstimate | None = None

    def _load(self, weights: Path, int8: bool, bf16: bool | None):
        """The network for ``weights``, shared with the other detectors of this process that run it alike."""
        files = [weights, ranges_path(weights)] if int8 else [weights]
        return shared_network(files, ("tip", int8, bf16, str(self.device), self.roi_px),
                              lambda: self._build(weights, int8, bf16))

    def _build(self, weights: Path, int8: bool, bf16: bool | None):
        net = load_weights(TipNet(), weights)
        if not int8:
            return for_inference(net, bf16, self.device)
        # traced on a crop, which also runs first: the x86 engine keeps the convolution path of the first input
        # shape it runs (first run on a whole frame, the FX network then tracked each crop in 10 ms instead of 4,
        # session 28), and TorchScript optimises for it (rvc.perception.int8.quantized)
        return quantized(net, ranges_path(weights),
                         torch.zeros(1, 3, self.roi_px, self.roi_px).contiguous(memory_format=torch.channels_last))

    def reset(self) -> None:
        self.last = None

    @torch.inference_mode()
    def _run(self, image: np.ndarray, x0: int, y0: int, exclude, in_tissue: bool) -> tuple[float, float, float]:
        local = [(u - x0, v - y0, r) for u, v, r in exclude]
        net = self.tissue_net if in_tissue else self.free_net
        d = decode(net(image_tensor(image, self.device)), exclude=local)[0]
        return d.u + x0, d.v + y0, d.confidence

    def acquire(self, frame: Frame, exclude=(), in_tissue: bool = False) -> TipEstimate:
        """Search the whole frame (``in_tissue``: with the tissue network)."""
        u, v, c = self._run(frame.image, 0, 0, exclude, in_tissue)
        self.last = TipEstimate(u, v, c, frame.t)
        return self.last

    def track(self, frame: Frame, around: tuple[float, float], exclude=(), in_tissue: bool = False) -> TipEstimate:
        """Search a crop centred on ``around`` (``in_tissue``: with the tissue network)."""
        h, w = frame.image.shape[:2]
        r = self.roi_px
        x0 = int(np.clip(round(around[0] - r / 2), 0, w - r))
        y0 = int(np.clip(round(around[1] - r / 2), 0, h - r))
        u, v, c = self._run(frame.image[y0:y0 + r, x0:x0 + r], x0, y0, exclude, in_tissue)
        self.last = TipEstimate(u, v, c, frame.t)
        return self.last

    def detect(self, frame: Frame, exclude=(), in_tissue: bool = False) -> TipEstimate:
        """Track near the last confident tip; re-acquire on the whole frame otherwise.  ``exclude``:
        image discs (u, v, radius) where the tip is not (static look-alikes,
        :mod:`rvc.perception.decoy_watch`); ``in_tissue``: the needle is on or in the tissue (the
        tissue network tracks it, from the same last estimate)."""
        if frame.image.shape != (480, 640, 3) or frame.image.dtype != np.uint8:
            raise ValueError(f"expected a 480x640x3 uint8 frame, got {frame.image.shape} {frame.image.dtype}")
        if self.last is not None and self.last.confidence >= self.reacquire_below:
            est = self.track(frame, (self.last.u, self.last.v), exclude, in_tissue)
            if est.confidence >= self.reacquire_below:
                return est
        return self.acquire(frame, exclude, in_tissue)
