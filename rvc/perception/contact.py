"""NCC contact detector (paper, "Detecting Contact between the Needle and the Vein").

When lowering starts, a template of the needle around the detected tip is
taken; every later frame is matched in an ROI around the tip with OpenCV's
normalised cross-correlation (``TM_CCOEFF_NORMED``, the paper's NCC).
Contact is declared when the drop of the best score,
``(max NCC_t0 - max NCC_t) / max NCC_t0``, reaches ``gamma`` (Table II: 0.18).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

GAMMA = 0.18


@dataclass(frozen=True)
class ContactReading:
    score: float  # max NCC in the ROI
    drop: float  # (max NCC_t0 - max NCC_t) / max NCC_t0
    contact: bool
    match_px: tuple[float, float]  # centre of the best match (the tracked needle)
    roi: tuple[int, int, int, int]  # x0, y0, x1, y1 searched


def _gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


class NccContactDetector:
    """Template of the needle at t0 matched in an ROI around the tip in later frames.

    ``template_px`` is the template side and ``roi_px`` the search window side,
    both centred on the tip estimate.
    """

    def __init__(self, gamma: float = GAMMA, template_px: int = 48, roi_px: int = 128):
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma!r}")
        if not 8 <= template_px < roi_px:
            raise ValueError(f"need 8 <= template_px < roi_px, got {template_px}, {roi_px}")
        self.gamma = gamma
        self.template_px = template_px
        self.roi_px = roi_px
        self.template: np.ndarray | None = None
        self.score0: float | None = None

    @property
    def started(self) -> bool:
        return self.template is not None

    def start(self, image: np.ndarray, tip_px) -> ContactReading:
        """Take the template at the start of lowering (t0) around ``tip_px``."""
        gray = _gray(image)
        x0, y0 = self._corner(gray.shape, tip_px, self.template_px)
        template = gray[y0 : y0 + self.template_px, x0 : x0 + self.template_px]
        if float(template.std()) < 1.0:
            raise ValueError("contact template has no texture: the needle is not where the tip was detected")
        self.template = template.copy()
        self.score0 = None
        reading = self.update(image, tip_px)
        self.score0 = reading.score
        return ContactReading(reading.score, 0.0, False, reading.match_px, reading.roi)

    def update(self, image: np.ndarray, tip_px) -> ContactReading:
        """Match the template around ``tip_px``; contact when the drop reaches gamma."""
        if self.template is None:
            raise RuntimeError("NccContactDetector.update before start")
        gray = _gray(image)
        x0, y0 = self._corner(gray.shape, tip_px, self.roi_px)
        roi = gray[y0 : y0 + self.roi_px, x0 : x0 + self.roi_px]
        heat = cv2.matchTemplate(roi, self.template, cv2.TM_CCOEFF_NORMED)
        _, score, _, loc = cv2.minMaxLoc(heat)
        half = self.template_px / 2
        match = (x0 + loc[0] + half, y0 + loc[1] + half)
        box = (x0, y0, x0 + self.roi_px, y0 + self.roi_px)
        if self.score0 is None:
            return ContactReading(float(score), 0.0, False, match, box)
        drop = (self.score0 - score) / self.score0
        return ContactReading(float(score), float(drop), bool(drop >= self.gamma), match, box)

    def reset(self) -> None:
        self.template, self.score0 = None, None

    @staticmethod
    def _corner(shape, centre, size: int) -> tuple[int, int]:
        """Top-left corner of a ``size`` window centred on ``centre``, kept inside the image."""
        h, w = shape[:2]
        if size > min(h, w):
            raise ValueError(f"window of {size} px does not fit a {w}x{h} image")
        cx, cy = (float(c) for c in centre)
        if not (np.isfinite(cx) and np.isfinite(cy)):
            raise ValueError(f"tip pixel must be finite, got {centre!r}")
        x0 = int(np.clip(round(cx - size / 2), 0, w - size))
        y0 = int(np.clip(round(cy - size / 2), 0, h - size))
        return x0, y0
