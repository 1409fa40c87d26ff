"""Puncture data, training and run-time detector (paper: "Cannulation and Detecting Vein
Puncture"): event truth and label placement, one training step, the detector's 7 Hz
schedule and hidden state, bad inputs and bad weight files."""

import numpy as np
import pytest
import torch

from rvc.config import load_scenario
from rvc.perception.puncture_detector import PunctureDetector, step_period_s
from rvc.perception.puncture_eval import TRACKER_JUMP_P, TRACKER_SCATTER_PX, first_trigger, tracker_jitter
from rvc.perception.puncture_net import CROP, HORIZON, NETWORK_HZ, PunctureNet, crop_around
from rvc.perception.puncture_train import (PunctureEvent, load_puncture_set, sample_clip, train_puncture,
                                           train_puncture_head)
from rvc.perception.tip_net import TipNet
from rvc.perception.weights import WeightsError, load_weights, save_weights
from rvc.sim.sequences import puncture_sequence, write_puncture_set
from rvc.types import Frame


@pytest.fixture(scope="module")
def seq():
    return puncture_sequence(load_scenario(), 0, speed=0.3e-3, randomise=False, post_s=(0.15, 0.15))


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "puncture.pt"
    save_weights(PunctureNet(), path)
    return path


def _event(n=40, tp=0.7, insert_t=0.4, period_s=1 / NETWORK_HZ):
    rng = np.random.default_rng(0)
    return PunctureEvent(rng.integers(0, 255, (n, CROP, CROP, 3), dtype=np.uint8), np.arange(n) / 30.0, tp, insert_t,
                         period_s)


@pytest.mark.slow
def test_puncture_sequence_ends_past_the_true_puncture(seq):
    t = seq.times
    assert np.all(np.diff(t) > 0) and 0 < seq.insert_index < len(t)
    assert not seq.punctured[:seq.insert_index].any()  # lowering never punctures
    first = int(np.argmax(seq.punctured))
    assert seq.punctured[first:].all() and t[first - 1] < seq.puncture_time <= t[first]
    assert t[-1] >= seq.puncture_time + 0.15 - 1 / 30
    assert np.isclose(np.linalg.norm(seq.direction), 1) and seq.direction[2] < 0  # into the eye
    assert seq.kinematic_z_m[-1] < seq.kinematic_z_m[seq.insert_index]


def test_clips_start_anywhere_and_labels_follow_the_puncture_by_one_period():
    ev = _event(n=90, tp=1.8, insert_t=1.2)
    rng = np.random.default_rng(1)
    first_positive = set()
    for _ in range(300):
        idx, y, m = sample_clip(ev, rng)
        assert idx.shape == y.shape == m.shape == (HORIZON,) and np.all(np.diff(idx) >= 0)
        assert m[0] == 1 and np.all(np.diff(m) <= 0)  # masked only past the event's last frame
        steps = np.diff(ev.t[idx[m > 0]])
        assert np.all(np.abs(steps - 1 / NETWORK_HZ) < 1 / 30 + 1e-9)  # 30 Hz -> 7 Hz
        assert ev.t[idx[0]] >= ev.insert_t - 1.0 - 1 / 30
        t = ev.t[idx]
        assert np.array_equal(y, (t >= ev.puncture_time + 1 / NETWORK_HZ - 1e-9) * m)
        if y.any() and t[0] < ev.puncture_time:  # the first positive step: 1-2 network steps after the first showing it
            shows = int(np.argmax(t >= ev.puncture_time))
            assert 1 <= int(np.argmax(y)) - shows <= 2
            first_positive.add(int(np.argmax(y)))
    assert len(first_positive) >= 8  # the event falls anywhere in the clip, not only at its end


