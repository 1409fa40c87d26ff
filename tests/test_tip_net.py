"""Tip network (paper: needle tip detection): shapes, the marginal cross-entropy, decoding, one training step."""

import torch

from rvc.perception.tip_net import TipNet, decode, marginal_logits, tip_loss


def test_output_is_a_single_channel_map_of_the_input_size():
    net = TipNet().eval()
    with torch.no_grad():
        assert net(torch.rand(1, 3, 480, 640)).shape == (1, 480, 640)
        assert net(torch.rand(2, 3, 160, 192)).shape == (2, 160, 192)


def test_loss_is_the_marginal_cross_entropy_and_decode_finds_the_peak():
    logits = torch.full((1, 48, 64), -10.0)
    logits[0, 30, 20] = 10.0
    lu, lv = marginal_logits(logits)
    assert lu.shape == (1, 64) and lv.shape == (1, 48)
    assert int(lu.argmax()) == 20 and int(lv.argmax()) == 30
    good = tip_loss(logits, torch.tensor([20.0]), torch.tensor([30.0]))
    bad = tip_loss(logits, torch.tensor([40.0]), torch.tensor([10.0]))
    assert good < bad
    d = decode(logits)[0]
    assert abs(d.u - 20) < 1e-3 and abs(d.v - 30) < 1e-3 and d.confidence > 0.99
    flat = decode(torch.zeros(1, 48, 64))[0]
    assert flat.confidence < 0.05


def test_one_training_step_reduces_the_loss_on_its_batch():
    torch.manual_seed(0)
    net = TipNet()
    x = torch.rand(2, 3, 64, 64)
    u, v = torch.tensor([10.0, 40.0]), torch.tensor([20.0, 50.0])
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    losses = []
    for _ in range(3):
        loss = tip_loss(net(x), u, v)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]


def test_the_tissue_network_tracks_the_needle_in_the_tissue_from_the_same_estimate(tmp_path):
    """``in_tissue`` switches the detector to its tissue network, which tracks on a crop about
    the free-space network's last estimate (tip_detector module docstring)."""
    import numpy as np

    from rvc.perception.tip_detector import TipDetector
    from rvc.perception.weights import save_weights
    from rvc.types import Frame

    for seed, name in ((0, "free.pt"), (1, "tissue.pt")):
        torch.manual_seed(seed)
        save_weights(TipNet(), tmp_path / name)
    frame = Frame(np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8), 0.0)
    both = TipDetector(tmp_path / "free.pt", reacquire_below=0.0, bf16=False, tissue_weights=tmp_path / "tissue.pt")
    free = TipDetector(tmp_path / "free.pt", reacquire_below=0.0, bf16=False)
    tissue = TipDetector(tmp_path / "tissue.pt", reacquire_below=0.0, bf16=False)
    first, free_first = both.detect(frame), free.acquire(frame)
    assert (first.u, first.v) == (free_first.u, free_first.v)
    inside, want = both.detect(frame, in_tissue=True), tissue.track(frame, (first.u, first.v))
    assert (inside.u, inside.v) == (want.u, want.v)
    free_track = free.track(frame, (first.u, first.v))
    assert (inside.u, inside.v) != (free_track.u, free_track.v)
