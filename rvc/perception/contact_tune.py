"""Choosing gamma for the NCC contact detector from example contacts, and scoring it
(paper: "gamma was chosen by observing 14 representative vein-contact events";
results: contact overshoot, expected vs actual delay).

A sequence is anything with ``frames`` (Frames from the start of lowering),
``tip_px`` (the ROI centre per frame), ``z_m`` (kinematic tip height per
frame), ``contact_index`` and ``contact_z_m`` (the true first contact).
"""

from __future__ import annotations

import numpy as np

from rvc.perception.contact import NccContactDetector
from rvc.perception.tip_motion import CONTACT_WINDOW_M, UnexplainedTipMotion


def drop_curve(seq, template_px: int, roi_px: int) -> np.ndarray:
    """NCC drop per frame, the template taken on the first frame."""
    det = NccContactDetector(template_px=template_px, roi_px=roi_px)
    det.start(seq.frames[0].image, seq.tip_px[0])
    return np.array([det.update(f.image, c).drop for f, c in zip(seq.frames, seq.tip_px)])


def first_detection(curve: np.ndarray, gamma: float) -> int | None:
    hit = np.flatnonzero(curve >= gamma)
    return int(hit[0]) if hit.size else None


def tune_gamma(curves, sequences, margin: float = 0.01) -> float:
    """The smallest gamma (plus ``margin``) that no example reaches before its true contact."""
    pre = [float(c[1:s.contact_index].max()) if s.contact_index > 1 else 0.0 for c, s in zip(curves, sequences)]
    return max(pre) + margin


def score(curves, sequences, gamma: float) -> dict:
    """Detections, early triggers and overshoot (um of travel past the true contact) at ``gamma``."""
    return {"gamma": gamma, **score_detections([first_detection(c, gamma) for c in curves], sequences)}


def slide_detection(seq, tip_detector, threshold_px: float, across_px: float | None = None) -> int | None:
    """First frame at which the tip-slide cue (rvc.perception.tip_motion; ``across_px``: its test across the
    needle, None: none) fires on ``tip_detector``'s estimates; the sequences only lower along Z, so no XY
    travel is there to explain."""
    cue = UnexplainedTipMotion(threshold_px, window_m=CONTACT_WINDOW_M, across_px=across_px)
    tip_detector.reset()
    heading = None if across_px is None else seq.heading_px
    for i, frame in enumerate(seq.frames):
        if cue.update(tip_detector.detect(frame), [0.0, 0.0, seq.z_m[i]], np.zeros((2, 2)), seq.z_m[0] - seq.z_m[i],
                      heading).fired:
            return i
    return None


def score_detections(firsts, sequences) -> dict:
    """Detections, early triggers and overshoot of a detector that first fired on frame ``firsts[i]`` (or None)."""
    over, delay, early, missed = [], [], 0, 0
    for k, s in zip(firsts, sequences):
        if k is None:
            missed += 1
            continue
        if k < s.contact_index:
            early += 1
            continue
        over.append((s.contact_z_m - s.z_m[k]) * 1e6)
        delay.append(s.frames[k].t - s.frames[s.contact_index].t)
    stats = lambda v: {"mean": float(np.mean(v)), "max": float(np.max(v))} if v else None  # noqa: E731
    return {"n": len(sequences), "detected": len(over), "early": early, "missed": missed,
            "overshoot_um": stats(over), "delay_s": stats(delay)}
