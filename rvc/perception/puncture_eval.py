"""Held-out figures of the puncture detector (paper, results: puncture detected, and the
Dz overshoot past the true puncture: mean 11 um, max 26 um; issue targets: every event
detected, no detection before the true puncture).

A sequence is anything with ``frames`` (Frames from the start of lowering),
``tip_px`` (the crop centre per frame), ``insert_index`` (the first frame of the
insertion: the detector is reset there, as it is activated after contact),
``punctured`` (truth per frame), ``puncture_time``, ``speed`` and ``direction``
(insertion along the needle axis), ``kinematic_z_m`` and ``tip_z_m`` per frame
and ``puncture_tip_z_m``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rvc.perception.puncture_detector import PunctureDetector
from rvc.types import Frame

SWEEP_THRESHOLDS = (0.3, 0.5, 0.7, 0.9)
SWEEP_CONSECUTIVE = (1, 2)


def first_trigger(probs: np.ndarray, threshold: float, consecutive: int) -> int | None:
    """Index of the network step at which ``consecutive`` steps in a row reach ``threshold``."""
    run = 0
    for k, p in enumerate(probs):
        run = run + 1 if p >= threshold else 0
        if run >= consecutive:
            return k
    return None


def _stats(v) -> dict | None:
    v = [x for x in v if x is not None]
    return {"mean": float(np.mean(v)), "median": float(np.median(v)), "max": float(np.max(v))} if len(v) else None


def _summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["outcome"] == "detected"]
    return {
        "n": len(rows), "detected": len(ok), "early": sum(r["outcome"] == "early" for r in rows),
        "missed": sum(r["outcome"] == "missed" for r in rows),
        "delay_s": _stats([r["delay_s"] for r in ok]),
        "dz_implied_um": _stats([r["dz_implied_um"] for r in ok]),
        "dz_robot_um": _stats([r["dz_robot_um"] for r in ok]),
        "dz_tip_um": _stats([r["dz_tip_um"] for r in ok]),
    }


def _score(seq, times: np.ndarray, k: int | None) -> dict:
    """Outcome of a detection on frame ``k`` (None: never) of ``seq``."""
    if k is None:
        return {"outcome": "missed"}
    if not seq.punctured[k]:
        return {"outcome": "early", "early_by_s": float(seq.puncture_time - times[k])}
    delay = float(times[k] - seq.puncture_time)
    z_at_puncture = float(np.interp(seq.puncture_time, times, seq.kinematic_z_m))
    return {"outcome": "detected", "delay_s": delay,
            "dz_implied_um": delay * seq.speed * abs(float(seq.direction[2])) * 1e6,
            "dz_robot_um": (z_at_puncture - float(seq.kinematic_z_m[k])) * 1e6,
            "dz_tip_um": (seq.puncture_tip_z_m - float(seq.tip_z_m[k])) * 1e6}


def evaluate_puncture(detector: PunctureDetector, sequences) -> dict:
    """Run the detector frame by frame over each sequence from its insertion start; score it,
    and sweep threshold / consecutive steps over the recorded probabilities."""
    rows, sweep_rows = [], {(th, c): [] for th in SWEEP_THRESHOLDS for c in SWEEP_CONSECUTIVE}
    for seq in sequences:
        detector.reset(seq.speed)
        times = np.array([f.t for f in seq.frames])
        hit, stepped, probs = None, [], []
        for k in range(seq.insert_index, len(seq.frames)):
            r = detector.update(seq.frames[k], seq.tip_px[k])
            if r.stepped:
                stepped.append(k)
                probs.append(r.probability)
            if r.punctured and hit is None:
                hit = k
        rows.append({**_score(seq, times, hit), "release_s": float(seq.release_s), "speed_mm_s": seq.speed * 1e3,
                     "steps": len(probs), "max_p_before": max([p for p, k in zip(probs, stepped)
                                                              if not seq.punctured[k]], default=None)})
        for (th, c), out in sweep_rows.items():
            j = first_trigger(np.array(probs), th, c)
            out.append(_score(seq, times, None if j is None else stepped[j]))
    return {
        **_summary(rows),
        "threshold": detector.threshold, "consecutive": detector.consecutive,
        "subtle_release_ge_0.15s": _summary([r for r in rows if r["release_s"] >= 0.15]),
        "pop_release_lt_0.15s": _summary([r for r in rows if r["release_s"] < 0.15]),
        "sweep": _sweep(sweep_rows),
        "events": rows,
    }


NEGATIVE_OUTCOMES = ("false", "rejected")  # of an event that never punctures: fired on, or not


def _sweep(sweep_rows: dict) -> list[dict]:
    rows = []
    for (th, c), out in sweep_rows.items():
        neg = _negatives(out)
        rows.append({"threshold": th, "consecutive": c,
                     **{k: v for k, v in _summary(_positive(out)).items()
                        if k in ("detected", "early", "missed", "delay_s", "dz_implied_um")},
                     **({"false_fires": neg["false_fires"]} if neg["n"] else {})})
    return rows


def _positive(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r["outcome"] not in NEGATIVE_OUTCOMES]


def _negatives(rows: list[dict]) -> dict:
    """Negative events (insertions that never puncture): how many, and on how many the detector fired."""
    neg = [r for r in rows if r["outcome"] in NEGATIVE_OUTCOMES]
    return {"n": len(neg), "false_fires": sum(r["outcome"] == "false" for r in neg)}


def _set_score(t: np.ndarray, pt: float, k: int | None, speed: float, dz: float, release: float) -> dict:
    """Outcome of a detection on frame ``k`` (None: never) of a rendered event (true puncture at
    ``pt``; inf for a negative event, where any detection is a false one)."""
    if not np.isfinite(pt):
        return {"outcome": "rejected" if k is None else "false", "release_s": release}
    if k is None:
        return {"outcome": "missed", "release_s": release}
    if t[k] < pt:
        return {"outcome": "early", "release_s": release}
    delay = float(t[k] - pt)
    return {"outcome": "detected", "release_s": release, "delay_s": delay, "speed_mm_s": speed * 1e3,
            "dz_implied_um": delay * speed * dz * 1e6, "dz_robot_um": None, "dz_tip_um": None}


# the tracker's scatter about the true tip, which the run-time crops follow: in the insertions of the
# campaigns out/trials_s61-s64 the estimate was within 1-3 px of the truth at 0.6-0.9 confidence, and jumped
# by up to 10 px on doubtful frames
TRACKER_SCATTER_PX = 1.5
TRACKER_JUMP_P = 0.05
TRACKER_JUMP_PX = (4.0, 10.0)


def tracker_jitter(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) px: where a tracker-centred crop's centre lies off the true tip, frame by frame."""
    off = rng.normal(0.0, TRACKER_SCATTER_PX, (n, 2))
    jump = rng.uniform(size=n) < TRACKER_JUMP_P
    ang = rng.uniform(0, 2 * np.pi, n)
    off[jump] += rng.uniform(*TRACKER_JUMP_PX, n)[jump, None] * np.stack([np.cos(ang), np.sin(ang)], 1)[jump]
    return off


