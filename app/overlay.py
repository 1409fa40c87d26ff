"""Overlays drawn on the microscope frame with OpenCV (goal, tip, NCC ROI, static look-alikes left
out of the tip search, state, planned path)."""

from __future__ import annotations

import cv2
import numpy as np

GOAL = (0, 255, 255)  # RGB
TIP = (0, 255, 0)
TIP_WEAK = (255, 80, 80)
ROI = (255, 200, 0)
PATH = (255, 0, 255)
DECOY = (255, 60, 0)
TEXT = (255, 255, 255)


def path_pixels(record: dict, plan_p: np.ndarray | None) -> np.ndarray | None:
    """The planned tip path in the image.

    The controller has no camera model, so the 3-D plan is projected through
    the Broyden Jacobian (``record["jacobian"]``, px per m of robot XY) relative
    to the current tip: ``px = tip_px + J (p_xy - tip_xy)``.  Robot Z is not
    seen (the microscope looks down), so lowering and insertion show as short
    strokes along the needle heading.
    """
    if plan_p is None or record.get("tip_px") is None or record.get("tip_m") is None:
        return None
    J = np.asarray(record["jacobian"], float).reshape(2, 2)
    d = np.asarray(plan_p, float)[:, :2] - np.asarray(record["tip_m"], float)[:2]
    return np.asarray(record["tip_px"], float) + d @ J.T


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def draw_overlay(image: np.ndarray, record: dict | None, plan_p: np.ndarray | None, min_confidence: float,
                 status: str) -> np.ndarray:
    """A copy of the RGB ``image`` with the procedure drawn on it."""
    out = image.copy()
    if record is not None:
        path = path_pixels(record, plan_p)
        if path is not None and np.all(np.isfinite(path)):
            cv2.polylines(out, [np.round(path).astype(np.int32)], False, PATH, 2, cv2.LINE_AA)
        if record.get("ncc_roi") is not None:
            x0, y0, x1, y1 = (int(c) for c in record["ncc_roi"])
            cv2.rectangle(out, (x0, y0), (x1, y1), ROI, 1)
        for u, v, r in record.get("decoys_px") or ():  # left out of the tip search (decoy_watch)
            cv2.circle(out, _pt((u, v)), max(int(round(r)), 2), DECOY, 1, cv2.LINE_AA)
            cv2.drawMarker(out, _pt((u, v)), DECOY, cv2.MARKER_TILTED_CROSS, 2 * max(int(round(r)), 2), 1)
        if record.get("goal_px") is not None:
            cv2.drawMarker(out, _pt(record["goal_px"]), GOAL, cv2.MARKER_CROSS, 22, 2)
        conf = record.get("tip_confidence")
        if conf is not None:
            colour = TIP if conf >= min_confidence else TIP_WEAK
            tip = _pt(record["tip_px"])
            cv2.circle(out, tip, 7, colour, 1, cv2.LINE_AA)
            label = "reckoned" if record.get("tip_dead_reckoned") else f"{conf:.2f}"  # carried, not seen (tip_odometry)
            cv2.putText(out, label, (tip[0] + 9, tip[1] - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                        cv2.LINE_AA)
    cv2.rectangle(out, (0, 0), (out.shape[1], 24), (0, 0, 0), -1)
    cv2.putText(out, status, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT, 1, cv2.LINE_AA)
    return out
