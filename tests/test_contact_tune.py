"""Gamma tuning and scoring of the NCC contact detector on sequences (synthetic curves here)."""

from types import SimpleNamespace

import numpy as np
import pytest

from rvc.perception.contact_tune import first_detection, score, tune_gamma
from rvc.types import Frame


def _seq(n, contact, speed_um=5.0):
    z = -np.arange(n) * speed_um * 1e-6
    frames = [Frame(np.zeros((1, 1, 3), np.uint8), k / 30) for k in range(n)]
    return SimpleNamespace(frames=frames, z_m=z, contact_index=contact, contact_z_m=float(z[contact]))


def test_gamma_clears_every_pre_contact_drop_and_scores_the_overshoot():
    seqs = [_seq(40, 20), _seq(40, 25)]
    curves = [np.r_[np.full(20, 0.03), np.linspace(0.03, 0.4, 20)], np.r_[np.full(25, 0.06), np.linspace(0.06, 0.3, 15)]]
    gamma = tune_gamma(curves, seqs)
    assert abs(gamma - 0.07) < 1e-9
    r = score(curves, seqs, gamma)
    assert r["detected"] == 2 and r["early"] == 0 and r["missed"] == 0
    k = first_detection(curves[0], gamma)
    assert r["overshoot_um"]["max"] >= (k - 20) * 5.0 - 1e-6
    late = score(curves, seqs, 0.35)
    assert late["missed"] == 1 and late["detected"] == 1
    early = score(curves, seqs, 0.05)
    assert early["early"] == 1


class _SlidingTip:
    """Tip estimates that stay put while the needle descends and slide 0.4 px per frame after ``contact``."""

    def __init__(self, contact):
        self.contact, self.k = contact, 0

    def reset(self):
        self.k = 0

    def detect(self, frame):
        from rvc.types import TipEstimate

        u = 300.0 + 0.4 * max(self.k - self.contact, 0)
        self.k += 1
        return TipEstimate(u, 200.0, 0.9, frame.t)


def test_tip_slide_cue_is_scored_in_micrometres_past_the_true_contact():
    from rvc.perception.contact_tune import score_detections, slide_detection

    seqs = [_seq(60, 30)]
    k = slide_detection(seqs[0], _SlidingTip(30), threshold_px=2.5)
    assert k is not None and 30 < k <= 30 + 14  # 2.5 px at 0.4 px per frame, plus the medians' lag
    r = score_detections([k], seqs)
    assert r["detected"] == 1 and r["overshoot_um"]["max"] == pytest.approx((k - 30) * 5.0)
    assert score_detections([None, 10], [seqs[0], _seq(40, 20)])["missed"] == 1
