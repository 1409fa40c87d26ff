"""Dead reckoning of the tip beside a static look-alike (paper: hand-eye visual servoing).

Where the tip network prefers a retinal feature by the goal to the tip (the end of a vessel under
the needle, :mod:`rvc.perception.decoy_watch`), masking the feature is not enough: around it the
network's estimate sits on the feature's flanks, 3-10 px from the tip (the paper campaign's
eye 1, 4th site, session 31: the first alignment never converged).  The tip is fixed to the
robot, though, and the Broyden Jacobian says how the robot's XY travel moves its image:
:class:`TipOdometry` keeps the confident estimates of the first alignment, and once a
look-alike is found by the goal it takes the last of them away from the look-alike as its
anchor and carries it with the encoders, ``anchor_px + J (xy - anchor_xy)``.  It is for the
alignment and the lowering only: the needle is above the tissue there, so nothing holds the tip
back from where the robot puts it.  What it cannot see: the Jacobian's own error over the carry,
and the image motion of a lowering along robot Z (the microscope's few degrees of tilt, ~6 px per
mm in the default scenario); at that site the tip landed 3.4 px (25 um) from the goal, 2 px of it
the drift of its 0.30 mm lowering.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from rvc.types import TipEstimate


class TipOdometry:
    """``history_s``: how far back the anchor may be; ``min_confidence``: estimates trusted as an
    anchor; ``clear_px``: at least this far from the look-alike (beyond its masked disc)."""

    def __init__(self, history_s: float = 6.0, min_confidence: float = 0.5, clear_px: float = 6.0):
        if not (history_s > 0 and 0 < min_confidence < 1 and clear_px > 0):
            raise ValueError(f"bad tip-odometry parameters: history_s={history_s}, min_confidence={min_confidence}, "
                             f"clear_px={clear_px}")
        self.history_s, self.min_confidence, self.clear_px = history_s, min_confidence, clear_px
        self._seen: deque = deque()  # (t, estimate px, robot xy) of confident estimates
        self.anchor: tuple[np.ndarray, np.ndarray] | None = None  # (image px, robot xy m)

    @property
    def active(self) -> bool:
        return self.anchor is not None

    def reset(self) -> None:
        """A new procedure: no history, not reckoning."""
        self._seen.clear()
        self.anchor = None

    def observe(self, tip: TipEstimate, tip_xyz) -> None:
        """A frame of the first alignment (before any look-alike took the estimate over)."""
        if tip.confidence < self.min_confidence:
            return
        self._seen.append((tip.t, np.array([tip.u, tip.v], float), np.asarray(tip_xyz, float)[:2].copy()))
        while self._seen and self._seen[0][0] < tip.t - self.history_s:
            self._seen.popleft()

    def start(self, decoy_px) -> bool:
        """Reckon from the newest confident estimate at least ``clear_px`` from the look-alike at
        ``decoy_px``; False (and not reckoning) when there is none."""
        decoy = np.asarray(decoy_px, float)[:2]
        for _, px, xy in reversed(self._seen):
            if np.linalg.norm(px - decoy) >= self.clear_px:
                self.anchor = (px.copy(), xy.copy())
                return True
        return False

    def estimate(self, tip_xyz, J, t: float) -> TipEstimate:
        """The tip where the robot has carried the anchor (confidence 1: it is not a detection)."""
        if self.anchor is None:
            raise RuntimeError("tip odometry has no anchor: start() it first")
        px, xy = self.anchor
        u, v = px + np.asarray(J, float) @ (np.asarray(tip_xyz, float)[:2] - xy)
        return TipEstimate(float(u), float(v), 1.0, t)
