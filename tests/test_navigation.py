"""Every transition of the navigation step function (paper, Navigation Logic)."""

import dataclasses

import numpy as np
import pytest

from rvc.control.visual_servo import BroydenJacobian
from rvc.procedure import navigation as nav
from rvc.procedure.navigation import Command, NavState, Observation, Phase, ProcedureParams
from rvc.types import TipEstimate

P = ProcedureParams(mpc=False, settle_frames=3, lower_speed_m_s=0.2e-3)  # lowered faster than it re-lowers after a drift
AXIS = np.array([np.cos(np.radians(25)), 0.0, -np.sin(np.radians(25))])


def obs(t, px=(320.0, 240.0), xyz=(0.0, 0.0, 1e-3), conf=1.0, **kw):
    tip = None if px is None else TipEstimate(px[0], px[1], conf, t)
    return Observation(t=t, tip_xyz=np.array(xyz, float), tip_axis=AXIS, tip=tip, **kw)


# a Jacobian learnt in an earlier procedure (the identity here): the first alignment needs no probe
LEARNT = dataclasses.replace(BroydenJacobian.initial(), updates=1)


def ready(goal=(320.0, 240.0)) -> NavState:
    s = nav.set_goal(NavState(servo=LEARNT), goal)
    assert s.phase is Phase.IDLE
    s = nav.set_rcm(s, [0.0, 0.0, 0.02])
    assert s.phase is Phase.READY
    return s


def run(state, observations, params=P):
    cmds = []
    for o in observations:
        state, c = nav.step(state, o, params)
        cmds.append(c)
    return state, cmds


def started(goal=(320.0, 240.0)):
    s, c = nav.step(ready(goal), obs(0.0, request="start"), P)
    assert s.phase is Phase.ALIGN and s.event == "start"
    return s


def lowering():
    s, cmds = run(started(), [obs(0.1 * k) for k in range(1, 3)])  # the Start frame is the first of 3
    assert s.phase is Phase.LOWER and cmds[-1].start_contact and cmds[-1].motion == "move"
    return s, cmds[-1]


def test_start_needs_goal_and_rcm_and_only_once():
    s, c = nav.step(nav.set_goal(NavState(), (10, 10)), obs(0.0, request="start"), P)
    assert s.phase is Phase.IDLE and "start refused" in s.message and c.motion == "none"
    s, c = nav.step(started(), obs(0.1, request="start"), P)
    assert s.phase is Phase.ALIGN and "already running" in s.message
    with pytest.raises(ValueError, match="before Start"):
        nav.set_goal(s, (1, 1))
    with pytest.raises(ValueError, match="before Start"):
        nav.set_rcm(s, (0, 0, 0))
    with pytest.raises(ValueError, match="unknown operator request"):
        nav.step(s, obs(0.2, request="fly"), P)
    with pytest.raises(ValueError, match="finite"):
        nav.set_goal(NavState(), (float("nan"), 1))


def test_align_averages_at_rest_then_servos_toward_the_goal():
    s = started(goal=(330.0, 240.0))
    s, cmds = run(s, [obs(0.1 * k) for k in range(1, 3)])
    assert [c.motion for c in cmds] == ["none", "move"]
    dp = cmds[-1].waypoint[:2]
    assert dp[0] > 0 and abs(dp[1]) < 1e-12  # identity prior: +u is +x
    assert cmds[-1].speed_m_s == P.align_speed_m_s
    s, c = nav.step(s, obs(0.4, motion_done=False), P)  # moving: no new decision (no MPC)
    assert c.motion == "none" and s.phase is Phase.ALIGN


def test_mpc_retargets_a_running_move_on_the_median_of_the_last_frames():
    params = dataclasses.replace(P, mpc=True)
    s, _ = nav.step(ready((400.0, 240.0)), obs(0.0, request="start"), params)
    # one wild estimate among good ones (far right of the goal) does not steer the move
    s, cmds = run(s, [obs(0.1, motion_done=False), obs(0.133, px=(500.0, 240.0), motion_done=False),
                      obs(0.167, motion_done=False)], params)
    assert [c.motion for c in cmds] == ["none", "none", "move"]
    assert cmds[-1].waypoint[0] > 0  # toward the goal, 80 px to the right of the (median) tip
    s, c = nav.step(s, obs(0.2, px=(399.5, 240.0), motion_done=False), params)
    assert c.motion == "none"  # near the goal: the move runs on


