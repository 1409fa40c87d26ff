"""Contact from the tip's image motion that the robot's own motion does not explain.

A second contact cue beside the paper's NCC detector (paper, "Detecting Contact": the
tip "is very flexible and can easily pivot about its elbow").  While the needle is
lowered along robot Z in free space the tip barely moves in the image (the optical
axis is nearly parallel to Z); once it presses on the vein the pliable tip slides
forward along its heading and skids off the vessel's crown.

:class:`UnexplainedTipMotion` compares the median tip pixel of the last ``k`` frames
with the median ``window_m`` of progress (lowering depth) earlier, minus the image
motion the robot's XY travel explains through the Broyden Jacobian, and fires when
the rest reaches ``threshold_px`` on ``consecutive`` readings.  Larger jumps than
``max_jump_px`` are detector glitches (a blurred needle, the shadow), and frames
below ``min_confidence`` are not used.  (A puncture cue of the same kind, the tip
springing forward when the wall gives, was tried and dropped: the tip network's
scatter during the insertion, 3-5 px, is as large as the 1.5-4 px spring.)
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from rvc.types import TipEstimate

CONTACT_WINDOW_M = 40e-6  # the contact cue compares the tip with where it was this much lowering earlier


@dataclass(frozen=True)
class MotionReading:
    motion_px: float | None  # unexplained tip motion over the last window (None: not enough frames yet)
    fired: bool


class UnexplainedTipMotion:
    def __init__(self, threshold_px: float, window_m: float, k: int = 5, min_confidence: float = 0.6,
                 max_jump_px: float = 8.0, consecutive: int = 2):
        if (not 0 < threshold_px < max_jump_px or window_m <= 0 or k < 1 or consecutive < 1
                or not 0 <= min_confidence < 1):
            raise ValueError(f"bad tip-motion parameters: threshold_px={threshold_px}, window_m={window_m}, k={k}, "
                             f"min_confidence={min_confidence}, max_jump_px={max_jump_px}, consecutive={consecutive}")
        self.threshold_px, self.window_m, self.k = threshold_px, window_m, k
        self.min_confidence, self.max_jump_px, self.consecutive = min_confidence, max_jump_px, consecutive
        self._frames: deque = deque(maxlen=600)  # (tip px, robot xyz, progress) of confident frames
        self._run = 0  # readings in a row at or over the threshold

    def reset(self) -> None:
        self._frames.clear()
        self._run = 0

    def update(self, tip: TipEstimate | None, tip_xyz, J: np.ndarray, progress_m: float) -> MotionReading:
        """Add a frame: ``tip_xyz`` the kinematic tip (robot frame, m), ``J`` px per m of robot XY,
        ``progress_m`` how far the motion has gone (grows)."""
        if tip is None or tip.confidence < self.min_confidence:
            return MotionReading(None, False)
        p = np.asarray(tip_xyz, float)
        self._frames.append((np.array([tip.u, tip.v]), p.copy(), float(progress_m)))
        frames = list(self._frames)
        last = next((i for i in range(len(frames) - self.k - 1, -1, -1)  # newest frame a window back (progress grows)
                     if frames[i][2] <= progress_m - self.window_m), None)
        if last is None or last + 1 < self.k:
            return MotionReading(None, False)
        ref, now = frames[last + 1 - self.k: last + 1], frames[-self.k:]
        px_ref, px_now = np.median([f[0] for f in ref], axis=0), np.median([f[0] for f in now], axis=0)
        xy_ref, xy_now = np.median([f[1][:2] for f in ref], axis=0), np.median([f[1][:2] for f in now], axis=0)
        rest = px_now - px_ref - np.asarray(J, float) @ (xy_now - xy_ref)  # both medians over the same frames
        motion = float(np.linalg.norm(rest))
        self._run = self._run + 1 if self.threshold_px <= motion < self.max_jump_px else 0
        return MotionReading(motion, self._run >= self.consecutive)
