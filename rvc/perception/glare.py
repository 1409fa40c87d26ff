"""Glare over the needle tip (issue 7: perception gating).

The light pipe's specular glare saturates the sensor: a tip under it cannot be seen, whatever a
network makes of the patch, and an image cue of the puncture cannot be trusted either (the tip
network of session 10 stayed confident under glare and the puncture network took the patch for
the pop: a hold outside the vein).  The test is the share of saturated pixels (every channel at
least ``SATURATED``) in a disc about the tip.  Without the fault that share stayed at or below
0.01 near the tip on 300 frames of ``rvc render`` and 4446 frames of an eight-eye campaign
(throwaway script, session 10); the glare fault fills the disc.
"""

from __future__ import annotations

import numpy as np

SATURATED = 235
RADIUS_PX = 16
GLARE_SHARE = 0.3


def glare_share(image: np.ndarray, centre, radius_px: float = RADIUS_PX) -> float:
    """Share of the disc of ``radius_px`` about ``centre`` (u, v) whose pixels are saturated (0 off-image)."""
    h, w = image.shape[:2]
    r = int(np.ceil(radius_px))
    cu, cv = int(round(float(centre[0]))), int(round(float(centre[1])))
    x1, y1, x2, y2 = max(cu - r, 0), max(cv - r, 0), min(cu + r + 1, w), min(cv + r + 1, h)
    if x2 <= x1 or y2 <= y1:
        return 0.0
    yy, xx = np.ogrid[y1:y2, x1:x2]
    disc = (xx - cu) ** 2 + (yy - cv) ** 2 <= radius_px**2
    saturated = image[y1:y2, x1:x2].min(axis=2) >= SATURATED
    return float(saturated[disc].mean()) if disc.any() else 0.0


def glare_over(image: np.ndarray, centre) -> bool:
    """Whether glare hides the tip at ``centre``."""
    return glare_share(image, centre) >= GLARE_SHARE
