"""Contact and puncture from the tip's image motion that the robot's own motion does not explain.

Cues beside the paper's NCC contact detector and puncture network, from the tip
tracker at camera rate and the encoders.

- Contact (paper, "Detecting Contact": the tip "is very flexible and can easily pivot
  about its elbow").  While the needle is lowered along robot Z in free space the tip
  barely moves in the image (the optical axis is nearly parallel to Z); once it presses
  on the vein the pliable tip slides forward along its heading and skids off the
  vessel's crown.  :class:`UnexplainedTipMotion` compares the median tip pixel of the
  last ``k`` frames with the median ``window_m`` of progress (lowering depth) earlier,
  minus the image motion the robot's XY travel explains through the Broyden Jacobian,
  and fires when the rest reaches ``threshold_px`` on ``consecutive`` readings.  Given
  the needle's image heading it also fires when the part of the rest across the needle
  reaches ``across_px``: the tip network scatters half as much across the needle as
  along it (where the tip ends is blurred; across, the shaft's edges are sharp), and
  the tip pressed on a vessel skids sideways off its crown.  Larger jumps than
  ``max_jump_px`` are detector glitches (a blurred needle, the shadow), and frames
  below ``min_confidence`` are not used.
- Puncture.  When the wall gives, the tip goes into the blood and the silver needle
  inside the vein is dimmed and tinted: the tracker's estimate falls back along the
  needle to where it enters the vessel, 4-15 px behind the tip, within a frame or two,
  while the robot inserts at a fraction of a pixel per frame.  :class:`TipRetreat`
  fires when the estimate stays that far behind where the robot's motion puts it, or
  when the tracker's confidence collapses where the tip goes under the blood.
  (A cue from the tip springing *forward* when the wall gives was tried and dropped:
  the tracker's scatter during the insertion, 3-5 px, is as large as the 1.5-4 px
  spring.)
- Grazing.  Servoed in XY at constant height toward a goal where the tissue rises (the
  eye cup's slope, a vessel), the tip catches on the tissue and is dragged in stick-slip:
  it sticks, bends, and springs tens of pixels at a time while the robot moves a few.
  :class:`GrazeWatch` counts the frames of the first alignment whose tip motion over the
  last few frames the robot's XY travel does not explain, and fires when many in a
  second do; the navigation then lifts the needle off (paper, "Navigation Logic": the
  alignment assumes the tip clear of the tissue).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from rvc.control.visual_servo import needle_heading_px
from rvc.types import TipEstimate

CONTACT_WINDOW_M = 40e-6  # the contact cue compares the tip with where it was this much lowering earlier


@dataclass(frozen=True)
class MotionReading:
    motion_px: float | None  # unexplained tip motion over the last window (None: not enough frames yet)
    fired: bool


class UnexplainedTipMotion:
    def __init__(self, threshold_px: float, window_m: float, k: int = 5, min_confidence: float = 0.6,
                 max_jump_px: float = 8.0, consecutive: int = 2, across_px: float | None = None):
        across_px = threshold_px if across_px is None else across_px
        if (not 0 < threshold_px < max_jump_px or not 0 < across_px < max_jump_px or window_m <= 0 or k < 1
                or consecutive < 1 or not 0 <= min_confidence < 1):
            raise ValueError(f"bad tip-motion parameters: threshold_px={threshold_px}, across_px={across_px}, "
                             f"window_m={window_m}, k={k}, min_confidence={min_confidence}, "
                             f"max_jump_px={max_jump_px}, consecutive={consecutive}")
        self.threshold_px, self.across_px, self.window_m, self.k = threshold_px, across_px, window_m, k
        self.min_confidence, self.max_jump_px, self.consecutive = min_confidence, max_jump_px, consecutive
        self._frames: deque = deque(maxlen=600)  # (tip px, robot xyz, progress) of confident frames
        self._run = 0  # readings in a row at or over the threshold

    def reset(self) -> None:
        self._frames.clear()
        self._run = 0

    def update(self, tip: TipEstimate | None, tip_xyz, J: np.ndarray, progress_m: float,
               heading_px=None) -> MotionReading:
        """Add a frame: ``tip_xyz`` the kinematic tip (robot frame, m), ``J`` px per m of robot XY,
        ``progress_m`` how far the motion has gone (grows), ``heading_px`` the unit image direction
        the needle points in (None: only the ``threshold_px`` test)."""
        if tip is None or tip.confidence < self.min_confidence:
            return MotionReading(None, False)
        p = np.asarray(tip_xyz, float)
        self._frames.append((np.array([tip.u, tip.v]), p.copy(), float(progress_m)))
        frames = list(self._frames)
        last = next((i for i in range(len(frames) - self.k - 1, -1, -1)  # newest frame a window back (progress grows)
                     if frames[i][2] <= progress_m - self.window_m), None)
        if last is None or last + 1 < self.k:
            return MotionReading(None, False)
        rest = _unexplained(frames[-self.k:], frames[last + 1 - self.k: last + 1], J)
        motion = float(np.linalg.norm(rest))
        over = motion >= self.threshold_px
        if heading_px is not None:
            h = np.asarray(heading_px, float)
            over = over or abs(float(rest[1] * h[0] - rest[0] * h[1])) >= self.across_px
        self._run = self._run + 1 if over and motion < self.max_jump_px else 0
        return MotionReading(motion, self._run >= self.consecutive)


class GrazeWatch:
    """The grazing cue of the module docstring: each confident frame compares the median tip pixel
    of its last ``k`` frames with that of the ``k`` ending ``gap`` frames earlier, minus the robot's XY
    travel between them through the Jacobian; a frame with ``threshold_px`` to ``max_jump_px`` of that
    left is a skid (more is a tracker glitch) if the estimate itself moved ``threshold_px`` or more (one
    that stays put while the robot moves is a static look-alike: rvc.perception.decoy_watch), and
    ``count`` skids among the last ``window`` frames fire.

    Parameters from replays of the first alignments recorded in campaigns (throwaway scripts, session
    33: `rvc trials --eyes 4|8 --per-eye 6 --jobs 2`): the paper protocol's trial 12 dragged its tip
    on the retina for 8.7 s (the true tip springing 20-25 px back and forth, 44 um of bend) with 23 of
    30 frames at 5-20 px (21 with the estimate's own motion 5 px or more), and the insertion that followed
    cut into the retina; first alignments in free space had at most 8 of 30 (the tracker's scatter, its
    jumps of 24-36 px to a look-alike beyond the cap)."""

    def __init__(self, threshold_px: float = 5.0, max_jump_px: float = 20.0, k: int = 3, gap: int = 6,
                 window: int = 30, count: int = 12, min_confidence: float = 0.5):
        if (not 0 < threshold_px < max_jump_px or k < 1 or gap < 1 or not 1 <= count <= window
                or not 0 <= min_confidence < 1):
            raise ValueError(f"bad graze-watch parameters: threshold_px={threshold_px}, max_jump_px={max_jump_px}, "
                             f"k={k}, gap={gap}, window={window}, count={count}, min_confidence={min_confidence}")
        self.threshold_px, self.max_jump_px, self.k, self.gap = threshold_px, max_jump_px, k, gap
        self.window, self.count, self.min_confidence = window, count, min_confidence
        self.reset()

    def reset(self) -> None:
        self._frames: deque = deque(maxlen=self.k + self.gap)  # (tip px, robot xyz) of the latest frames
        self._skids: deque = deque(maxlen=self.window)  # per frame: a skid or not

    def update(self, tip: TipEstimate | None, tip_xyz, J: np.ndarray) -> bool:
        """Add a frame (``tip_xyz`` the kinematic tip, ``J`` px per m of robot XY); True: fired."""
        confident = tip is not None and tip.confidence >= self.min_confidence
        self._frames.append((np.array([tip.u, tip.v]), np.asarray(tip_xyz, float).copy()) if confident else None)
        frames = list(self._frames)
        skid = False
        if len(frames) == self.k + self.gap and all(f is not None for f in frames[:self.k] + frames[-self.k:]):
            moved, explained = _image_motion(frames[-self.k:], frames[:self.k], J)
            rest = float(np.linalg.norm(moved - explained))
            skid = self.threshold_px <= rest < self.max_jump_px and float(np.linalg.norm(moved)) >= self.threshold_px
        self._skids.append(skid)
        return sum(self._skids) >= self.count


def _image_motion(now, ref, J) -> tuple[np.ndarray, np.ndarray]:
    """Image motion (px) of the tip from frames ``ref`` to ``now`` ((tip px, robot xyz, ...) each;
    medians of both over the same frames), and the part of it the robot's XY travel through ``J`` explains."""
    px_ref, px_now = np.median([f[0] for f in ref], axis=0), np.median([f[0] for f in now], axis=0)
    xy_ref, xy_now = np.median([f[1][:2] for f in ref], axis=0), np.median([f[1][:2] for f in now], axis=0)
    return px_now - px_ref, np.asarray(J, float) @ (xy_now - xy_ref)


def _unexplained(now, ref, J) -> np.ndarray:
    """The image motion of :func:`_image_motion` that the robot's XY travel does not explain."""
    moved, explained = _image_motion(now, ref, J)
    return moved - explained


@dataclass(frozen=True)
class RetreatReading:
    retreat_px: float | None  # how far the newest estimate lies behind the explained tip (None: not enough frames)
    rule: str | None = None  # the rule that fired (a key of RETREAT_RULES), None: none did

    @property
    def fired(self) -> bool:
        return self.rule is not None


# What each of TipRetreat's rules saw (its docstring gives their parameters), for the stop's message.
RETREAT_RULES = {"jump": "it jumped back", "sustained": "it slipped back and stayed",
                 "anchored": "it slid back from where the insertion began", "faded": "it faded"}


class TipRetreat:
    """The puncture cue of the module docstring: the newest estimate against the median of the
    ``k`` confident frames that end ``gap`` frames before it (so that a retreat spread over a few
    frames still stands out against where the tip was before it), along the needle's image
    direction ``J @ axis_xy``.  It fires when ``consecutive`` of the last ``window`` readings are
    ``threshold_px`` or more behind (the estimate jumps back to where the needle enters the vein),
    or when ``sustained_count`` of the last ``sustained_window`` are ``sustained_px`` or more
    behind (where the tip stays half visible in the blood and the estimate slips back only 2-4 px
    and stays there), or when ``consecutive`` of the last ``window`` lie ``anchored_px`` or more
    behind where the insertion began (an estimate that slides back a pixel a frame, which the
    sliding reference follows: a fault run at 175 px/mm slid 11 px in 1.3 s and the far wall
    gave first).  Frames at or over ``sustained_px`` behind, or ``ahead_px`` or more ahead, are kept
    out of the reference, so a slow retreat cannot drag it along, nor a doubtful tracker jumping
    ahead of the tip pull it forward (three such frames on a campaign insertion in tenting, and the
    estimate's return to the tip read as a 10 px retreat: a hold outside the vein).

    Parameters from replays of the insertions recorded in campaigns (throwaway scripts, not
    commands).  The jump rule (4 px, k 5, gap 1, 3 of 4), on the 177 insertions of the five
    session-10 campaigns: of 151 that punctured, 131 caught within the recorded frames (the
    earlier rule, reference right before and 3 in a row: 128), none before the true puncture, 2
    frames median delay.  The sustained rule (2.5 px on 5 of 8), on 377 insertions of ten
    campaigns (sessions 10-11): caught before the far wall gave in 11 of the 26 double punctures
    against 5 with the jump rule alone, fired before the true puncture in 4 of 318 (the jump rule
    alone: 0) and in 5 of the 59 insertions that never punctured (3); in campaigns on 96 trials
    (eight eyes of each of two scenario seeds) 71 successes and 3 double punctures against 66 and 5
    with the jump rule alone (out/trials_s48_sus, s49 against s45, s46).  The anchored rule (10 px,
    3 of 4), on 712 insertions of fifteen campaigns (sessions 10-12): 4 more punctures caught
    before the far wall gave, no more early fires (8 px: 2 more, 3 more early; 7 px: 9 more early).
    The ahead rule (4 px), on 667 insertions of the campaigns out/trials_s40-s57 (sessions
    10-12): on 7 of the 120 insertions that never punctured it fires instead of 11, the same 498
    of 547 punctures caught.

    The fading rule (session 28): the tracker's confidence on the last ``faded_count`` frames below
    ``faded_ratio`` of its median over the ``faded_window`` frames of the insertion before them, that
    median ``faded_floor`` or more (a tip tracked well until then), after ``faded_min`` frames.  On
    the 154 insertions of four campaigns (`rvc trials --eyes 4|8 --per-eye 6`, two codes) it fires
    before the true puncture in none, earlier than the other rules in 23 of the 131 punctures (0.1 s,
    median), and in 4 of the 5 whose far wall gave, before it did (the other rules: after the
    near wall's puncture, but too late to stop short of the far one).  Its ratio 0.55 (session 36,
    0.5 before): replayed on the 153 insertions of five campaigns (paper protocol twice, eight
    eyes, tilted, small veins; throwaway script) it fires before the true puncture in none (the
    lowest two-frame ratio before one: 0.636), earlier than the other rules in 13 of the
    punctures (2 frames, median), and before the far wall gave in 1 of the 3 double punctures
    (0.5: none; 0.6 and 0.7 fire earlier still, 0 and 2 of them before the puncture)."""

    def __init__(self, threshold_px: float = 4.0, k: int = 5, consecutive: int = 3, window: int = 4, gap: int = 1,
                 sustained_px: float = 2.5, sustained_count: int = 5, sustained_window: int = 8,
                 anchored_px: float = 10.0, min_confidence: float = 0.1, ahead_px: float = 4.0,
                 faded_ratio: float = 0.55, faded_count: int = 2, faded_window: int = 30, faded_floor: float = 0.7,
                 faded_min: int = 5):
        if (not 0 < sustained_px <= threshold_px <= anchored_px or k < 1 or not 1 <= consecutive <= window or gap < 0
                or not 1 <= sustained_count <= sustained_window or not 0 <= min_confidence < 1 or ahead_px <= 0
                or not 0 < faded_ratio < 1 or faded_count < 1 or not 1 <= faded_min <= faded_window
                or not 0 < faded_floor <= 1):
            raise ValueError(f"bad tip-retreat parameters: threshold_px={threshold_px}, k={k}, "
                             f"consecutive={consecutive}, window={window}, gap={gap}, sustained_px={sustained_px}, "
                             f"sustained_count={sustained_count}, sustained_window={sustained_window}, "
                             f"anchored_px={anchored_px}, min_confidence={min_confidence}, ahead_px={ahead_px}, "
                             f"faded_ratio={faded_ratio}, faded_count={faded_count}, faded_window={faded_window}, "
                             f"faded_floor={faded_floor}, faded_min={faded_min}")
        self.threshold_px, self.k, self.consecutive, self.window = threshold_px, k, consecutive, window
        self.sustained_px, self.sustained_count, self.sustained_window = sustained_px, sustained_count, sustained_window
        self.gap, self.anchored_px, self.min_confidence, self.ahead_px = gap, anchored_px, min_confidence, ahead_px
        self.faded_ratio, self.faded_count, self.faded_window = faded_ratio, faded_count, faded_window
        self.faded_floor, self.faded_min = faded_floor, faded_min
        self.reset()

    def reset(self, at_rest=()) -> None:
        """Start an insertion.  ``at_rest``: (tip px, kinematic tip xyz) of confident frames just
        before it, the robot still (the contact pause): they are the first reference, so that an
        estimate that falls back in the insertion's first frames (before ``k + gap`` of its own
        are in) is measured too."""
        self._frames: deque = deque(maxlen=self.k + self.gap)  # (tip px, robot xyz) of confident frames
        self._readings: deque = deque(maxlen=max(self.window, self.sustained_window))  # the last retreats, px
        self._anchored: deque = deque(maxlen=self.window)  # the last retreats from where the insertion began, px
        self._confidence: deque = deque(maxlen=self.faded_window + self.faded_count)  # the insertion's, every frame
        for px, xyz in list(at_rest)[-(self.k + self.gap):]:
            self._frames.append((np.asarray(px, float).copy(), np.asarray(xyz, float).copy()))
        self._anchor = list(self._frames)[-self.k:] if len(self._frames) >= 3 else []  # where the insertion began

    def _rule(self) -> str | None:
        """The first rule of :data:`RETREAT_RULES` that fires on the readings so far, or None."""
        last = list(self._readings)
        if sum(r >= self.threshold_px for r in last[-self.window:]) >= self.consecutive:
            return "jump"
        if sum(r >= self.sustained_px for r in last[-self.sustained_window:]) >= self.sustained_count:
            return "sustained"
        if sum(r >= self.anchored_px for r in self._anchored) >= self.consecutive:
            return "anchored"
        return "faded" if self._faded() else None

    def _faded(self) -> bool:
        """The fading rule of the class docstring."""
        c = list(self._confidence)
        if len(c) < self.faded_min + self.faded_count:
            return False
        before = float(np.median(c[:-self.faded_count]))
        return before >= self.faded_floor and all(x < self.faded_ratio * before for x in c[-self.faded_count:])

    def update(self, tip: TipEstimate | None, tip_xyz, axis, J: np.ndarray) -> RetreatReading:
        """Add a frame: ``tip_xyz`` the kinematic tip and ``axis`` the tool axis (robot frame; the
        insertion moves the tip along +axis), ``J`` px per m of robot XY."""
        self._confidence.append(0.0 if tip is None else float(tip.confidence))
        if tip is None or tip.confidence < self.min_confidence:
            return RetreatReading(None, self._rule())
        frame = (np.array([tip.u, tip.v]), np.asarray(tip_xyz, float).copy())
        reference = list(self._frames)[:self.k]
        if len(self._anchor) < self.k and len(self._frames) < self.k + self.gap:
            self._anchor.append(frame)
        if len(self._frames) < self.k + self.gap:
            self._frames.append(frame)
            return RetreatReading(None)
        forward = needle_heading_px(J, axis)
        self._anchored.append(-float(_unexplained([frame], self._anchor, J) @ forward))
        retreat = -float(_unexplained([frame], reference, J) @ forward)
        self._readings.append(retreat)
        if -self.ahead_px < retreat < self.sustained_px:
            self._frames.append(frame)
        return RetreatReading(retreat, self._rule())
