"""Checks on a goal click before it is used (issue 7, bad input): a goal too close to the
image edge, where no vessel is visible, or far from the needle tip, is not refused but needs
the operator's confirmation (nothing moves either way: a goal only aims the servo once Start
is pressed).

A vessel is a dark line on the retina: the morphological black-top-hat of the green
channel (vessels absorb green) relative to the local background, taken at its largest
within ``NEAR_PX`` of the click.  On simulated frames of several randomised eyes, vein
points score 0.16 or more in 95 % of clicks and bare retina under 0.17 in 95 %, so the
check is a warning, not a gate.
"""

from __future__ import annotations

import cv2
import numpy as np

EDGE_PX = 40  # closer than this to the border, the tip and its tracking crop may leave the view
VESSEL_CONTRAST = 0.12
NEAR_PX = 3
KERNEL_PX = 31  # wider than the widest vein at the highest magnification
# about 2.3 mm at the paper's 136 px/mm: the alignment moves the needle at its height (the console hands it
# over 0.35 mm above the tissue under it), and farther away the tissue may rise above it (on the default eye
# the cup and its vessels rise up to 250 um within 2 mm of the tip, 370 um within 2.5 mm); in session 19 a
# goal 1.8 mm away, the needle 0.2 mm up, dragged the tip over a vein; from 0.35 mm, of 8 goals 88-291 px away
# 7 ended in the hold in the lumen and 1 at the insertion cap (throwaway script, shipped networks)
FAR_PX = 320


def vessel_contrast(image: np.ndarray, px) -> float:
    """Relative darkness of a line structure at pixel ``px`` (0 on bare retina, ~0.2-0.6 on a vein)."""
    u, v = int(round(px[0])), int(round(px[1]))
    h, w = image.shape[:2]
    r = KERNEL_PX + NEAR_PX
    x0, y0, x1, y1 = max(u - r, 0), max(v - r, 0), min(u + r + 1, w), min(v + r + 1, h)
    green = cv2.GaussianBlur(image[y0:y1, x0:x1, 1].astype(np.float32), (5, 5), 0)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (KERNEL_PX, KERNEL_PX))
    dark = cv2.morphologyEx(green, cv2.MORPH_BLACKHAT, kernel, borderType=cv2.BORDER_REFLECT)
    rel = dark / (cv2.GaussianBlur(green, (0, 0), 15) + 1.0)
    cu, cv_ = u - x0, v - y0
    return float(rel[max(cv_ - NEAR_PX, 0):cv_ + NEAR_PX + 1, max(cu - NEAR_PX, 0):cu + NEAR_PX + 1].max())


def goal_warnings(image: np.ndarray, px, tip_px=None) -> list[str]:
    """Why the goal pixel ``px`` on ``image`` should be confirmed (empty: nothing to confirm);
    ``tip_px``: where the tip detector confidently sees the needle tip, if it does."""
    u, v = float(px[0]), float(px[1])
    h, w = image.shape[:2]
    if not (0 <= u < w and 0 <= v < h):
        raise ValueError(f"goal pixel ({u:.1f}, {v:.1f}) is outside the {w}x{h} image")
    out = []
    edge = min(u, v, w - 1 - u, h - 1 - v)
    if edge < EDGE_PX:
        out.append(f"the goal is {edge:.0f} px from the image edge (under {EDGE_PX} px): the needle may leave the view")
    if vessel_contrast(image, (u, v)) < VESSEL_CONTRAST:
        out.append("no vessel is visible at the goal: the click may be off the vein")
    if tip_px is not None and (far := float(np.hypot(u - tip_px[0], v - tip_px[1]))) > FAR_PX:
        out.append(f"the goal is {far:.0f} px from the needle tip (over {FAR_PX} px): on the way the tip may touch "
                   "tissue rising above it; jog the needle nearer first (test mode)")
    return out