def test_clips_of_a_negative_event_are_all_negative_and_slow_events_step_slower():
    rng = np.random.default_rng(2)
    neg = _event(n=120, tp=np.inf, insert_t=1.0)
    for _ in range(50):
        idx, y, m = sample_clip(neg, rng)
        assert not y.any() and m[0] == 1
    slow = _event(n=200, tp=4.0, insert_t=1.2, period_s=step_period_s(25e-6))
    idx, y, m = sample_clip(slow, rng)
    steps = np.diff(slow.t[idx[m > 0]])
    assert np.all(np.abs(steps - 2 / NETWORK_HZ) < 1 / 30 + 1e-9)  # 25 um/s: 3.5 Hz, as the detector steps


@pytest.mark.slow
def test_off_vein_insertion_never_punctures_and_a_free_space_start_touches_later():
    neg = puncture_sequence(load_scenario(), 3, speed=0.1e-3, off_vein=True, travel_m=(60e-6, 60e-6))
    assert not neg.punctured.any() and neg.puncture_time == np.inf
    assert (neg.frames[-1].t - neg.frames[neg.insert_index].t) * 0.1e-3 == pytest.approx(60e-6, abs=5e-6)
    early = puncture_sequence(load_scenario(), 5, speed=0.3e-3, randomise=False, approach_m=(-40e-6, -40e-6))
    assert early.punctured.any() and not early.punctured[:early.insert_index].any()
    assert early.tip_z_m[early.insert_index] == pytest.approx(early.kinematic_z_m[early.insert_index])  # untouched


@pytest.mark.slow
def test_written_event_loads(tmp_path):
    write_puncture_set(load_scenario(), tmp_path, 1, range(10_000, 10_010), log=lambda m: None)
    (ev,) = load_puncture_set(tmp_path)
    assert ev.crops.shape[1:] == (CROP, CROP, 3) and ev.crops.dtype == np.uint8 and len(ev.crops) == len(ev.t)
    assert ev.t[0] < ev.puncture_time < ev.t[-1]


@pytest.mark.slow
def test_one_tiny_training_step_is_finite_and_saves(tmp_path):
    ev = _event()
    np.savez(tmp_path / "event_0000.npz", crops=ev.crops, t=ev.t, puncture_time=ev.puncture_time, insert_index=12)
    out = tmp_path / "p.pt"
    facts = train_puncture(tmp_path, out, steps=1, batch=1, log=lambda m: None)
    assert np.isfinite(facts["final_loss"]) and facts["events"] == 1
    PunctureDetector(out)  # the checkpoint loads


@pytest.mark.slow
def test_head_stage_trains_on_cached_features_with_the_tip_encoder(tmp_path):
    ev = _event(n=20, tp=0.4)
    np.savez(tmp_path / "event_0000.npz", crops=ev.crops, t=ev.t, puncture_time=ev.puncture_time, insert_index=12)
    torch.manual_seed(0)
    tip = TipNet()
    save_weights(tip, tmp_path / "tip.pt")
    out = tmp_path / "p.pt"
    facts = train_puncture_head(tmp_path, out, tmp_path / "tip.pt", steps=3, batch=4, looks=2, log=lambda m: None)
    assert np.isfinite(facts["final_loss"]) and facts["stage"] == "head"
    net = load_weights(PunctureNet(), out)
    tip = load_weights(TipNet(), tmp_path / "tip.pt")  # as saved (half precision), as the head stage read it
    assert torch.equal(net.encoder[4][0].conv1.weight, tip.layer1[0].conv1.weight)  # the frozen tip encoder
    PunctureDetector(out)


