"""Image motion of the retina since the procedure started (goal re-registration).

The goal is a pixel the surgeon clicked on a vein.  When the eye moves under the
microscope (breathing) or the microscope is bumped, the vein moves in the image and
the clicked pixel no longer marks it.  The retina's motion is measured by phase
correlation (OpenCV ``phaseCorrelate``) of each frame against the frame at Start,
both grey, halved and Hann-windowed; the background texture and vessels dominate
it, the thin needle barely moves its peak.  The goal the servo aims at is the
clicked pixel plus that shift.  Measured against the Start frame, not frame to
frame, so the estimate does not drift.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SCALE = 0.5


@dataclass(frozen=True)
class RetinaShift:
    dx: float  # px, full resolution: where the Start frame's content is now, relative to then
    dy: float
    response: float  # phase-correlation peak strength in [0, 1] (low: the match is not trustworthy)


def _prepare(image: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    small = cv2.resize(gray, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA).astype(np.float32)
    return small - float(small.mean())


class RetinaMotion:
    def __init__(self, reference: np.ndarray):
        self._ref = _prepare(reference)
        self._window = cv2.createHanningWindow(self._ref.shape[::-1], cv2.CV_32F)

    def shift(self, image: np.ndarray) -> RetinaShift:
        """The retina's image motion from the reference frame to ``image``."""
        cur = _prepare(image)
        if cur.shape != self._ref.shape:
            raise ValueError(f"frame size {image.shape[:2]} differs from the reference frame's")
        (dx, dy), response = cv2.phaseCorrelate(self._ref, cur, self._window)
        return RetinaShift(dx / SCALE, dy / SCALE, float(response))
