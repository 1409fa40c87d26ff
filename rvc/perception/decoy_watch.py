"""Static look-alikes of the needle tip (paper: needle tip detection, hand-eye visual servoing).

The tip network sometimes prefers a retinal feature to the tip: where the needle's shaft meets
the target vein, or the end of a vessel running under the needle.  Such a feature is fixed to
the retina, and the tip is fixed to the robot: while the servo moves the needle, the tip's image
moves as the Broyden Jacobian says the robot's XY travel should move it, and a look-alike does
not.  :class:`StaticDecoyWatch` watches the estimate during the first alignment (the needle is
above the tissue then, so nothing can hold the tip): when, over the last ``min_window_s`` to
``window_s`` (the shortest such span), the robot has moved the tip by at least ``min_explained_px`` and the estimate moved by less than ``max_ratio`` of that (both between the medians of the
``ends`` first and last frames: robust to the tracker's outliers and to the frames' latency) and ``still_share`` of the estimates stayed within ``spread_px`` of their median (the
tracker still jumps to the true tip now and then), that place is a decoy, and the detector masks a disc of
``radius_px`` around it from then on (``exclude`` of the tip detector).  Decoys are kept in the
coordinates of the retina at Start and carried with the retina's measured motion, like the goal.
The watch trusts the Jacobian only when it is nearly conformal (singular values within
``max_anisotropy`` of each other: the top-down microscope's image of the robot's XY is a scaled
rotation, foreshortened by a few degrees of tilt at most): in a console-protocol run a Jacobian
carried over from the last site, 1.8 x too large along one axis, "explained" 12 px of motion of a
tip that had moved 7, and the true tip beside the goal was taken for a look-alike.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from rvc.types import TipEstimate


class StaticDecoyWatch:
    def __init__(self, min_explained_px: float = 12.0, max_ratio: float = 0.25, spread_px: float = 3.0,
                 still_share: float = 0.7, ends: int = 5, radius_px: float = 5.0, window_s: float = 3.0,
                 min_window_s: float = 1.0, max_anisotropy: float = 1.3,
                 min_confidence: float = 0.1, max_decoys: int = 8):
        if not (min_explained_px > 0 and 0 < max_ratio < 1 and spread_px > 0 and 0 < still_share <= 1 and ends >= 1
                and radius_px > 0 and 0 < min_window_s < window_s and max_anisotropy >= 1 and 0 <= min_confidence < 1 and max_decoys >= 1):
            raise ValueError(f"bad decoy-watch parameters: min_explained_px={min_explained_px}, max_ratio={max_ratio}, "
                             f"spread_px={spread_px}, still_share={still_share}, ends={ends}, radius_px={radius_px}, "
                             f"window_s={window_s}, min_window_s={min_window_s}, max_anisotropy={max_anisotropy}, min_confidence={min_confidence}, max_decoys={max_decoys}")
        self.min_explained_px, self.max_ratio, self.spread_px = min_explained_px, max_ratio, spread_px
        self.still_share, self.ends, self.min_window_s = still_share, ends, min_window_s
        self.max_anisotropy = max_anisotropy
        self.radius_px, self.window_s, self.min_confidence, self.max_decoys = radius_px, window_s, min_confidence, max_decoys
        self._frames: deque = deque()  # (t, estimate px, robot xy) of confident frames
        self.decoys: list[np.ndarray] = []  # in the Start frame's retina coordinates

    def reset(self) -> None:
        """A new procedure: no decoys."""
        self._frames.clear()
        self.decoys = []

    def pause(self) -> None:
        """Out of the first alignment: the frames so far no longer make a window."""
        self._frames.clear()

    def excluded(self, retina_M: np.ndarray | None) -> list[tuple[float, float, float]]:
        """The decoys in the current image, (u, v, radius) each; ``retina_M``: the retina's 2 x 3 motion
        since Start (None: not measured, as at Start)."""
        return [(*_apply(retina_M, d), self.radius_px) for d in self.decoys]

    def update(self, tip: TipEstimate, tip_xy_m, J: np.ndarray, retina_M: np.ndarray | None) -> bool:
        """Add a frame of the first alignment; True when it found a new decoy."""
        if tip.confidence < self.min_confidence or len(self.decoys) >= self.max_decoys:
            return False
        px = _unapply(retina_M, (tip.u, tip.v))  # retina coordinates: an eye that moves moves its decoys
        xy = np.asarray(tip_xy_m, float)[:2].copy()
        self._frames.append((tip.t, px, xy))
        while self._frames and self._frames[0][0] < tip.t - self.window_s:
            self._frames.popleft()
        J = np.asarray(J, float)
        sv = np.linalg.svd(J, compute_uv=False)
        if sv[0] > self.max_anisotropy * sv[1]:  # a Jacobian not yet learnt: its explained motion is not to be trusted
            return False
        frames = list(self._frames)
        k = self.ends
        px_last, xy_last = np.median([f[1] for f in frames[-k:]], axis=0), np.median([f[2] for f in frames[-k:]], axis=0)
        for j in range(len(frames) - 2 * k, -1, -1):  # the newest frames the robot has moved the tip enough since
            if tip.t - frames[j][0] < self.min_window_s:
                continue
            first = frames[j:j + k]
            explained = float(np.linalg.norm(J @ (xy_last - np.median([f[2] for f in first], axis=0))))
            if explained < self.min_explained_px:
                continue
            since = np.array([f[1] for f in frames[j:]])
            centre = np.median(since, axis=0)
            near = np.linalg.norm(since - centre, axis=1) <= self.spread_px
            moved = float(np.linalg.norm(px_last - np.median([f[1] for f in first], axis=0)))
            if near.mean() >= self.still_share and moved <= self.max_ratio * explained:
                self.decoys.append(np.median(since[near], axis=0))
                self._frames.clear()
                return True
            break
        return False


def _apply(M, p) -> tuple[float, float]:
    if M is None:
        return float(p[0]), float(p[1])
    q = np.asarray(M, float) @ np.array([p[0], p[1], 1.0])
    return float(q[0]), float(q[1])


def _unapply(M, p) -> np.ndarray:
    if M is None:
        return np.array([float(p[0]), float(p[1])])
    M = np.asarray(M, float)
    return np.linalg.solve(M[:, :2], np.array([p[0], p[1]]) - M[:, 2])
