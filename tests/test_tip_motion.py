"""The tip-motion cues (rvc/perception/tip_motion.py): the contact cue is quiet while the
tip moves as the robot's travel explains, fires when it slides, ignores doubtful
estimates and detector glitches; the puncture cue fires when the tip estimate falls
back along the needle and stays there, not on a glitch or a tip that keeps up."""

import numpy as np
import pytest

from rvc.perception.tip_motion import GrazeWatch, TipRetreat, UnexplainedTipMotion
from rvc.types import TipEstimate

J = 136e3 * np.eye(2)  # px per m of robot XY (136 px/mm)
DZ = 6.7e-6  # lowering per frame at 0.2 mm/s and 30 Hz


def _lower(det, n, slide_per_frame_px=0.0, start_slide_at=None, xy_step_m=0.0, noise=0.4, seed=0,
           slide_dir=(1.0, 0.0), heading=None, noise_v=None):
    """Frames of a lowering along -Z (plus an XY drift of the robot in u), the tip optionally sliding along
    ``slide_dir``; ``heading`` (the needle's image direction) is passed to the cue; ``noise_v`` the scatter in v
    (default ``noise``)."""
    rng = np.random.default_rng(seed)
    xyz = np.array([0.0, 0.0, 1e-3])
    slid, out = 0.0, []
    for i in range(n):
        xyz = xyz + np.array([xy_step_m, 0.0, -DZ])
        if start_slide_at is not None and i >= start_slide_at:
            slid += slide_per_frame_px
        u = 320.0 + J[0, 0] * xyz[0] + slid * slide_dir[0] + rng.normal(0, noise)
        v = 240.0 + slid * slide_dir[1] + rng.normal(0, noise if noise_v is None else noise_v)
        out.append(det.update(TipEstimate(u, v, 0.9, i / 30), xyz, J, 1e-3 - xyz[2], heading))
    return out


def _contact():
    return UnexplainedTipMotion(2.5, window_m=40e-6)


def test_quiet_while_the_tip_only_descends_or_follows_the_robot():
    assert not any(r.fired for r in _lower(_contact(), 120))
    assert not any(r.fired for r in _lower(_contact(), 120, xy_step_m=2e-6))  # explained by J


def test_fires_soon_after_the_tip_starts_sliding():
    readings = _lower(_contact(), 120, slide_per_frame_px=0.5, start_slide_at=60)
    first = next(i for i, r in enumerate(readings) if r.fired)
    assert 60 < first <= 60 + 12  # 2.5 px of slide at 0.5 px per frame, plus the medians' lag
    assert readings[first].motion_px == pytest.approx(3.0, abs=1.5)


def test_a_slide_across_the_needle_fires_before_one_along_it():
    """The needle points along +u: a sideways skid of 1.6 px fires the across test (1.2 px), though under
    the 2.5 px threshold; the same along the needle does not, nor does scatter along it of a blurred tip end."""
    det = lambda: UnexplainedTipMotion(2.5, window_m=40e-6, across_px=1.2)  # noqa: E731
    sideways = _lower(det(), 120, slide_per_frame_px=0.2, start_slide_at=60, slide_dir=(0.0, 1.0), heading=(1, 0))
    first = next(i for i, r in enumerate(sideways) if r.fired)
    assert 60 < first <= 60 + 14 and sideways[first].motion_px < 2.5
    no_heading = _lower(det(), 120, slide_per_frame_px=0.2, start_slide_at=60, slide_dir=(0.0, 1.0))
    assert not any(r.fired for r in no_heading[:first + 1])  # no heading: the 2.5 px test only
    along = _lower(det(), 120, slide_per_frame_px=0.2, start_slide_at=60, heading=(1, 0))
    assert not any(r.fired for r in along[:first + 1])
    assert not any(r.fired for r in _lower(det(), 200, noise=0.9, noise_v=0.15, heading=(1, 0), seed=4))


def test_ignores_low_confidence_frames_and_glitch_jumps():
    det = _contact()
    assert det.update(TipEstimate(1.0, 1.0, 0.1, 0.0), np.zeros(3), J, 0.0).motion_px is None
    assert not any(r.fired for r in _lower(det, 60))
    z = 1e-3 - 60 * DZ
    jumps = [det.update(TipEstimate(420.0, 320.0, 0.9, 2.0), [0, 0, z - k * DZ], J, 1e-3 - z + k * DZ)
             for k in range(1, 7)]
    assert not any(r.fired for r in jumps)  # 100 px is the detector jumping, not a slide