def evaluate_puncture_set(detector: PunctureDetector, folder, jitter_seed: int | None = None) -> dict:
    """Score on a rendered held-out set (``rvc dataset puncture --split heldout``: 224 px crops on the
    true tip, each event at its own insertion speed): the detector runs from the insertion's first
    frame to the event's end, each crop placed at the centre of a blank frame so it takes that crop
    back; threshold / consecutive steps are swept over the recorded probabilities.  ``jitter_seed``:
    each crop re-centred off the tip as the run-time tracker's estimate scatters
    (:func:`tracker_jitter`), as the detector's crops are in a procedure."""
    rng = None if jitter_seed is None else np.random.default_rng(jitter_seed)
    rows, speeds, sweep_rows = [], [], {(th, c): [] for th in SWEEP_THRESHOLDS for c in SWEEP_CONSECUTIVE}
    for f in sorted(Path(folder).glob("event_*.npz")):
        with np.load(f) as d:
            crops, t, pt = d["crops"], d["t"], float(d["puncture_time"])
            first, speed, dz = int(d["insert_index"]), float(d["speed"]), abs(float(d["direction"][2]))
            release = float(d["release_s"])
        speeds.append(speed * 1e3)
        detector.reset(speed)
        frame = np.zeros((480, 640, 3), np.uint8)
        hit, stepped, probs = None, [], []
        jitter = None if rng is None else tracker_jitter(len(t), rng)
        for k in range(first, len(t)):
            frame[128:352, 208:432] = crops[k] if jitter is None else cv2.warpAffine(
                crops[k], np.float32([[1, 0, -jitter[k, 0]], [0, 1, -jitter[k, 1]]]), crops[k].shape[1::-1],
                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            r = detector.update(Frame(frame, float(t[k])), (320.0, 240.0))
            if r.stepped:
                stepped.append(k)
                probs.append(r.probability)
            if r.punctured and hit is None:
                hit = k
        rows.append(_set_score(t, pt, hit, speed, dz, release))
        for (th, c), out in sweep_rows.items():
            j = first_trigger(np.array(probs), th, c)
            out.append(_set_score(t, pt, None if j is None else stepped[j], speed, dz, release))
    if not rows:
        raise ValueError(f"{folder}: no event_*.npz puncture events (render them with `rvc dataset puncture`)")
    pos = _positive(rows)
    return {**_summary(pos), "negatives": _negatives(rows),
            "speeds": f"each event's own ({min(speeds):.3f}-{max(speeds):.3f} mm/s)",
            "threshold": detector.threshold, "consecutive": detector.consecutive,
            "subtle_release_ge_0.15s": _summary([r for r in pos if r["release_s"] >= 0.15]),
            "pop_release_lt_0.15s": _summary([r for r in pos if r["release_s"] < 0.15]),
            "sweep": _sweep(sweep_rows), "events": rows}