def test_aligned_lowers_in_eta_steps_and_realigns_on_drift():
    s, c = lowering()
    assert c.waypoint[2] == pytest.approx(1e-3 - P.eta_m)
    # a drift past alpha but within drift_px (the tracker's own error) does not re-align
    s, cmds = run(s, [obs(0.4 + 0.1 * k, px=(321.5, 240.0), xyz=(0, 0, 0.96e-3)) for k in range(3)])
    assert P.alpha_px < 1.5 < P.drift_px
    assert s.phase is Phase.LOWER and cmds[-1].waypoint[2] == pytest.approx(0.92e-3)
    s, cmds = run(s, [obs(0.8 + 0.1 * k, px=(323.0, 240.0), xyz=(0, 0, 0.92e-3)) for k in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift" and cmds[-1].motion == "move"
    np.testing.assert_allclose(cmds[-1].waypoint, [0, 0, 0.92e-3 + P.drift_lift_m])  # lift off first
    up = (0, 0, 0.92e-3 + P.drift_lift_m)
    s, c = nav.step(s, obs(1.1, px=(323.0, 240.0), xyz=up, contact=True, motion_done=False), P)
    assert s.phase is Phase.ALIGN and c.motion == "none"  # lifting: the NCC's drop there is the lift-off
    s, cmds = run(s, [obs(1.2 + 0.1 * k, px=(323.0, 240.0), xyz=up) for k in range(3)])
    assert s.phase is Phase.ALIGN and cmds[-1].motion == "move" and cmds[-1].waypoint[0] < 0  # back toward the goal
    s, cmds = run(s, [obs(1.5 + 0.1 * k, xyz=up) for k in range(3)])
    assert s.phase is Phase.LOWER and s.event == "realigned" and not cmds[-1].start_contact
    # the surface is near: the lowering goes on at relower_speed_m_s
    assert P.relower_speed_m_s < P.lower_speed_m_s and cmds[-1].speed_m_s == P.relower_speed_m_s
    # drifting again well below the first drift: a drift; re-align, and the NCC may fire while re-aligning
    low = (0, 0, 0.92e-3 - P.redrift_depth_m - 1e-5)
    s, _ = run(s, [obs(1.8 + 0.1 * k, px=(323.0, 240.0), xyz=low) for k in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift" and s.lifting
    s, _ = nav.step(s, obs(2.1, px=(323.0, 240.0), xyz=low), P)
    s, c = nav.step(s, obs(2.2, contact=True, motion_done=False), P)
    assert s.phase is Phase.CONTACT and s.message == "contact (NCC drop)" and c.motion == "stop"


def test_each_lowering_step_takes_a_share_of_a_drift_within_drift_px_out_in_xy():
    """The microscope's tilt against robot Z walks the tip in the image as the needle lowers: every eta step
    also servos lowering_servo_gain of the settled drift out, at most lowering_servo_max_px a step."""
    s, _ = lowering()
    J = LEARNT.J
    s, cmds = run(s, [obs(0.4 + 0.1 * k, px=(320.6, 240.0), xyz=(0, 0, 0.96e-3)) for k in range(3)])
    assert s.phase is Phase.LOWER and cmds[-1].motion == "move"
    np.testing.assert_allclose(J @ cmds[-1].waypoint[:2], [-P.lowering_servo_gain * 0.6, 0.0], atol=1e-9)
    assert cmds[-1].waypoint[2] == pytest.approx(0.96e-3 - P.eta_m)
    # a larger drift, still within drift_px: the step is capped
    s, cmds = run(s, [obs(0.8 + 0.1 * k, px=(320.0, 241.8), xyz=(0, 0, 0.92e-3)) for k in range(3)])
    assert s.phase is Phase.LOWER
    np.testing.assert_allclose(J @ cmds[-1].waypoint[:2], [0.0, -P.lowering_servo_max_px], atol=1e-9)
    with pytest.raises(ValueError, match="lowering_servo_gain must be at most 1"):
        ProcedureParams(lowering_servo_gain=1.5)
    with pytest.raises(ValueError, match="lowering_servo_max_px must be finite and > 0"):
        ProcedureParams(lowering_servo_max_px=0.0)


def test_a_tracker_jump_while_lowering_is_not_a_drift_unless_it_lasts():
    """An estimate lowering_jump_px from the goal is left out of the drift's median for up to max_jump_frames
    frames in a row (a tracker flickering onto a look-alike); held longer, it is the tip: a drift."""
    s, _ = lowering()
    far = (320.0 + P.lowering_jump_px + 4.0, 240.0)
    t = 0.4
    for _ in range(3):  # flicker: every other frame on the look-alike
        s, c = nav.step(s, obs(t, px=far, xyz=(0, 0, 0.96e-3)), P)
        assert s.phase is Phase.LOWER and c.motion == "none" and s.jump_frames == 1
        s, c = nav.step(s, obs(t + 0.05, xyz=(0, 0, 0.96e-3)), P)
        assert s.phase is Phase.LOWER and s.jump_frames == 0
        t += 0.1
    assert c.motion == "move" and c.waypoint[2] == pytest.approx(0.96e-3 - P.eta_m)  # the good frames lowered on
    s, cmds = run(s, [obs(t + 0.05 * k, px=far, xyz=(0, 0, 0.92e-3)) for k in range(P.max_jump_frames)])
    assert s.phase is Phase.LOWER and all(c.motion == "none" for c in cmds)
    s, cmds = run(s, [obs(t + 0.5 + 0.05 * k, px=far, xyz=(0, 0, 0.92e-3)) for k in range(P.settle_frames)])
    assert s.phase is Phase.ALIGN and s.event == "drift"


def test_a_second_drift_at_the_depth_of_the_first_is_contact():
    s, _ = lowering()
    s, _ = run(s, [obs(0.4 + 0.1 * k, px=(323.0, 240.0), xyz=(0, 0, 0.96e-3)) for k in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift"
    up = (0, 0, 0.96e-3 + P.drift_lift_m)
    s, _ = run(s, [obs(0.7 + 0.1 * k, xyz=up) for k in range(3)])  # lifted, settled on the goal
    assert s.phase is Phase.LOWER and s.event == "realigned"
    s, c = run(s, [obs(1.1 + 0.1 * k, px=(323.0, 240.0), xyz=(0, 0, 0.95e-3), ncc_drop=0.03) for k in range(3)])
    assert s.phase is Phase.CONTACT and c[-1].motion == "stop" and "deflected again" in s.message
    np.testing.assert_allclose(s.contact_xyz, [0, 0, 0.95e-3])


def test_a_second_drift_with_the_needles_look_unchanged_lowers_on_until_a_cue_fires():
    """The tracker biased forward at one depth in free space (NCC drop under redrift_min_drop) is no contact."""
    s, _ = lowering()
    s, _ = run(s, [obs(0.4 + 0.1 * k, px=(323.0, 240.0), xyz=(0, 0, 0.96e-3)) for k in range(3)])
    up = (0, 0, 0.96e-3 + P.drift_lift_m)
    s, _ = run(s, [obs(0.7 + 0.1 * k, xyz=up) for k in range(3)])
    assert s.phase is Phase.LOWER and s.event == "realigned"
    s, c = run(s, [obs(1.1 + 0.1 * k, px=(323.0, 240.0), xyz=(0, 0, 0.95e-3), ncc_drop=0.01) for k in range(3)])
    assert s.phase is Phase.LOWER and c[-1].motion == "move"
    assert c[-1].waypoint[2] == pytest.approx(0.95e-3 - P.eta_m) and c[-1].waypoint[0] == 0  # down, no XY servo
    on = (0, 0, 0.935e-3)  # on the way down, within redrift_depth_m of the first drift
    s, c = run(s, [obs(1.4 + 0.1 * k, px=(323.0, 240.0), xyz=on, ncc_drop=0.01 + 0.005 * k) for k in range(3)])
    assert s.phase is Phase.CONTACT and "deflected again" in s.message  # the drop reached 0.02 on the third
    np.testing.assert_allclose(s.contact_xyz, on)
    # deeper than redrift_depth_m below the first drift the same drift is a new one: lift and re-align
    s, _ = run(lowering()[0], [obs(0.4 + 0.1 * k, px=(323.0, 240.0), xyz=(0, 0, 0.96e-3)) for k in range(3)])
    deep = (0, 0, 0.96e-3 - P.redrift_depth_m - 1e-5)
    s, c = run(s, [obs(0.7 + 0.1 * k, xyz=(0, 0, 1.04e-3)) for k in range(3)]
               + [obs(1.0 + 0.1 * k, px=(323.0, 240.0), xyz=deep, ncc_drop=0.01) for k in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift" and s.lifting and s.drift_z == pytest.approx(deep[2])


def test_a_backward_drift_is_realigned_in_place_and_never_taken_for_contact():
    s, _ = lowering()
    for k, t in enumerate((0.4, 0.8)):  # twice at the same depth, behind the tip (the needle points to +u)
        s, cmds = run(s, [obs(t + 0.1 * j, px=(317.0, 240.0), xyz=(0, 0, 0.96e-3)) for j in range(3)])
        assert s.phase is Phase.ALIGN and s.event == "drift" and not s.lifting and s.drift_z is None
        assert cmds[-1].motion == "move" and cmds[-1].waypoint[2] == pytest.approx(0.96e-3)  # XY only
        s, _ = run(s, [obs(t + 0.3 + 0.02 * j, xyz=(0, 0, 0.96e-3)) for j in range(3)])
        assert s.phase is Phase.LOWER


def test_a_backward_drift_below_an_earlier_drift_lifts_off_before_re_aligning():
    """Session 32, a paper campaign's trial 19: re-aligned in place 33 um below the lowering's first drift, the
    tip on the tissue was dragged through both walls of the vein."""
    s, _ = lowering()
    s, _ = run(s, [obs(0.4 + 0.1 * j, px=(317.0, 240.0), xyz=(0, 0, 0.96e-3)) for j in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift" and not s.lifting  # the first: in place
    s, _ = run(s, [obs(0.7 + 0.02 * j, xyz=(0, 0, 0.96e-3)) for j in range(3)])
    assert s.phase is Phase.LOWER
    below = (0, 0, 0.96e-3 - 20e-6)
    s, cmds = run(s, [obs(0.8 + 0.1 * j, px=(317.0, 240.0), xyz=below) for j in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift" and s.lifting
    np.testing.assert_allclose(cmds[-1].waypoint, [0, 0, below[2] + P.drift_lift_m])


def test_lowering_far_below_the_first_drift_without_a_contact_stops():
    """Session 32, a paper campaign's trial 19: a re-alignment in the tissue punctured both walls unseen, and
    eleven more drifts took the needle 1.2 mm past the contact."""
    s, _ = lowering()
    s, _ = run(s, [obs(0.4 + 0.1 * j, px=(317.0, 240.0), xyz=(0, 0, 0.96e-3)) for j in range(3)])  # backward
    assert s.phase is Phase.ALIGN and s.first_drift_z == pytest.approx(0.96e-3)
    s, _ = run(s, [obs(0.7 + 0.02 * j, xyz=(0, 0, 0.96e-3)) for j in range(3)])
    deeper = (0, 0, 0.96e-3 - P.redrift_depth_m - 1e-5)  # a forward drift further down: lift, re-align
    s, _ = run(s, [obs(0.8 + 0.1 * j, px=(323.0, 240.0), xyz=deeper) for j in range(3)])
    assert s.event == "drift" and s.first_drift_z == pytest.approx(0.96e-3) and s.drift_z == pytest.approx(deeper[2])
    s, _ = run(s, [obs(1.1 + 0.1 * j, xyz=(0, 0, deeper[2] + P.drift_lift_m)) for j in range(3)])
    assert s.phase is Phase.LOWER
    s, c = nav.step(s, obs(1.5, xyz=(0, 0, 0.96e-3 - P.max_past_drift_m + 1e-5), motion_done=False), P)
    assert s.phase is Phase.LOWER
    s, c = nav.step(s, obs(1.6, xyz=(0, 0, 0.96e-3 - P.max_past_drift_m - 1e-5), motion_done=False), P)
    assert s.phase is Phase.ABORTED and c.motion == "stop" and "first drifted" in s.message


def test_a_backward_drift_with_the_needles_look_changed_is_the_tenting_wall_contact():
    s, _ = lowering()
    below = P.backward_drift_min_drop - 0.005
    s, cmds = run(s, [obs(0.4 + 0.1 * j, px=(317.0, 240.0), xyz=(0, 0, 0.96e-3), ncc_drop=below) for j in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift"  # the look barely changed: a drift, re-aligned
    s, _ = run(s, [obs(0.7 + 0.02 * j, xyz=(0, 0, 0.96e-3)) for j in range(3)])
    assert s.phase is Phase.LOWER
    s, c = run(s, [obs(0.8 + 0.1 * j, px=(317.0, 240.0), xyz=(0, 0, 0.95e-3), ncc_drop=P.backward_drift_min_drop)
                   for j in range(3)])
    assert s.phase is Phase.CONTACT and c[-1].motion == "stop" and "fell back" in s.message
    np.testing.assert_allclose(s.contact_xyz, [0, 0, 0.95e-3])


def test_every_lowering_from_an_alignment_restarts_the_tip_slide_cue():
    s, c = lowering()
    assert c.start_contact and c.restart_slide
    s, _ = run(s, [obs(0.4 + 0.1 * j, px=(317.0, 240.0), xyz=(0, 0, 0.96e-3)) for j in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift"
    s, c = run(s, [obs(0.7 + 0.02 * j, xyz=(0, 0, 0.96e-3)) for j in range(3)])
    assert s.phase is Phase.LOWER and s.event == "realigned" and c[-1].restart_slide and not c[-1].start_contact


def test_contact_stops_then_inserts_along_the_needle_axis():
    s, _ = lowering()
    s, c = nav.step(s, obs(0.5, contact=True, motion_done=False, xyz=(0, 0, 0.98e-3)), P)
    assert s.phase is Phase.CONTACT and c.motion == "stop"
    s, c = nav.step(s, obs(0.55), P)
    assert s.phase is Phase.CONTACT and c.motion == "none"  # settling
    s, c = nav.step(s, obs(0.7), P)
    assert s.phase is Phase.INSERT and c.start_puncture and c.speed_m_s == P.insert_speed_m_s
    np.testing.assert_allclose(c.waypoint - [0, 0, 0.98e-3], P.max_insertion_m * AXIS)
    s, c = nav.step(s, obs(0.8, motion_done=False), P)
    assert s.phase is Phase.INSERT and c.motion == "none"
    s, c = nav.step(s, obs(0.9, puncture=True, motion_done=False), P)
    assert s.phase is Phase.PUNCTURE and c.motion == "stop" and s.message == "puncture (puncture network)"
    s, c = nav.step(s, obs(0.95), P)
    assert s.phase is Phase.HOLD and c.motion == "stop"
    s, c = nav.step(s, obs(1.0, request="retract"), P)
    assert s.phase is Phase.RETRACT and c.motion == "move"
    np.testing.assert_allclose(c.waypoint - [0, 0, 1e-3], -P.retract_m * AXIS)
    s, c = nav.step(s, obs(1.5), P)
    assert s.phase is Phase.IDLE and s.goal_px is None and s.rcm_m is not None


def test_insertion_cap_without_puncture_aborts():
    s, _ = lowering()
    s, _ = run(s, [obs(0.5, contact=True), obs(0.7)])
    assert s.phase is Phase.INSERT
    s, c = nav.step(s, obs(1.5, motion_done=True), P)
    assert s.phase is Phase.ABORTED and "insertion cap" in s.message and c.motion == "stop"


def _inserting_with_a_camera():
    """An insertion begun at (0, 0, 0.98 mm) with a Jacobian of 136 px/mm (identity axes)."""
    s, _ = lowering()
    s = dataclasses.replace(s, servo=dataclasses.replace(s.servo, J=np.eye(2) * 136e3))
    c0 = np.array([0, 0, 0.98e-3])
    s, _ = run(s, [obs(0.5, contact=True, xyz=c0), obs(0.7, xyz=c0), obs(0.8, xyz=c0, motion_done=False)])
    assert s.phase is Phase.INSERT and s.insert_from is not None
    return s, c0


def test_an_insertion_cap_with_the_tip_moving_as_the_robot_moved_it_goes_back_and_lowers_again_once():
    s, c0 = _inserting_with_a_camera()
    end = c0 + 95e-6 * AXIS  # the tip went where the robot took it: 95 um * cos 25 deg * 136 px/mm = 11.7 px
    s, c = nav.step(s, obs(1.5, px=(320.0 + 11.0, 240.0), xyz=end, motion_done=True), P)
    assert s.phase is Phase.ALIGN and s.event == "retry" and "not on the vein" in s.message and s.retries == 1
    # out of the tissue along the needle, as Retract does (a move across the axis, or a re-alignment with the
    # tip still in a vessel it had entered unseen, cut the far wall); re-aligning on the tissue drags the tip
    up = end - P.retract_m * AXIS
    assert c.motion == "move" and np.allclose(c.waypoint, up)
    assert s.contact_xyz is None and s.lifting and s.rearm
    s, c = nav.step(s, obs(1.6, xyz=end, motion_done=False, contact=True), P)
    assert s.phase is Phase.ALIGN and c.motion == "none"  # the old template's drop is no contact meanwhile
    # out: re-aligned on settled frames, then lowering with a new NCC template
    s, cmds = run(s, [obs(1.7 + 0.02 * k, xyz=up, contact=True) for k in range(4)])
    assert [c.start_contact for c in cmds] == [False, False, True, False]  # aligned on the third settled frame
    assert s.phase is Phase.CONTACT and not s.rearm  # then the new template's own drop is contact again
    # the second cap ends it
    s, _ = run(s, [obs(2.2, xyz=c0 - [0, 0, 40e-6]), obs(2.3, xyz=c0 - [0, 0, 40e-6], motion_done=False)])
    assert s.phase is Phase.INSERT
    s, c = nav.step(s, obs(3.5, px=(331.0, 240.0), xyz=c0 - [0, 0, 40e-6] + 95e-6 * AXIS), P)
    assert s.phase is Phase.ABORTED and "insertion cap" in s.message and c.motion == "stop"


def test_an_insertion_cap_with_the_estimate_fallen_back_is_no_retry():
    s, c0 = _inserting_with_a_camera()
    s, c = nav.step(s, obs(1.5, px=(314.0, 240.0), xyz=c0 + 95e-6 * AXIS), P)  # behind: perhaps in the vein
    assert s.phase is Phase.ABORTED and "insertion cap" in s.message
    none = ProcedureParams(mpc=False, settle_frames=3, insertion_retries=0)
    s, c0 = _inserting_with_a_camera()
    s, c = nav.step(s, obs(1.5, px=(331.0, 240.0), xyz=c0 + 95e-6 * AXIS), none)
    assert s.phase is Phase.ABORTED
    with pytest.raises(ValueError, match="insertion_retries"):
        ProcedureParams(insertion_retries=-1)


def test_the_tip_vanishing_into_the_vein_stops_the_insertion_saying_so():
    s, _ = lowering()
    s, _ = run(s, [obs(0.5, contact=True), obs(0.7)])
    assert s.phase is Phase.INSERT
    inserting = s
    s, c = nav.step(s, obs(0.8, retreat_puncture=True, motion_done=False), P)
    assert s.phase is Phase.PUNCTURE and c.motion == "stop" and s.message == "puncture (tip vanished into the vein)"
    s, c = nav.step(s, obs(0.85), P)
    assert s.phase is Phase.HOLD and c.motion == "stop"
    # the message names the rule of the tip-retreat cue that fired (the weakest, a slip that stays, is told apart)
    s, _ = nav.step(inserting, obs(0.8, retreat_puncture=True, retreat_rule="sustained", motion_done=False), P)
    assert s.message == "puncture (tip vanished into the vein: it slipped back and stayed)"


def test_an_unseen_tip_pauses_the_insertion_resumes_it_and_then_stops_it():
    s, _ = lowering()
    s, c = run(s, [obs(0.5, contact=True, xyz=(0, 0, 0.98e-3)), obs(0.7, xyz=(0, 0, 0.98e-3))])
    assert s.phase is Phase.INSERT
    end = c[-1].waypoint
    s, c = nav.step(s, obs(0.8, conf=0.0, motion_done=False, tip_cover="glare"), P)  # glare over the tip
    assert s.phase is Phase.INSERT and c.motion == "stop" and s.message == "tip not seen under glare: insertion paused"
    s, c = nav.step(s, obs(0.9, conf=0.01), P)  # still unseen, at rest: no cap abort, no motion
    assert s.phase is Phase.INSERT and c.motion == "none"
    s, c = nav.step(s, obs(1.0, xyz=(0, 0, 0.97e-3), motion_done=True), P)  # seen again: on to the same end
    assert s.phase is Phase.INSERT and c.motion == "move" and c.speed_m_s == P.insert_speed_m_s
    np.testing.assert_allclose(c.waypoint, end)
    s, c = nav.step(s, obs(1.1, px=None, motion_done=False), P)
    assert c.motion == "stop"
    s, c = nav.step(s, obs(1.1 + P.tip_lost_s + 0.05, px=None, xyz=(0, 0, 0.97e-3), tip_cover="blood or debris"), P)
    assert s.phase is Phase.ABORTED and c.motion == "stop"
    assert "tip lost for more than 0.5 s under blood or debris while inserting" in s.message and "past contact" in s.message


def test_tip_slide_ends_the_lowering_saying_which_cue_fired():
    s, _ = lowering()
    s, c = nav.step(s, obs(0.5, slide_contact=True, motion_done=False), P)
    assert s.phase is Phase.CONTACT and c.motion == "stop" and s.message == "contact (tip slide)"
    s, _ = run(s, [obs(0.7)])
    assert s.phase is Phase.INSERT


def test_alignment_that_never_converges_aborts():
    s = started(goal=(400.0, 240.0))
    s, c = nav.step(s, obs(P.align_limit_s + 0.1, motion_done=False), P)
    assert s.phase is Phase.ABORTED and "could not align" in s.message and c.motion == "stop"


def test_a_first_alignment_stalled_within_drift_px_lowers_after_align_stall_s():
    """Unsure estimates 1.5 px off the goal: no lowering before align_stall_s, lowering after it
    (the estimates sharpen nearer the retina); 3 px off (past drift_px) it keeps servoing."""
    def settle(t0, px):  # the first decision on settled estimates
        s = started()
        for k in range(P.settle_frames):
            s, c = nav.step(s, obs(t0 + 0.1 * k, px=px, conf=0.3), P)
            if c.motion != "none":
                return s, c
        raise AssertionError("no decision")

    s, c = settle(1.0, (321.5, 240.0))
    assert s.phase is Phase.ALIGN and c.motion == "move" and c.waypoint[2] == pytest.approx(1e-3)
    s, c = settle(P.align_stall_s + 0.1, (323.0, 240.0))
    assert s.phase is Phase.ALIGN and c.waypoint[2] == pytest.approx(1e-3)  # past drift_px: servo on
    s, c = settle(P.align_stall_s + 0.1, (321.5, 240.0))
    assert s.phase is Phase.LOWER and s.event == "aligned" and c.start_contact
    assert c.waypoint[2] == pytest.approx(1e-3 - P.eta_m)


def test_realignment_during_lowering_that_never_converges_aborts():
    s, _ = lowering()
    s, _ = run(s, [obs(0.8 + 0.1 * k, px=(323.0, 240.0), xyz=(0, 0, 0.96e-3)) for k in range(3)])
    assert s.phase is Phase.ALIGN and s.event == "drift"
    drift_t = s.phase_t
    s, c = nav.step(s, obs(drift_t + P.realign_limit_s - 0.1, px=(323.0, 240.0), motion_done=False), P)
    assert s.phase is Phase.ALIGN
    s, c = nav.step(s, obs(drift_t + P.realign_limit_s + 0.1, px=(323.0, 240.0), motion_done=False), P)
    assert s.phase is Phase.ABORTED and "could not re-align" in s.message and c.motion == "stop"


def test_lowering_cap_aborts():
    s, _ = lowering()
    s, c = nav.step(s, obs(0.5, xyz=(0, 0, 1e-3 - P.max_lowering_m - 1e-5), motion_done=False), P)
    assert s.phase is Phase.ABORTED and "no contact" in s.message


def test_a_dead_reckoned_tip_meets_the_tissue_by_the_ncc_drop_alone_at_its_own_threshold():
    """Session 32, a tilted campaign's trial 16: reckoned (no slide to see), the drop stayed under the card's
    gamma and the lowering went on 2.3 mm past the contact."""
    drop = P.reckoned_contact_drop + 0.01
    s, _ = lowering()
    s, c = nav.step(s, obs(0.5, ncc_drop=drop, motion_done=False), P)
    assert s.phase is Phase.LOWER  # a tip seen: its slide, not this drop, says contact
    s, c = nav.step(s, obs(0.6, ncc_drop=drop, tip_reckoned=True, motion_done=False), P)
    assert s.phase is Phase.CONTACT and c.motion == "stop" and s.message == "contact (NCC drop, the tip dead-reckoned)"


def test_a_dead_reckoned_lowering_that_meets_nothing_stops_asking_for_another_goal():
    deep = (0, 0, 1e-3 - P.max_reckoned_lowering_m - 1e-5)
    s, _ = lowering()
    s, c = nav.step(s, obs(0.5, xyz=deep, ncc_drop=0.01, motion_done=False), P)
    assert s.phase is Phase.LOWER
    s, c = nav.step(s, obs(0.6, xyz=deep, ncc_drop=0.01, tip_reckoned=True, motion_done=False), P)
    assert s.phase is Phase.ABORTED and c.motion == "stop" and "click a goal farther" in s.message


def test_tip_lost_holds_then_aborts():
    s = started()
    s, c = nav.step(s, obs(0.1, px=None), P)
    assert s.phase is Phase.ALIGN and c.motion == "stop"
    s, c = nav.step(s, obs(0.2, conf=0.01), P)  # low confidence counts as unseen
    assert s.phase is Phase.ALIGN and c.motion == "stop"
    s, c = nav.step(s, obs(0.7, px=None), P)
    assert s.phase is Phase.ABORTED and "tip lost" in s.message


def test_stop_estop_reset_and_time_limit():
    for make in (started, lambda: lowering()[0]):
        s, c = nav.step(make(), obs(5.0, request="stop"), P)
        assert s.phase is Phase.ABORTED and "operator" in s.message and c.motion == "stop"
    for s0 in (NavState(), ready(), started(), lowering()[0]):
        s, c = nav.step(s0, obs(5.0, request="estop"), P)
        assert s.phase is Phase.ESTOPPED and c.motion == "stop"
    s, c = nav.step(started(), obs(0.1, request="reset"), P)
    assert s.phase is Phase.ALIGN and "reset refused" in s.message
    s, c = nav.step(nav.step(started(), obs(0.1, request="estop"), P)[0], obs(0.2, request="reset"), P)
    assert s.phase is Phase.IDLE and s.goal_px is None
    s, c = nav.step(started(), obs(P.time_limit_s + 1), P)
    assert s.phase is Phase.ABORTED and "time limit" in s.message


def test_parameters_are_validated():
    with pytest.raises(ValueError, match="eta_m"):
        ProcedureParams(eta_m=0)
    with pytest.raises(ValueError, match="gamma"):
        ProcedureParams(gamma=1.5)
    assert Command().motion == "none"


def test_mpc_lowering_queues_the_next_step_before_the_last_ends():
    params = dataclasses.replace(P, mpc=True)
    s, _ = run(nav.step(ready(), obs(0.0, request="start"), params)[0], [obs(0.1), obs(0.2)], params)
    assert s.phase is Phase.LOWER
    z_wp = s.waypoint[2]
    s, cmds = run(s, [obs(t, xyz=(0, 0, z_wp + 30e-6), motion_done=False) for t in (0.3, 0.33, 0.36)], params)
    assert [c.motion for c in cmds] == ["none"] * 3  # more than eta/2 still to go
    s, c = nav.step(s, obs(0.4, xyz=(0, 0, z_wp + 10e-6), motion_done=False), params)
    assert c.motion == "move" and c.waypoint[2] == pytest.approx(z_wp - params.eta_m)
    # a plan that runs ahead of lower_speed_m_s (rest-to-rest plans queued mid-way start moving) waits: one eta
    # step per eta / lower_speed_m_s seconds
    z_wp = s.waypoint[2]
    period = params.eta_m / params.lower_speed_m_s
    s, c = nav.step(s, obs(0.4 + 0.5 * period, xyz=(0, 0, z_wp + 10e-6), motion_done=False), params)
    assert c.motion == "none"
    s, c = nav.step(s, obs(0.4 + period, xyz=(0, 0, z_wp + 10e-6), motion_done=False), params)
    assert c.motion == "move" and c.waypoint[2] == pytest.approx(z_wp - params.eta_m)


def test_mpc_lowering_goes_on_from_where_a_tip_unseen_stop_left_the_robot():
    params = dataclasses.replace(P, mpc=True)
    s, _ = run(nav.step(ready(), obs(0.0, request="start"), params)[0], [obs(0.1), obs(0.2)], params)
    z_wp = s.waypoint[2]
    s, c = nav.step(s, obs(0.3, px=None, xyz=(0, 0, z_wp + 30e-6), motion_done=False), params)
    assert s.phase is Phase.LOWER and c.motion == "stop" and s.waypoint is None
    # seen again, the robot at rest 30 um above the old waypoint: the next step starts from here
    s, cmds = run(s, [obs(t, xyz=(0, 0, z_wp + 30e-6)) for t in (0.33, 0.36, 0.4)], params)
    moves = [c for c in cmds if c.motion == "move"]
    assert moves and moves[0].waypoint[2] == pytest.approx(z_wp + 30e-6 - params.eta_m)


def test_an_alignment_that_overshoots_the_goal_halves_its_steps():
    """A Jacobian three times too small in u makes every step overshoot; each settled error that points
    back past the goal halves the step, down to min_servo_gain, so the alignment converges."""
    goal = np.array([320.0, 240.0])
    s = started(tuple(goal))
    xyz, t, gains, errors = np.array([0.0, 0.0, 1e-3]), 0.0, [], []
    J_true = np.diag([3.0, 1.0]) * nav.BroydenJacobian.initial().J  # the estimate starts at the identity prior
    px = goal + np.array([12.0, 0.0])
    for _ in range(60):
        t += 0.1
        s, c = nav.step(s, obs(t, px=tuple(px), xyz=tuple(xyz), motion_done=True), dataclasses.replace(P, beta=1e-9))
        if c.motion == "move" and s.phase is Phase.ALIGN:
            px = px + J_true @ (c.waypoint[:2] - xyz[:2])
            xyz = c.waypoint.copy()
            gains.append(s.servo_gain)
            errors.append(float(px[0] - goal[0]))
        if s.phase is not Phase.ALIGN:
            break
    assert s.phase is Phase.LOWER  # aligned
    assert gains[0] == 1.0 and min(gains) == P.min_servo_gain
    assert errors[:2] == pytest.approx([-24.0, 12.0]) and abs(errors[-1]) <= P.alpha_px  # overshot, then damped


def test_the_hold_withdraws_the_needle_when_the_eye_moves_under_it():
    s, _ = lowering()
    s, _ = run(s, [obs(0.5, contact=True), obs(0.7), obs(0.8, retreat_puncture=True), obs(0.85)])
    assert s.phase is Phase.HOLD
    s, c = nav.step(s, obs(0.9, focus_change=-0.05), P)  # the focus watch below its threshold: nothing moves
    assert s.phase is Phase.HOLD and c.motion == "none"
    s, c = nav.step(s, obs(1.0, focus_change=-0.2, eye_moved=True), P)
    assert s.phase is Phase.RETRACT and s.event == "withdrawn" and c.motion == "move"
    assert "eye moved" in s.message and "20 %" in s.message
    np.testing.assert_allclose(c.waypoint - [0, 0, 1e-3], -P.retract_m * AXIS)
    assert c.speed_m_s == P.retract_speed_m_s
    s, c = nav.step(s, obs(1.5), P)
    assert s.phase is Phase.IDLE and "eye moved" in s.message  # the reason stays on screen


def _first_moves(s, J_true, t, count):
    """Step a started procedure with the tip seen through ``J_true`` from (320, 240) px at robot XY 0
    until it has made ``count`` moves (at most 12 frames); the state, the moves, and the robot's xyz."""
    xyz, moves = np.array([0.0, 0.0, 1e-3]), []
    for _ in range(12):
        t += 0.1
        s, c = nav.step(s, obs(t, px=tuple(np.array([320.0, 240.0]) + J_true @ xyz[:2]), xyz=tuple(xyz)), P)
        if c.motion == "move":
            moves.append(c.waypoint - xyz)
            xyz = c.waypoint
            if len(moves) == count:
                break
    return s, moves, xyz


def test_with_no_jacobian_learnt_the_first_alignment_probes_x_and_y_then_servos_on_the_result():
    """The simulated microscope's image v runs along robot -Y: from the identity prior the first
    servo step would move the tip away from the goal in v."""
    J_true = np.diag([150e3, -150e3])
    s = nav.set_rcm(nav.set_goal(NavState(), (400.0, 100.0)), [0.0, 0.0, 0.02])
    s, _ = nav.step(s, obs(0.0, request="start"), P)
    s, moves, xyz = _first_moves(s, J_true, 0.0, 3)
    np.testing.assert_allclose(moves[0], [P.probe_step_m, 0, 0], atol=1e-12)
    np.testing.assert_allclose(moves[1], [0, P.probe_step_m, 0], atol=1e-12)
    np.testing.assert_allclose(s.servo.J, J_true, rtol=1e-6)
    assert s.servo.updates == 1 and s.phase is Phase.ALIGN
    tip = np.array([320.0, 240.0]) + J_true @ (xyz - moves[2])[:2]  # where the tip was when the servo step was planned
    seen = J_true @ moves[2][:2]  # the image motion the step makes: straight at the goal
    want = np.array([400.0, 100.0]) - tip
    assert float(seen @ want) / (np.linalg.norm(seen) * np.linalg.norm(want)) == pytest.approx(1.0, abs=1e-9)


def _probe_run(tip_px, n=9):
    """A first alignment's probe with the tip estimate given by ``tip_px(robot xyz)``."""
    s = nav.set_rcm(nav.set_goal(NavState(), (400.0, 100.0)), [0.0, 0.0, 0.02])
    s, _ = nav.step(s, obs(0.0, request="start"), P)
    xyz, t, cmds = np.array([0.0, 0.0, 1e-3]), 0.0, []
    for _ in range(n):
        t += 0.1
        s, c = nav.step(s, obs(t, px=tip_px(xyz), xyz=tuple(xyz)), P)
        cmds.append(c)
        if c.motion == "move":
            xyz = c.waypoint
        if s.phase is not Phase.ALIGN or (c.motion == "move" and len(s.probe) == nav.PROBE_POINTS):
            break  # stopped, or the first servo step after the probe
    return s, cmds


def test_a_probe_whose_tip_does_not_move_stops_saying_the_detector_is_not_on_the_needle():
    """The tracker stuck on a decoy (the same pixel after every move): servoing on it walked the
    needle out of view (session 19); the procedure stops instead, and nothing more moves."""
    s, cmds = _probe_run(lambda xyz: (300.0, 200.0))
    assert s.phase is Phase.ABORTED and "did not follow the probe moves (0 and 0 px" in s.message
    assert cmds[-1].motion == "stop" and sum(c.motion == "move" for c in cmds) == 2  # the two probe moves only
    assert s.servo.updates == 0


def test_a_probe_cut_short_by_a_stop_starts_over_at_the_next_start():
    """E-stopped during the probe's X move and reset, the next Start probed from the first
    procedure's stale points: the tip had not moved between them, and the procedure stopped on
    "did not follow the probe moves (0 and 1 px" (rvc bench's E-stop part, session 22)."""
    J_true = np.diag([150e3, -150e3])
    s, cmds = _probe_run(lambda xyz: tuple(np.array([320.0, 240.0]) + J_true @ xyz[:2]), n=2)
    assert len(s.probe) == 1 and cmds[-1].motion == "move"
    s, _ = nav.step(s, obs(1.0, request="estop"), P)
    s, _ = nav.step(s, obs(1.1, request="reset"), P)
    s = nav.set_rcm(nav.set_goal(s, (400.0, 100.0)), [0.0, 0.0, 0.02])
    s, _ = nav.step(s, obs(1.2, request="start"), P)
    assert s.phase is Phase.ALIGN and s.probe == ()
    s, moves, _ = _first_moves(s, J_true, 1.2, 2)
    np.testing.assert_allclose(moves, [[P.probe_step_m, 0, 0], [0, P.probe_step_m, 0]], atol=1e-12)


def test_a_probe_move_cut_short_while_the_tip_was_unseen_is_made_again_before_its_point_is_taken():
    """A tilted campaign's trial 6 (session 33): the tip unseen for a frame stopped the X move 5 um
    into it, the probe took its point there anyway, and stopped on "did not follow the probe moves
    (1 and 59 px"."""
    J_true = np.diag([150e3, -150e3])
    tip = lambda xyz: tuple(np.array([320.0, 240.0]) + J_true @ np.asarray(xyz)[:2])
    s = nav.set_rcm(nav.set_goal(NavState(), (400.0, 100.0)), [0.0, 0.0, 0.02])
    s, _ = nav.step(s, obs(0.0, request="start"), P)
    here = (0.0, 0.0, 1e-3)
    s, cmds = run(s, [obs(0.1 * k, px=tip(here), xyz=here) for k in range(1, 3)])
    assert cmds[-1].motion == "move" and np.allclose(cmds[-1].waypoint, [P.probe_step_m, 0, 1e-3])
    nearly = (5e-6, 0.0, 1e-3)  # the move stopped 5 um in: the tip unseen
    s, c = nav.step(s, obs(0.3, px=None, xyz=nearly), P)
    assert c.motion == "stop" and "tip not seen" in s.message
    s, cmds = run(s, [obs(0.4 + 0.1 * k, px=tip(nearly), xyz=nearly) for k in range(3)])
    assert len(s.probe) == 1 and cmds[-1].motion == "move"
    np.testing.assert_allclose(cmds[-1].waypoint, [P.probe_step_m, 0, 1e-3], atol=1e-12)  # the X move again
    xyz, t = cmds[-1].waypoint, 0.7
    while len(s.probe) < nav.PROBE_POINTS and t < 3.0:  # the X move made, then the Y move
        t += 0.1
        s, c = nav.step(s, obs(t, px=tip(xyz), xyz=tuple(xyz)), P)
        xyz = c.waypoint if c.motion == "move" else xyz
    assert s.phase is Phase.ALIGN and s.servo.updates == 1
    np.testing.assert_allclose(s.servo.J, J_true, rtol=1e-6)


def test_a_probe_with_small_tip_motion_leaves_the_prior_to_broyden():
    """7 px per 300 um move: the needle (a low magnification), but too little motion for the
    finite differences; the alignment goes on from the prior."""
    s, cmds = _probe_run(lambda xyz: tuple(np.array([300.0, 200.0]) + 7.0 / P.probe_step_m * xyz[:2]))
    assert s.phase is Phase.ALIGN and s.servo.updates == 0 and len(s.probe) == nav.PROBE_POINTS
    np.testing.assert_allclose(s.servo.J, BroydenJacobian.initial().J)
    assert cmds[-1].motion == "move"  # the first servo step


def test_a_servo_that_would_walk_the_tip_away_from_where_it_started_stops():
    """A learnt Jacobian and an estimate that does not follow the tip: each step goes 0.5 mm further;
    the waypoint beyond max_align_travel_m from Start is refused."""
    s = started(goal=(400.0, 100.0))
    xyz, t, moves = np.array([0.0, 0.0, 1e-3]), 0.0, 0
    for _ in range(200):
        t += 0.1
        s, c = nav.step(s, obs(t, px=(300.0, 200.0), xyz=tuple(xyz)), P)
        if c.motion == "move":
            xyz, moves = c.waypoint, moves + 1
        if s.phase is not Phase.ALIGN:
            break
    assert s.phase is Phase.ABORTED and "from where it started (at most 6 mm)" in s.message
    assert np.linalg.norm(xyz[:2]) <= P.max_align_travel_m and moves == int(P.max_align_travel_m / P.max_align_step_m)


def test_an_eye_moving_under_the_lowered_needle_withdraws_it_before_any_insertion():
    s, _ = lowering()
    s, c = nav.step(s, obs(0.5, focus_change=-0.2, eye_moved=True, contact=True, motion_done=False), P)
    assert s.phase is Phase.RETRACT and s.event == "withdrawn" and "during the lowering" in s.message
    assert c.motion == "move" and not c.start_puncture
    s, _ = lowering()
    s, _ = nav.step(s, obs(0.5, contact=True), P)
    assert s.phase is Phase.CONTACT
    s, c = nav.step(s, obs(0.7, focus_change=0.2, eye_moved=True), P)  # in the contact pause: no insertion
    assert s.phase is Phase.RETRACT and "during the contact" in s.message and not c.start_puncture


def test_the_insertion_withdraws_the_needle_when_the_eye_moves_under_it():
    s, _ = lowering()
    s, _ = run(s, [obs(0.5, contact=True), obs(0.7)])
    assert s.phase is Phase.INSERT
    s, c = nav.step(s, obs(0.8, focus_change=0.3, eye_moved=True, puncture=True, motion_done=False), P)
    assert s.phase is Phase.RETRACT and "during the insertion" in s.message and c.motion == "move"


def test_a_look_alike_found_near_the_goal_aborts_asking_for_another_goal():
    s = started(goal=(320.0, 240.0))
    s, c = nav.step(s, obs(0.1, px=(330.0, 240.0), decoy_px=(331.0, 250.0)), P)  # 14.9 px from the goal
    assert s.phase is Phase.ABORTED and c.motion == "stop"
    assert "15 px from the goal" in s.message and "click a goal farther" in s.message
    far = started(goal=(320.0, 240.0))
    far, _ = nav.step(far, obs(0.1, px=(330.0, 240.0), decoy_px=(340.0, 240.0)), P)  # 20 px: left out, go on
    assert far.phase is Phase.ALIGN


def test_a_first_alignment_dragging_the_tip_on_the_tissue_lifts_it_then_servos_on_and_stops_after_the_last_lift():
    s = started(goal=(300.0, 240.0))
    s, c = nav.step(s, obs(0.1, graze=True), P)
    assert s.phase is Phase.ALIGN and s.event == "graze" and s.lifting and s.graze_lifts == 1
    assert "dragged on the tissue" in s.message
    assert c.motion == "move" and np.allclose(c.waypoint, [0.0, 0.0, 1e-3 + P.graze_lift_m])
    s, c = nav.step(s, obs(0.2, xyz=(0.0, 0.0, 1.05e-3), graze=True, motion_done=False), P)  # lifting: nothing new
    assert s.lifting and s.graze_lifts == 1 and c.motion == "none"
    s, c = run(s, [obs(0.3 + 0.1 * k, xyz=(0.0, 0.0, 1.1e-3)) for k in range(3)])  # off the tissue: servo on
    assert s.phase is Phase.ALIGN and not s.lifting and c[-1].motion == "move" and c[-1].waypoint[0] < 0
    for k in range(2, P.max_graze_lifts + 1):
        s = dataclasses.replace(s, lifting=False)
        s, c = nav.step(s, obs(1.0 + k, graze=True), P)
        assert s.graze_lifts == k and s.lifting
    s = dataclasses.replace(s, lifting=False)
    s, c = nav.step(s, obs(9.0, graze=True), P)
    assert s.phase is Phase.ABORTED and c.motion == "stop" and "still drags on the tissue" in s.message
    assert nav.step(ready(), obs(10.0, request="start"), P)[0].graze_lifts == 0  # a new Start counts again


def test_the_graze_cue_is_not_acted_on_once_lowering_began():
    s, _ = lowering()
    s, c = nav.step(s, obs(0.5, graze=True), P)
    assert s.phase is Phase.LOWER and s.graze_lifts == 0