def test_rejects_bad_parameters():
    with pytest.raises(ValueError, match="tip-motion"):
        UnexplainedTipMotion(0.0, window_m=40e-6)
    with pytest.raises(ValueError, match="tip-motion"):
        UnexplainedTipMotion(9.0, window_m=40e-6, max_jump_px=8.0)
    with pytest.raises(ValueError, match="across_px"):
        UnexplainedTipMotion(2.0, window_m=40e-6, across_px=0.0)


def test_an_xy_move_between_lowering_steps_is_explained_by_the_medians_of_the_same_frames():
    det = _contact()
    rng = np.random.default_rng(3)
    xyz = np.array([0.0, 0.0, 1e-3])
    fired = []
    for i in range(80):
        if i == 40:
            xyz = xyz + np.array([20e-6, 0.0, 0.0])  # a realignment: 2.7 px of image motion the robot made
        xyz = xyz - np.array([0.0, 0.0, DZ])
        u = 320.0 + J[0, 0] * xyz[0] + rng.normal(0, 0.3)
        fired.append(det.update(TipEstimate(u, 240.0, 0.9, i / 30), xyz, J, 1e-3 - xyz[2]).fired)
    assert not any(fired)


AXIS = np.array([np.cos(np.radians(30)), 0.0, -np.sin(np.radians(30))])  # insertion: forward (+u) and down
STEP = 0.05e-3 / 30 * AXIS  # 0.05 mm/s at 30 Hz


def _insert(det, n, retreat_at=None, retreat_px=10.0, back_after=None, lag=0.0, noise=0.5, seed=0, spikes=()):
    """Frames of an insertion along AXIS; from frame ``retreat_at`` the estimate sits ``retreat_px``
    behind the tip (until ``back_after``; a sequence: px behind on each frame from ``retreat_at``);
    ``lag`` px per frame of tip falling behind the robot (tenting); on frames ``spikes`` the estimate
    is back where the tip is."""
    rng = np.random.default_rng(seed)
    xyz, out = np.array([0.0, 0.0, -1e-3]), []
    for i in range(n):
        xyz = xyz + STEP
        u = 320.0 + J[0, 0] * xyz[0] - lag * i + rng.normal(0, noise)
        if retreat_at is not None and retreat_at <= i < (back_after if back_after is not None else n) and i not in spikes:
            u -= retreat_px[min(i - retreat_at, len(retreat_px) - 1)] if np.ndim(retreat_px) else retreat_px
        out.append(det.update(TipEstimate(u, 240.0 + rng.normal(0, noise), 0.8, i / 30), xyz, AXIS, J))
    return out


def test_retreat_is_quiet_while_the_tip_keeps_up_or_lags_in_tenting():
    assert not any(r.fired for r in _insert(TipRetreat(), 90))
    assert not any(r.fired for r in _insert(TipRetreat(), 90, lag=0.1))  # 9 px of lag, but gradual


def test_retreat_fires_within_a_few_frames_of_the_tip_vanishing():
    readings = _insert(TipRetreat(), 90, retreat_at=50)
    first = next(i for i, r in enumerate(readings) if r.fired)
    assert 50 <= first <= 50 + 3
    assert readings[first].retreat_px == pytest.approx(10.0, abs=2.0)
    assert readings[first].rule == "jump" and not any(r.rule for r in readings[:first])


def test_retreat_that_builds_over_frames_or_flickers_is_still_caught_promptly():
    """The recorded punctures: the estimate often falls back over two or three frames (3, 5, 8 px) and
    flickers back to the tip now and then; the delayed reference and the 3-of-4 rule see both."""
    building = _insert(TipRetreat(), 90, retreat_at=50, retreat_px=[3.0, 5.0, 8.0, 10.0])
    assert 51 <= next(i for i, r in enumerate(building) if r.fired) <= 54
    flicker = _insert(TipRetreat(), 90, retreat_at=50, spikes=(51, 54))
    assert 50 <= next(i for i, r in enumerate(flicker) if r.fired) <= 53
    in_a_row = _insert(TipRetreat(consecutive=3, window=3, gap=0), 90, retreat_at=50, spikes=(51, 54))
    assert next(i for i, r in enumerate(in_a_row) if r.fired) >= 56  # the earlier rule: each flicker restarts it


