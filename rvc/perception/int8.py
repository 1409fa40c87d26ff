"""Post-training int8 quantisation of the ResNet-18 networks for the CPU (issue 3, part 6:
perception at camera rate on a CPU).

Static quantisation with PyTorch's FX workflow (``torch.ao.quantization``, the x86 backend:
per-channel int8 weights, activations calibrated by histogram).  The shipped float weights stay
the networks; a calibration adds only each activation's measured range, taken on frames the
simulator renders from training seeds (``rvc quantize``) and saved as a tensors-only file beside
the weights (``models/*.int8.pt``, loaded with ``weights_only``).  Opt-in (``--int8``): a
missing, damaged or stale ranges file is a :class:`~rvc.perception.weights.WeightsError` that
says to rerun ``rvc quantize``.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Iterable
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from rvc.perception.weights import WeightsError, load_tensors, save_tensors

ENGINE = "x86"
OBSERVER = "activation_post_process"
CHECKSUM = "weights_checksum"  # of the float weights calibrated: ranges are not reused for retrained weights
PROFILED_RUNS = 3  # runs on the example that fix the shape TorchScript optimises the frozen network for


@contextmanager
def _fx_quantization():
    """``(get_default_qconfig_mapping, prepare_fx, convert_fx)``, quietly: PyTorch marks this
    workflow deprecated (in favour of the separate torchao package) but ships and runs it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", UserWarning)
        from torch.ao.quantization import get_default_qconfig_mapping
        from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

        yield get_default_qconfig_mapping, prepare_fx, convert_fx


def int8_supported() -> bool:
    """Whether this PyTorch build has the FX workflow and the x86 quantised kernels."""
    try:
        with _fx_quantization():
            pass
    except ImportError:
        return False
    return ENGINE in torch.backends.quantized.supported_engines


def ranges_path(weights: Path) -> Path:
    """Where the activation ranges of ``weights`` live: ``tip_net.pt`` -> ``tip_net.int8.pt``."""
    weights = Path(weights)
    return weights.with_name(weights.stem + ".int8.pt")


def _prepared(net: nn.Module) -> nn.Module:
    torch.backends.quantized.engine = ENGINE
    with _fx_quantization() as (qconfig_mapping, prepare_fx, _):
        return prepare_fx(copy.deepcopy(net).eval(), qconfig_mapping(ENGINE), example_inputs=(torch.zeros(1, 3, 64, 64),))


@torch.inference_mode()
def calibrate(net: nn.Module, inputs: Iterable[torch.Tensor]) -> dict[str, torch.Tensor]:
    """The activation ranges (observer state) of ``net`` over ``inputs`` (float RGB in [0, 1])."""
    prepared = _prepared(net)
    n = 0
    for x in inputs:
        prepared(x)
        n += 1
    if n == 0:
        raise ValueError("calibration needs at least one input")
    return {**{k: v.clone() for k, v in prepared.state_dict().items() if OBSERVER in k}, CHECKSUM: _checksum(net)}


def _checksum(net: nn.Module) -> torch.Tensor:
    """A fingerprint of the float weights (float64 sums of their values and magnitudes)."""
    vals = [v.double() for v in net.state_dict().values() if v.is_floating_point()]
    return torch.stack([sum(v.sum() for v in vals), sum(v.abs().sum() for v in vals)])


def save_ranges(ranges: dict[str, torch.Tensor], path: Path) -> None:
    save_tensors(ranges, path)


def quantized(net: nn.Module, ranges_file: Path, example: torch.Tensor) -> nn.Module:
    """``net`` quantised to int8 with the activation ranges in ``ranges_file`` (:func:`converted`), traced
    on ``example`` (an input of the shape it will run most) and frozen by TorchScript: the same kernels in
    the same order, bit for bit, without the Python of the FX graph between them (session 41, one thread,
    interleaved: a 128 px crop in 0.79 of the FX graph's time, outputs equal on crops and whole frames)."""
    graph = converted(net, ranges_file)
    with warnings.catch_warnings(), torch.inference_mode():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", FutureWarning)  # TorchScript is marked deprecated but ships and runs
        frozen = torch.jit.freeze(torch.jit.trace(graph.eval(), example, check_trace=False))
        # TorchScript optimises the graph for the shape of its first runs and takes a slower path for any
        # other: a whole frame first, the crops then ran in 12 ms instead of 4.4 (session 41)
        for _ in range(PROFILED_RUNS):
            frozen(example)
    return frozen


def converted(net: nn.Module, ranges_file: Path) -> torch.fx.GraphModule:
    """``net`` converted to int8 by the FX workflow with the activation ranges in ``ranges_file``."""
    prepared = _prepared(net)
    want = {k for k in prepared.state_dict() if OBSERVER in k}
    if not Path(ranges_file).is_file():
        raise WeightsError(f"int8 ranges file not found: {ranges_file} (calibrate it with `rvc quantize`)")
    ranges = load_tensors(ranges_file)
    checksum = ranges.pop(CHECKSUM, None)
    if set(ranges) != want:
        raise WeightsError(f"int8 ranges file {ranges_file} does not fit {type(net).__name__}: "
                           f"{len(set(ranges) & want)} of {len(want)} observers match (rerun `rvc quantize`)")
    if checksum is None or not torch.allclose(checksum, _checksum(net), rtol=1e-9, atol=0.0):
        raise WeightsError(f"int8 ranges file {ranges_file} was calibrated for other weights than these "
                           f"{type(net).__name__} ones (retrained?): rerun `rvc quantize`")
    prepared.load_state_dict(ranges, strict=False)
    with _fx_quantization() as (_, _, convert_fx):
        graph = convert_fx(prepared)
    for node in graph.graph.nodes:
        if node.op == "call_function" and node.target is F.interpolate:
            node.target = _interpolate_through_float
    graph.recompile()
    return graph


def _interpolate_through_float(x: torch.Tensor, *args, **kwargs) -> torch.Tensor:
    """``F.interpolate`` of a quantised tensor computed in float and rounded back to its scale and
    zero point: the quantised kernel's result up to one step of rounding, in a fifth of its time (the x86
    kernel on channels-last maps; session 38, one thread: the tip network's five upsamplings on a 128 px
    crop 1.58 ms against 0.32, the whole network 0.89 of its time on a crop, 0.80 on a whole frame)."""
    if not x.is_quantized:
        return F.interpolate(x, *args, **kwargs)
    y = F.interpolate(x.dequantize(), *args, **kwargs)
    return torch.quantize_per_tensor(y, x.q_scale(), x.q_zero_point(), x.dtype)
