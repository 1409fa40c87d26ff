"""Glare, blood or debris over the needle tip (issue 7: perception gating).

A tip under a cover cannot be seen, whatever a network makes of the patch, and an image cue of
the puncture cannot be trusted either.  Two covers:

- the light pipe's specular glare saturates the sensor: the share of saturated pixels (every
  channel at least ``SATURATED``) in a disc about the tip.  Without the fault that share stayed
  at or below 0.01 near the tip on 300 frames of ``rvc render`` and 4446 frames of an eight-eye
  campaign (throwaway script, session 10); the glare fault fills the disc.  The tip network of
  session 10 stayed confident under glare and the puncture network took the patch for the pop: a
  hold outside the vein.
- a clot of blood or debris is nearly black: the share of pixels whose brightest channel is at
  most ``DARK``.  Without the fault that share was at most 0.19 in the disc about the true tip
  on the 1500 randomised frames of the tip set ``data/tips_2100`` (every tilt, zoom, lighting
  and vessel layout; median 0) and 0.03 on 980 frames of an eight-eye campaign's recordings
  (throwaway script, session 14); the occlusion fault's disc is dark all over.  The tip network
  stays confident under it (it finds the needle where it leaves the patch), so in the session-12
  fault campaign 6 of 8 occlusions that had to stop the procedure were ridden through.
"""

from __future__ import annotations

import numpy as np

SATURATED = 235
DARK = 45
RADIUS_PX = 16
GLARE_SHARE = 0.3
DARK_SHARE = 0.5


def _disc(image: np.ndarray, centre, radius_px: float) -> np.ndarray:
    """The pixels (N, 3) of the disc of ``radius_px`` about ``centre`` (u, v) that lie in the image."""
    h, w = image.shape[:2]
    r = int(np.ceil(radius_px))
    cu, cv = int(round(float(centre[0]))), int(round(float(centre[1])))
    x1, y1, x2, y2 = max(cu - r, 0), max(cv - r, 0), min(cu + r + 1, w), min(cv + r + 1, h)
    if x2 <= x1 or y2 <= y1:
        return np.empty((0, 3), image.dtype)
    yy, xx = np.ogrid[y1:y2, x1:x2]
    return image[y1:y2, x1:x2][(xx - cu) ** 2 + (yy - cv) ** 2 <= radius_px**2]


def _glare(px: np.ndarray) -> float:
    return float((px.min(axis=1) >= SATURATED).mean()) if len(px) else 0.0


def _dark(px: np.ndarray) -> float:
    return float((px.max(axis=1) <= DARK).mean()) if len(px) else 0.0


def glare_share(image: np.ndarray, centre, radius_px: float = RADIUS_PX) -> float:
    """Share of the disc about ``centre`` whose pixels are saturated (0 off the image)."""
    return _glare(_disc(image, centre, radius_px))


def dark_share(image: np.ndarray, centre, radius_px: float = RADIUS_PX) -> float:
    """Share of the disc about ``centre`` whose pixels are nearly black: blood, debris (0 off the image)."""
    return _dark(_disc(image, centre, radius_px))


def tip_cover(image: np.ndarray, centre) -> str | None:
    """What hides the tip at ``centre``: ``"glare"``, ``"blood or debris"``, or None when it is in view
    (the disc read once per frame)."""
    px = _disc(image, centre, RADIUS_PX)
    if _glare(px) >= GLARE_SHARE:
        return "glare"
    if _dark(px) >= DARK_SHARE:
        return "blood or debris"
    return None