def test_a_small_retreat_that_stays_is_caught_by_the_sustained_rule():
    """Where the tip stays half visible in the blood the estimate slips back only ~3 px and stays."""
    readings = _insert(TipRetreat(), 90, retreat_at=50, retreat_px=3.0)
    first = next(i for i, r in enumerate(readings) if r.fired)
    assert 54 <= first <= 57 and readings[first].rule == "sustained"
    jump_only = TipRetreat(sustained_px=4.0, sustained_count=8, sustained_window=8)
    assert not any(r.fired for r in _insert(jump_only, 90, retreat_at=50, retreat_px=3.0))


def test_retreat_ignores_a_two_frame_glitch_and_doubtful_frames():
    assert not any(r.fired for r in _insert(TipRetreat(), 90, retreat_at=50, back_after=52))
    det = TipRetreat()
    assert det.update(TipEstimate(1.0, 1.0, 0.05, 0.0), np.zeros(3), AXIS, J).retreat_px is None


def test_retreat_rejects_bad_parameters():
    with pytest.raises(ValueError, match="tip-retreat"):
        TipRetreat(threshold_px=0.0)
    with pytest.raises(ValueError, match="tip-retreat"):
        TipRetreat(consecutive=0)
    with pytest.raises(ValueError, match="tip-retreat"):
        TipRetreat(consecutive=5, window=4)
    with pytest.raises(ValueError, match="tip-retreat"):
        TipRetreat(gap=-1)
    with pytest.raises(ValueError, match="tip-retreat"):
        TipRetreat(sustained_px=5.0)  # above the jump threshold
    with pytest.raises(ValueError, match="tip-retreat"):
        TipRetreat(sustained_count=9)


def test_retreat_measures_from_the_contact_pause_when_the_insertion_starts_with_a_jump():
    """Debris over the tip as the insertion starts: without the frames of the contact pause the
    reference is built from the jumped estimate and the cue stays blind (a fault run's double puncture)."""
    def jumped(prior):
        det = TipRetreat()
        xyz = np.array([0.0, 0.0, -1e-3])
        det.reset([((320.0 + J[0, 0] * xyz[0], 240.0), xyz)] * 4 if prior else ())
        out = []
        for i in range(20):
            xyz = xyz + STEP
            out.append(det.update(TipEstimate(320.0 + J[0, 0] * xyz[0] - 17.0, 240.0, 0.6, i / 30), xyz, AXIS, J))
        return out
    assert not any(r.fired for r in jumped(prior=False))
    primed = jumped(prior=True)
    assert next(i for i, r in enumerate(primed) if r.fired) <= 4


def test_an_estimate_that_slides_back_slowly_is_caught_against_where_the_insertion_began():
    """Half a pixel a frame: the sliding reference follows it (the jump and sustained rules stay quiet),
    the anchored rule fires once the estimate is 10 px behind where the insertion began."""
    slide = [0.5 * (i + 1) for i in range(60)]
    unanchored = TipRetreat(anchored_px=1e9)
    assert not any(r.fired for r in _insert(unanchored, 90, retreat_at=30, retreat_px=slide, noise=0.2))
    readings = _insert(TipRetreat(), 90, retreat_at=30, retreat_px=slide, noise=0.2)
    assert 30 + 19 <= next(i for i, r in enumerate(readings) if r.fired) <= 30 + 23


def test_estimates_that_jump_ahead_of_the_tip_stay_out_of_the_reference():
    """A doubtful tracker jumping 11 px *ahead* of the tip for three frames (a campaign insertion in
    tenting on eye 3): kept in the reference they dragged it forward, and the estimate's return to the
    tip read as a 10 px retreat (a hold outside the vein)."""
    spikes = dict(retreat_at=50, retreat_px=-11.0, back_after=53, noise=0.3)
    assert any(r.fired for r in _insert(TipRetreat(ahead_px=1e9), 90, **spikes))
    assert not any(r.fired for r in _insert(TipRetreat(), 90, **spikes))
    with pytest.raises(ValueError, match="tip-retreat"):
        TipRetreat(ahead_px=0.0)