def test_scoring_on_a_rendered_set_counts_every_event(weights, tmp_path):
    from rvc.perception.puncture_eval import evaluate_puncture_set

    ev = _event(n=30, tp=0.6)
    np.savez(tmp_path / "event_0001.npz", crops=ev.crops, t=ev.t, puncture_time=ev.puncture_time, insert_index=5,
             speed=1e-4, direction=np.array([0.0, 0.7, -0.7]), release_s=0.2)
    r = evaluate_puncture_set(PunctureDetector(weights, threshold=1e-6, consecutive=1), tmp_path)  # fires at once
    assert r["n"] == 1 and r["early"] == 1 and r["detected"] == 0
    r = evaluate_puncture_set(PunctureDetector(weights, threshold=1 - 1e-9), tmp_path)  # never fires
    assert r["missed"] == 1 and r["speeds"] == "each event's own (0.100-0.100 mm/s)"
    sweep = {(row["threshold"], row["consecutive"]): row for row in r["sweep"]}
    assert len(sweep) == 8 and all(row["detected"] + row["early"] + row["missed"] == 1 for row in sweep.values())
    with pytest.raises(ValueError, match="no event_"):
        evaluate_puncture_set(PunctureDetector(weights), tmp_path / "empty")
    np.savez(tmp_path / "event_0002.npz", crops=ev.crops, t=ev.t, puncture_time=np.inf, insert_index=5,
             speed=1e-4, direction=np.array([0.0, 0.7, -0.7]), release_s=np.nan)  # never punctures
    r = evaluate_puncture_set(PunctureDetector(weights, threshold=1e-6, consecutive=1), tmp_path)
    assert r["n"] == 1 and r["early"] == 1 and r["negatives"] == {"n": 1, "false_fires": 1}
    r = evaluate_puncture_set(PunctureDetector(weights, threshold=1 - 1e-9), tmp_path)
    assert r["missed"] == 1 and r["negatives"] == {"n": 1, "false_fires": 0}
    assert all(row["false_fires"] == 0 for row in r["sweep"] if row["threshold"] == 0.9)
    again = evaluate_puncture_set(PunctureDetector(weights, threshold=1 - 1e-9), tmp_path, jitter_seed=3)
    assert again["negatives"] == r["negatives"] and again["n"] == 1  # crops off the tip, the same events scored


def test_the_tracker_jitter_scatters_like_the_tracker_and_sometimes_jumps():
    off = tracker_jitter(20000, np.random.default_rng(0))
    r = np.hypot(*off.T)
    assert off.shape == (20000, 2) and abs(np.median(np.abs(off)) / 0.6745 - TRACKER_SCATTER_PX) < 0.15
    assert 0.5 * TRACKER_JUMP_P < np.mean(r > 6.0) < TRACKER_JUMP_P  # the doubtful frames' jumps (4-10 px)
    assert np.array_equal(off, tracker_jitter(20000, np.random.default_rng(0)))  # seeded


def test_detector_steps_at_7hz_and_reset_forgets(weights):
    det = PunctureDetector(weights)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(2)]
    t = np.arange(31) / 30.0
    readings = [det.update(Frame(images[k % 2], tk), (320, 240)) for k, tk in enumerate(t)]
    stepped = [k for k, r in enumerate(readings) if r.stepped]
    grid = np.searchsorted(t, np.arange(len(stepped)) / NETWORK_HZ - 1e-6)  # the training clips' rule
    assert stepped == list(grid) and len(stepped) == 8  # 0, 5, 9, 13, 18, 22, 26, 30: 7 Hz from 30 Hz
    assert readings[1].probability == readings[0].probability  # held between steps
    first = readings[0].probability
    assert det.update(Frame(images[0], 1.2), (320, 240)).probability != pytest.approx(first, abs=1e-7)  # state carried
    det.reset()
    assert det.update(Frame(images[0], 2.0), (320, 240)).probability == pytest.approx(first, abs=1e-6)


def test_a_slow_insertion_is_stepped_as_slowly_as_the_training_saw_it(weights):
    """Each network step sees at least the travel it saw in training (0.05 mm/s at 7 Hz)."""
    assert step_period_s(None) == step_period_s(0.05e-3) == step_period_s(0.2e-3) == pytest.approx(1 / NETWORK_HZ)
    assert step_period_s(0.025e-3) == pytest.approx(2 / NETWORK_HZ)
    with pytest.raises(ValueError, match="insertion speed"):
        step_period_s(0.0)
    det = PunctureDetector(weights)
    det.reset(0.025e-3)
    img = np.zeros((480, 640, 3), np.uint8)
    stepped = [k for k in range(31) if det.update(Frame(img, k / 30.0), (320, 240)).stepped]
    assert stepped == [0, 9, 18, 26]  # 3.5 Hz from 30 Hz


