"""Held-out figures of the tip detector (issue targets: median <= 1 px, p95 <= 3 px)."""

from __future__ import annotations

import time

import numpy as np

from rvc.perception.tip_detector import TipDetector
from rvc.types import Frame


def evaluate_tip(detector: TipDetector, samples, rng: np.random.Generator) -> dict:
    """``samples``: (image, (u, v), meta with height_um and shadow_dir_px). Each image is scored twice:
    tracking from a guess up to 40 px off (the run-time path) and acquisition on the whole frame.  Per
    height band, ``toward_shadow_px`` is the median of the confident tracking errors along the image
    direction of the needle's shadow: near the retina the shadow's tip meets the needle's, and an
    estimate pulled toward it lands the needle short of the goal on that side (session 39: 0.2-0.4 px
    0-50 um above the retina, 0.3-0.6 px at the campaigns' contacts)."""
    rows = []
    for image, (u, v), meta in samples:
        frame = Frame(image=image, t=0.0)
        t0 = time.perf_counter()
        tr = detector.track(frame, (u + rng.uniform(-40, 40), v + rng.uniform(-40, 40)))
        t_track = time.perf_counter() - t0
        t0 = time.perf_counter()
        ac = detector.acquire(frame)
        t_acq = time.perf_counter() - t0
        toward = float(np.dot([tr.u - u, tr.v - v], meta["shadow_dir_px"]))
        rows.append((np.hypot(tr.u - u, tr.v - v), tr.confidence, np.hypot(ac.u - u, ac.v - v), ac.confidence,
                     meta["height_um"], t_track, t_acq, float(meta.get("over_vein", False)), toward))
    a = np.array(rows)
    out = {"n": len(a), "reacquire_below": detector.reacquire_below}
    for name, col, conf in (("track", 0, 1), ("acquire", 2, 3)):
        err, c = a[:, col], a[:, conf]
        ok = c >= detector.reacquire_below
        out[name] = {
            "median_px": float(np.median(err)), "p95_px": float(np.percentile(err, 95)), "max_px": float(err.max()),
            "low_confidence_rate": float(1 - ok.mean()),
            "confident_median_px": float(np.median(err[ok])) if ok.any() else None,
            "confident_p95_px": float(np.percentile(err[ok], 95)) if ok.any() else None,
            "median_ms": float(np.median(a[:, 5 if name == "track" else 6]) * 1e3),
        }
    def track_on(m):
        sure = m & (a[:, 1] >= detector.reacquire_below)
        return {"n": int(m.sum()), "median_px": float(np.median(a[m, 0])), "p95_px": float(np.percentile(a[m, 0], 95)),
                "low_confidence_rate": float((a[m, 1] < detector.reacquire_below).mean()),
                "toward_shadow_px": float(np.median(a[sure, 8])) if sure.any() else None}

    bands = [(-100, 0, "pressing"), (0, 150, "0-150 um"), (150, 600, "150-600 um"), (600, 5000, "over 600 um")]
    out["track_by_height"] = {label: track_on(m) for lo, hi, label in bands if (m := (a[:, 4] >= lo) & (a[:, 4] < hi)).any()}
    # the tip over a vein (the procedure's case, hardest to see) and elsewhere
    out["track_by_site"] = {label: track_on(m) for label, m in (("over a vein", a[:, 7] > 0), ("elsewhere", a[:, 7] == 0))
                            if m.any()}
    return out
