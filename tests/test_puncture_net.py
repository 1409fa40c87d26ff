"""Recurrent puncture network (paper: puncture detection): shapes, loss, streaming step, one training step."""

import torch

from rvc.perception.puncture_net import CROP, PunctureNet, puncture_loss


def test_shapes_and_reconstruction_only_when_asked():
    net = PunctureNet().eval()
    clips = torch.rand(2, 3, 3, CROP, CROP)
    with torch.no_grad():
        logits = net(clips)
        logits2, recon = net(clips, reconstruct=True)
    assert logits.shape == (2, 3) and recon.shape == clips.shape
    assert torch.allclose(logits, logits2)


def test_streaming_steps_match_the_sequence_forward():
    torch.manual_seed(0)
    net = PunctureNet().eval()
    clips = torch.rand(1, 4, 3, CROP, CROP)
    with torch.no_grad():
        full = torch.sigmoid(net(clips))[0]
    hidden, probs = None, []
    for k in range(4):
        p, hidden = net.step(clips[:, k], hidden)
        probs.append(float(p))
    assert torch.allclose(full, torch.tensor(probs), atol=1e-5)


def test_one_training_step_runs_and_lowers_its_loss():
    torch.manual_seed(0)
    net = PunctureNet()
    clips = torch.rand(2, 3, 3, CROP, CROP)
    labels = torch.tensor([[0, 0, 1], [0, 0, 0]])
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    losses = []
    for _ in range(3):
        logits, recon = net(clips, reconstruct=True)
        loss = puncture_loss(logits, labels, recon, clips)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]