def test_detector_probability_is_the_networks_on_the_tip_crop(weights):
    net = load_weights(PunctureNet(), weights)
    img = np.random.default_rng(2).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    x = torch.from_numpy(crop_around(img, (100, 400)).copy()).permute(2, 0, 1)[None].float() / 255.0
    p, _ = net.step(x, None)
    det = PunctureDetector(weights, bf16=False)
    assert det.update(Frame(img, 0.0), (100, 400)).probability == pytest.approx(float(p), abs=1e-4)


def test_detector_latches_after_consecutive_steps(weights):
    det = PunctureDetector(weights, threshold=1e-6, consecutive=2)  # every step is above this threshold
    img = np.zeros((480, 640, 3), np.uint8)
    r0 = det.update(Frame(img, 0.0), (5, 5))
    r1 = det.update(Frame(img, 0.2), (635, 475))  # crops at the corners stay inside the image
    assert not r0.punctured and r1.punctured and det.update(Frame(img, 0.25), (5, 5)).punctured
    assert first_trigger(np.array([0.9, 0.2, 0.6, 0.7]), 0.5, 2) == 3
    assert first_trigger(np.array([0.9, 0.2]), 0.5, 2) is None


def test_bad_inputs_are_named(weights):
    det = PunctureDetector(weights)
    with pytest.raises(ValueError, match="uint8"):
        det.update(Frame(np.zeros((480, 640), np.uint8), 0.0), (1, 1))
    with pytest.raises(ValueError, match="smaller than"):
        det.update(Frame(np.zeros((100, 100, 3), np.uint8), 0.0), (1, 1))
    det.reset()
    det.update(Frame(np.zeros((480, 640, 3), np.uint8), 1.0), (1, 1))
    with pytest.raises(ValueError, match="not after"):
        det.update(Frame(np.zeros((480, 640, 3), np.uint8), 1.0), (1, 1))
    with pytest.raises(ValueError, match="tip pixel"):
        det.update(Frame(np.zeros((480, 640, 3), np.uint8), 2.0), (np.nan, 1))
    with pytest.raises(ValueError, match="threshold"):
        PunctureDetector(weights, threshold=1.5)
    assert crop_around(np.zeros((480, 640, 3), np.uint8), (700, -50)).shape == (CROP, CROP, 3)


def test_missing_or_corrupt_weights_are_clear_errors(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        PunctureDetector(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00 not a weights file")
    with pytest.raises(WeightsError, match="corrupt"):
        PunctureDetector(bad)
    torch.save({"w": torch.zeros(2)}, bad)
    with pytest.raises(WeightsError, match="does not fit"):
        PunctureDetector(bad)


def test_encoder_gradients_through_the_last_steps_only_keep_the_logits():
    torch.manual_seed(0)
    net = PunctureNet().eval()
    clips = torch.rand(1, 3, 3, CROP, CROP, requires_grad=True)
    logits, recon = net(clips, reconstruct=True, grad_steps=1)
    with torch.no_grad():
        assert torch.allclose(logits, net(clips), atol=1e-5) and recon.shape == (1, 1, 3, CROP, CROP)
    logits.sum().backward()
    assert clips.grad[0, :2].abs().sum() == 0 and clips.grad[0, 2].abs().sum() > 0


def test_dataset_command_refuses_a_bad_speed_range_before_rendering(tmp_path, capsys):
    from rvc.cli import main

    assert main(["dataset", "puncture", "--speeds", "0.3", "0.05", "--out", str(tmp_path / "p")]) == 2
    assert "--speeds must be 0 < LO <= HI <= 2 mm/s" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()
