"""Inference copies (issue 3, part 6: real time on a CPU): BatchNorm folded into the convolutions,
channels_last and bfloat16 weights give the same outputs as the networks they were made from."""

import pytest
import torch
from torch import nn

from rvc.perception.puncture_net import CROP, PunctureNet
from rvc.perception.tip_net import TipNet, bf16_supported, decode, for_inference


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
def test_bf16_tip_net_finds_the_same_peak():
    """bfloat16 keeps 8 bits of mantissa: the map differs by rounding, its peak (the tip) does not move."""
    torch.manual_seed(0)
    net = _with_trained_norms(TipNet())
    fast = for_inference(net, bf16=True)
    x = torch.rand(2, 3, 128, 128)
    x[:, :, 60:64, 70:74] = 1.0  # a bright spot, so the map has a clear peak
    with torch.inference_mode():
        ref, out = decode(net(x)), decode(fast(x.contiguous(memory_format=torch.channels_last)))
    assert out[0].u == pytest.approx(ref[0].u, abs=0.5) and out[0].v == pytest.approx(ref[0].v, abs=0.5)