def _insert_confidence(det, confidences):
    """An insertion along AXIS with the estimate on the tip and the given confidence on each frame."""
    xyz, out = np.array([0.0, 0.0, -1e-3]), []
    for i, c in enumerate(confidences):
        xyz = xyz + STEP
        out.append(det.update(TipEstimate(320.0 + J[0, 0] * xyz[0], 240.0, c, i / 30), xyz, AXIS, J))
    return out


def test_the_tracker_losing_a_well_tracked_tip_is_the_puncture():
    """The fading rule: the tip under the blood, the tracker's confidence collapses while its estimate
    may stay on the tip (no retreat to see)."""
    collapse = _insert_confidence(TipRetreat(), [0.85] * 40 + [0.3] * 10)
    assert next(i for i, r in enumerate(collapse) if r.fired) == 41  # the second faded frame
    assert not any(r.fired for r in _insert_confidence(TipRetreat(), [0.85] * 40 + [0.3] + [0.85] * 9))  # a dip
    # a tip tracked doubtfully all along (below the floor): the same fall is no evidence
    assert not any(r.fired for r in _insert_confidence(TipRetreat(), [0.6] * 40 + [0.2] * 10))
    assert not any(r.fired for r in _insert_confidence(TipRetreat(), [0.85] * 40 + [0.5] * 10))  # not 0.55 of it
    # the tip sinking into the blood of a tilted campaign's vein (session 36): 0.52, then 0.45 and 0.21 of a
    # 0.85 track; at a ratio of 0.5 the cue waited for two frames under 0.43 and the far wall gave first
    sinking = _insert_confidence(TipRetreat(), [0.85] * 40 + [0.52, 0.45, 0.21, 0.62, 0.64])
    assert next(i for i, r in enumerate(sinking) if r.fired) == 42
    assert not any(r.fired for r in _insert_confidence(TipRetreat(faded_ratio=0.5), [0.85] * 40 + [0.52, 0.45, 0.21, 0.62]))
    with pytest.raises(ValueError, match="tip-retreat"):
        TipRetreat(faded_ratio=1.5)


def _servo(watch, n, skid_px=0.0, noise=0.8, seed=0, glitch_px=None):
    """Frames of an XY alignment moving the robot 3 um a frame along X (0.4 px at 136 px/mm); a
    grazing tip sticks and springs ``skid_px`` back and forth across the motion every 4 frames, a
    glitching tracker jumps ``glitch_px`` off on every other frame."""
    rng = np.random.default_rng(seed)
    fired = []
    for i in range(n):
        xyz = np.array([3e-6 * i, 0.0, 1e-3])
        u, v = 320.0 + J[0, 0] * xyz[0] + rng.normal(0, noise), 240.0 + rng.normal(0, noise)
        v += skid_px * ((i // 4) % 2)
        if glitch_px is not None and i % 2:
            u += glitch_px
        fired.append(watch.update(TipEstimate(u, v, 0.9, i / 30), xyz, J))
    return fired


def test_graze_watch_is_quiet_while_the_tip_follows_the_robot_and_fires_on_a_dragged_tip():
    assert not any(_servo(GrazeWatch(), 120))
    fired = _servo(GrazeWatch(), 120, skid_px=15.0)
    assert any(fired) and fired.index(True) < 45  # within 1.5 s of skidding


def test_graze_watch_ignores_tracker_glitches_and_doubtful_frames_and_restarts_on_reset():
    assert not any(_servo(GrazeWatch(), 120, glitch_px=30.0))  # beyond max_jump_px: the tracker, not the tip
    still = GrazeWatch()  # an estimate held on a static look-alike while the robot moves: decoy_watch's case
    assert not any(still.update(TipEstimate(320.0, 240.0, 0.9, i / 30), np.array([20e-6 * i, 0.0, 1e-3]), J)
                   for i in range(120))
    w = GrazeWatch()
    _servo(w, 20, skid_px=15.0)
    w.reset()
    assert not w.update(TipEstimate(320.0, 240.0, 0.9, 0.0), np.zeros(3), J)
    assert not any(w.update(TipEstimate(320.0 + 15 * (i % 2), 240.0, 0.2, i / 30), np.zeros(3), J) for i in range(60))


def test_graze_watch_rejects_bad_parameters():
    for bad in (dict(threshold_px=0.0), dict(threshold_px=25.0), dict(count=40), dict(gap=0), dict(min_confidence=1.0)):
        with pytest.raises(ValueError, match="graze-watch"):
            GrazeWatch(**bad)
