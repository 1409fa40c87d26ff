"""Inference copies (issue 3, part 6: real time on a CPU): BatchNorm folded into the convolutions,
channels_last and bfloat16 weights give the same outputs as the networks they were made from."""

import pytest
import torch
from torch import nn

from rvc.perception.puncture_net import CROP, PunctureNet
from rvc.perception.tip_net import TipNet, bf16_supported, for_inference


def _with_trained_norms(net: nn.Module) -> nn.Module:
    """Non-trivial BatchNorm statistics and affine terms, as after training."""
    g = torch.Generator().manual_seed(0)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            for t, lo, hi in ((m.running_mean, -0.5, 0.5), (m.running_var, 0.5, 2.0), (m.weight, 0.5, 1.5),
                              (m.bias, -0.2, 0.2)):
                t.data.copy_(lo + (hi - lo) * torch.rand(t.shape, generator=g))
    return net.eval()


def test_fused_tip_net_matches_the_original():
    net = _with_trained_norms(TipNet())
    fast = for_inference(net, bf16=False)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())
    x = torch.rand(2, 3, 160, 192)
    with torch.inference_mode():
        ref, out = net(x), fast(x.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(out, ref, atol=1e-4, rtol=1e-4)
    assert torch.equal(out.flatten(1).argmax(1), ref.flatten(1).argmax(1))


def test_fused_puncture_steps_match_the_original():
    torch.manual_seed(0)
    net = _with_trained_norms(PunctureNet())
    fast = net.for_inference(bf16=False)
    frames = torch.rand(3, 1, 3, CROP, CROP)
    h_ref = h_fast = None
    for x in frames:
        p_ref, h_ref = net.step(x, h_ref)
        p_fast, h_fast = fast.step(x, h_fast)
        assert torch.allclose(p_fast, p_ref, atol=1e-5)
        assert torch.allclose(h_fast, h_ref, atol=1e-4)


@pytest.mark.skipif(not bf16_supported(), reason="this CPU has no native bfloat16")
def test_bf16_tip_net_finds_the_same_tip():
    """bfloat16 keeps 8 bits of mantissa: the shipped network's map differs by rounding, the tip it
    finds on held-out frames does not move.  (An untrained network's nearly flat map made a poor
    test: on an AVX-512 BF16 CPU without AMX rounding moved its peak from one end of the crop to
    the other.)"""
    import numpy as np

    from rvc.config import load_scenario
    from rvc.perception.tip_detector import DEFAULT_WEIGHTS, TipDetector
    from rvc.sim.datasets import HELDOUT_SEEDS, tip_samples
    from rvc.types import Frame

    f32, b16 = (TipDetector(DEFAULT_WEIGHTS, bf16=b, int8=False) for b in (False, True))
    assert (f32.precision, b16.precision) == ("float32", "bfloat16")
    for image, (u, v), _ in tip_samples(load_scenario(), 6, HELDOUT_SEEDS, start=5):
        a, b = (d.track(Frame(image, 0.0), (u + 7, v - 5)) for d in (f32, b16))
        assert np.hypot(a.u - b.u, a.v - b.v) < 0.25 and abs(a.confidence - b.confidence) < 0.05, (a, b)


def test_int8_tip_net_follows_the_float_map_and_its_ranges_round_trip(tmp_path):
    from rvc.perception.int8 import calibrate, converted, int8_supported, quantized, save_ranges

    if not int8_supported():
        pytest.skip("this PyTorch build has no x86 quantised kernels")
    torch.manual_seed(0)
    net = _with_trained_norms(TipNet())
    calib = [torch.rand(1, 3, 128, 128) for _ in range(4)]
    path = tmp_path / "tip.int8.pt"
    save_ranges(calibrate(net, calib), path)
    crop = torch.zeros(1, 3, 128, 128).contiguous(memory_format=torch.channels_last)
    q = quantized(net, path, crop)
    x = torch.rand(2, 3, 128, 128)
    with torch.inference_mode():
        ref, out = net(x).flatten(), q(x.contiguous(memory_format=torch.channels_last)).flatten()
        again = quantized(net, path, crop)(x).flatten()
        # the frozen TorchScript graph computes what the FX graph does, bit for bit, at any input shape
        graph = converted(net, path)
        for shape in ((128, 128), (160, 224)):
            y = torch.rand(1, 3, *shape).contiguous(memory_format=torch.channels_last)
            assert torch.equal(q(y), graph(y)), shape
    assert torch.equal(out, again)  # the ranges file alone fixes the int8 network
    assert torch.corrcoef(torch.stack([ref, out]))[0, 1] > 0.95
    from rvc.perception.weights import WeightsError

    retrained = _with_trained_norms(TipNet())
    retrained.head.bias.data += 0.1
    with pytest.raises(WeightsError, match="calibrated for other weights"):
        quantized(retrained, path, crop)


def test_int8_ranges_that_do_not_fit_or_are_damaged_are_clear_errors(tmp_path):
    from rvc.perception.int8 import int8_supported, quantized, save_ranges
    from rvc.perception.weights import WeightsError

    if not int8_supported():
        pytest.skip("this PyTorch build has no x86 quantised kernels")
    net = TipNet().eval()
    wrong = tmp_path / "wrong.int8.pt"
    save_ranges({"activation_post_process_0.min_val": torch.zeros(())}, wrong)
    with pytest.raises(WeightsError, match="does not fit TipNet"):
        quantized(net, wrong, torch.zeros(1, 3, 64, 64))
    bad = tmp_path / "bad.int8.pt"
    bad.write_bytes(b"not a ranges file")
    with pytest.raises(WeightsError, match="corrupt"):
        quantized(net, bad, torch.zeros(1, 3, 64, 64))
    with pytest.raises(WeightsError, match="not found"):
        quantized(net, tmp_path / "missing.int8.pt", torch.zeros(1, 3, 64, 64))


def test_tip_detector_is_int8_where_it_can_run_and_int8_needs_its_ranges(tmp_path):
    from rvc.perception.int8 import int8_supported
    from rvc.perception.tip_detector import DEFAULT_TISSUE_WEIGHTS, DEFAULT_WEIGHTS, TipDetector, int8_available
    from rvc.perception.weights import WeightsError, save_weights

    weights = tmp_path / "tip.pt"
    save_weights(TipNet(), weights)
    assert TipDetector(weights).precision in ("bfloat16", "float32")  # no ranges file beside them: float
    if int8_supported():
        with pytest.raises(WeightsError, match="not found"):
            TipDetector(weights, int8=True)
        assert TipDetector(tissue_weights=DEFAULT_TISSUE_WEIGHTS).precision == "int8"  # the shipped ones have theirs
        assert TipDetector(int8=False).precision in ("bfloat16", "float32")
    assert not int8_available(torch.device("cuda"), [DEFAULT_WEIGHTS])  # CPU kernels only
