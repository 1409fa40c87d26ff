"""Body-Jacobian trajectory tracking (paper, Robot Control), closed loop on the kinematics."""

import numpy as np
import pytest

from rvc.control.rcm_trajectory import rcm_error_m, rcm_goal_rotation
from rvc.control.tracker import TrajectoryTracker

Q0 = np.array([0.0, 0.001, -0.001, -0.08, 0.12])


@pytest.fixture(scope="module")
def plan(kin, opt):
    """A 1.2 mm XY-and-down move with the RCM 20 mm up the tool axis."""
    g = kin.tip_pose(Q0)
    p_rcm = g.translation - 0.02 * g.rotation[:, 2]
    p_goal = g.translation + np.array([0.8e-3, -0.8e-3, -0.4e-3])
    R_goal = rcm_goal_rotation(kin, Q0, p_goal, p_rcm)
    return opt.solve(g.translation, g.rotation, np.zeros(6), p_goal, R_goal, p_rcm, 1.0), p_goal


def test_joint_velocities_reproduce_a_reachable_twist(kin):
    tracker = TrajectoryTracker(kin)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(kin.lower * 0.8, kin.upper * 0.8)
        qd_true = rng.uniform(-0.3, 0.3, 5) * kin.velocity_limit
        V = kin.body_jacobian(q) @ qd_true
        qd = tracker.twist_to_joint_velocities(q, V)
        np.testing.assert_allclose(kin.body_jacobian(q) @ qd, V, atol=1e-12)
        np.testing.assert_allclose(qd, qd_true, atol=1e-10)


def test_joint_velocities_are_scaled_into_the_limits_keeping_direction(kin):
    tracker = TrajectoryTracker(kin)
    qd_big = np.array([3.0, -1.0, 0.5, 0.2, 0.1]) * kin.velocity_limit
    qd = tracker.twist_to_joint_velocities(Q0, kin.body_jacobian(Q0) @ qd_big)
    assert np.all(np.abs(qd) <= kin.velocity_limit * (1 + 1e-12))
    np.testing.assert_allclose(qd, qd_big / 3.0, atol=1e-12)


def test_tracked_index_is_closest_plus_lookahead(kin, plan):
    traj, _ = plan
    tracker = TrajectoryTracker(kin, lookahead=2 * traj.t[1])
    _, index = tracker.joint_velocities(Q0, traj)
    assert index == 2
    with pytest.raises(ValueError, match="V"):
        tracker.twist_to_joint_velocities(Q0, np.full(6, np.nan))
    with pytest.raises(ValueError, match="gain"):
        TrajectoryTracker(kin, gain=0.0)


@pytest.mark.parametrize("mpc", [False, True])
def test_closed_loop_at_camera_rate_reaches_goal_keeping_rcm_then_stops(kin, opt, plan, mpc):
    """The loop of the paper at 30 Hz: (MPC: re-plan from the measured state,) track, hold qdot."""
    traj, p_goal = plan
    opt.solve(traj.p[0], traj.R[0], np.zeros(6), p_goal, traj.R[-1], traj.p_rcm, 1.0)
    tracker = TrajectoryTracker(kin)
    q, qd, cycle, rcm = Q0.copy(), np.zeros(5), 1 / 30, []
    for c in range(90):
        if mpc and c > 0:
            g = kin.tip_pose(q)
            traj = opt.replan(g.translation, g.rotation, kin.body_jacobian(q) @ qd, elapsed_s=cycle)
        qd, index = tracker.joint_velocities(q, traj)
        if not qd.any():
            break
        for _ in range(33):  # the robot holds qdot for the cycle (ideal PID), 1 ms Euler steps
            q = q + qd * 1e-3
            g = kin.tip_pose(q)
            rcm.append(rcm_error_m(g.translation, g.rotation, traj.p_rcm))
    else:
        pytest.fail("the tracker never commanded zero at the goal")
    assert index == len(traj.t) - 1 and c < 60
    assert np.linalg.norm(kin.tip_pose(q).translation - p_goal) < 1e-6
    assert max(rcm) < 3e-6
