"""Inference copies (issue 3, part 6: real time on a CPU): BatchNorm folded into the convolutions and
channels_last give the same outputs as the networks they were made from."""

import torch
from torch import nn

from rvc.perception.puncture_net import CROP, PunctureNet
from rvc.perception.tip_net import TipNet, for_inference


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
    fast = for_inference(net)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())
    x = torch.rand(2, 3, 160, 192)
    with torch.inference_mode():
        ref, out = net(x), fast(x.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(out, ref, atol=1e-4, rtol=1e-4)
    assert torch.equal(out.flatten(1).argmax(1), ref.flatten(1).argmax(1))


def test_fused_puncture_steps_match_the_original():
    torch.manual_seed(0)
    net = _with_trained_norms(PunctureNet())
    fast = net.for_inference()
    frames = torch.rand(3, 1, 3, CROP, CROP)
    h_ref = h_fast = None
    for x in frames:
        p_ref, h_ref = net.step(x, h_ref)
        p_fast, h_fast = fast.step(x, h_fast)
        assert torch.allclose(p_fast, p_ref, atol=1e-5)
        assert torch.allclose(h_fast, h_ref, atol=1e-4)
