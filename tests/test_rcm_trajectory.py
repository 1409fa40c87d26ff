"""RCM trajectory optimisation (paper, Optimal Control Formulation)."""

import numpy as np
import pinocchio as pin
import pytest

from rvc.control.rcm_trajectory import RcmTrajectoryOptimizer, rcm_distance_m, rcm_error_m, rcm_goal_rotation

Q0 = np.array([0.001, -0.002, 0.0, 0.05, -0.1])
RCM_M = 0.02


@pytest.fixture(scope="module")
def start(kin):
    g = kin.tip_pose(Q0)
    return g.translation, g.rotation, g.translation - RCM_M * g.rotation[:, 2]


def moves(R0):
    return {"xy": np.array([1.0e-3, 0.5e-3, 0.0]), "z_lowering": np.array([0.0, 0.0, -1.0e-3]),
            "insertion": 1.5e-3 * R0[:, 2], "xyz_2mm": np.array([1.5e-3, -1.0e-3, -0.5e-3])}


def test_rcm_error_is_distance_of_rcm_from_tool_axis():
    R = pin.exp3(np.array([0.1, -0.2, 0.3]))
    p = np.array([0.01, 0.02, 0.0])
    assert rcm_error_m(p, R, p - 0.02 * R[:, 2]) < 1e-15
    assert rcm_error_m(p, R, p - 0.02 * R[:, 2] + 3e-6 * R[:, 0]) == pytest.approx(3e-6, rel=1e-9)
    rcm = p - 0.02 * R[:, 2] + np.array([2e-6, -1e-6, 4e-6])
    assert rcm_distance_m(p, R[:, 2], rcm) == rcm_error_m(p, R, rcm)  # the unchecked path, to the bit
    with pytest.raises(ValueError, match="rotation"):
        rcm_error_m(p, 2 * R, rcm)


def test_goal_rotation_is_reachable_and_points_through_rcm(kin):
    q1 = np.array([0.0, 0.0, 0.0, -0.2, 0.15])
    g1 = kin.tip_pose(q1)
    p_rcm = g1.translation - RCM_M * g1.rotation[:, 2]
    R = rcm_goal_rotation(kin, Q0, g1.translation, p_rcm)
    np.testing.assert_allclose(R, g1.rotation, atol=1e-10)
    assert rcm_error_m(g1.translation, R, p_rcm) < 1e-12
    rng = np.random.default_rng(0)  # any reachable axis from any start, across the horizontal-tip singularity
    for _ in range(30):
        q_goal, q_start = rng.uniform(kin.lower, kin.upper), rng.uniform(kin.lower, kin.upper)
        g = kin.tip_pose(q_goal)
        R = rcm_goal_rotation(kin, q_start, g.translation, g.translation - RCM_M * g.rotation[:, 2])
        np.testing.assert_allclose(R, g.rotation, atol=1e-9)


def test_goal_rotation_out_of_limits_or_degenerate_is_a_value_error(kin, start):
    p0, _, _ = start
    with pytest.raises(ValueError, match="no roll, tilt within"):
        rcm_goal_rotation(kin, Q0, p0, p0 + np.array([0.0, 0.015, -0.01]))  # axis tilted 56 deg sideways
    with pytest.raises(ValueError, match="coincide"):
        rcm_goal_rotation(kin, Q0, p0, p0)


@pytest.mark.parametrize("move", ["xy", "z_lowering", "insertion", "xyz_2mm"])
def test_plan_reaches_goal_at_rest_and_keeps_rcm(kin, opt, start, move):
    p0, R0, p_rcm = start
    p_goal = p0 + moves(R0)[move]
    R_goal = rcm_goal_rotation(kin, Q0, p_goal, p_rcm)
    traj = opt.solve(p0, R0, np.zeros(6), p_goal, R_goal, p_rcm, 1.0, warm_start=False)
    assert traj.success, traj.status
    assert traj.t.shape == (65,) and traj.p.shape == (65, 3) and traj.R.shape == (65, 3, 3)
    assert traj.V.shape == (65, 6) and traj.u.shape == (64, 6) and traj.duration_s == pytest.approx(1.0)
    np.testing.assert_allclose(traj.p[0], p0, atol=1e-12)
    assert np.linalg.norm(traj.p[-1] - p_goal) < 1e-6
    assert np.linalg.norm(pin.log3(R_goal.T @ traj.R[-1])) < 1e-5
    assert np.abs(traj.V[-1]).max() < 1e-5  # at rest: m/s and rad/s
    assert traj.rcm_errors_m().max() < 2e-6
    # the states obey the discrete rigid body: R_{k+1} = R_k exp(w_k h), p_{k+1} = p_k + R_k v_k h
    h = traj.t[1]
    for k in (0, 20, 63):
        np.testing.assert_allclose(traj.R[k + 1], traj.R[k] @ pin.exp3(traj.V[k, 3:] * h), atol=1e-9)
        np.testing.assert_allclose(traj.p[k + 1], traj.p[k] + traj.R[k] @ traj.V[k, :3] * h, atol=1e-10)


def test_plan_is_the_same_path_for_any_duration(kin, opt, start):
    p0, R0, p_rcm = start
    p_goal = p0 + moves(R0)["xy"]
    R_goal = rcm_goal_rotation(kin, Q0, p_goal, p_rcm)
    fast = opt.solve(p0, R0, np.zeros(6), p_goal, R_goal, p_rcm, 0.25, warm_start=False)
    slow = opt.solve(p0, R0, np.zeros(6), p_goal, R_goal, p_rcm, 2.0, warm_start=False)
    np.testing.assert_allclose(fast.p, slow.p, atol=1e-9)
    np.testing.assert_allclose(fast.V * 0.25, slow.V * 2.0, atol=1e-9)


def test_warm_start_and_mpc_replan_are_cheap(kin, opt, start):
    p0, R0, p_rcm = start
    p_goal = p0 + moves(R0)["xyz_2mm"]
    R_goal = rcm_goal_rotation(kin, Q0, p_goal, p_rcm)
    cold = opt.solve(p0, R0, np.zeros(6), p_goal, R_goal, p_rcm, 1.0, warm_start=False)
    warm = opt.solve(p0, R0, np.zeros(6), p_goal, R_goal, p_rcm, 1.0)
    assert warm.iterations < cold.iterations and warm.iterations <= 1
    k = 24  # re-plan from a mid-trajectory state, slightly off the plan
    replan = opt.replan(cold.p[k] + [2e-6, -1e-6, 0.0], cold.R[k], cold.V[k])
    assert replan.success and replan.iterations <= 4
    assert replan.duration_s == pytest.approx(1.0 - cold.t[k])
    assert np.linalg.norm(replan.p[-1] - p_goal) < 1e-6
    assert replan.rcm_errors_m().max() < 3e-6
    near_end = opt.replan(replan.p[-1], replan.R[-1], replan.V[-1])
    assert near_end.duration_s == pytest.approx(opt.min_duration_s)


def test_ipopt_fallback_agrees_with_fatrop(kin, opt, start):
    p0, R0, p_rcm = start
    p_goal = p0 + moves(R0)["z_lowering"]
    R_goal = rcm_goal_rotation(kin, Q0, p_goal, p_rcm)
    a = opt.solve(p0, R0, np.zeros(6), p_goal, R_goal, p_rcm, 1.0, warm_start=False)
    b = RcmTrajectoryOptimizer(solver="ipopt").solve(p0, R0, np.zeros(6), p_goal, R_goal, p_rcm, 1.0)
    assert b.success, b.status
    np.testing.assert_allclose(a.p, b.p, atol=1e-9)


def test_bad_inputs_are_value_errors_naming_them(opt, start):
    p0, R0, p_rcm = start
    good = dict(p0=p0, R0=R0, V0=np.zeros(6), p_goal=p0 + [1e-3, 0, 0], R_goal=R0, p_rcm=p_rcm, duration_s=1.0)
    bad = {"p0": dict(p0=[np.nan, 0, 0]), "R0": dict(R0=2 * R0), "V0": dict(V0=np.zeros(5)),
           "p_goal": dict(p_goal=p0 + [0.2, 0, 0]), "duration_s": dict(duration_s=0.0),
           "p_rcm": dict(p_rcm=p0 + [1e-4, 0, 0]), "R_goal": dict(R_goal=pin.exp3(np.array([2.0, 0.0, 0.0])))}
    for name, change in bad.items():
        with pytest.raises(ValueError, match=name):
            opt.solve(**{**good, **change})
    with pytest.raises(ValueError, match="solver"):
        RcmTrajectoryOptimizer(solver="snopt")
    with pytest.raises(ValueError, match="n_traj"):
        RcmTrajectoryOptimizer(n_traj=1)
    with pytest.raises(ValueError, match="replan"):
        RcmTrajectoryOptimizer(n_traj=4).replan(p0, R0, np.zeros(6))


@pytest.mark.slow  # importing crocoddyl takes about 3 s
def test_bench_reports_ours_and_crocoddyl_on_the_same_problem(opt):
    from rvc.control.bench import CROCODDYL_MISSING, bench_optimizer

    result = bench_optimizer(n_solves=2, n_crocoddyl=1, opt=opt)
    ours = result["ours"]
    assert ours["goal_error_um"] < 1.0 and ours["rcm_error_max_um"] < 2.0
    assert ours["warm_iterations_max"] < ours["cold_iterations_max"] and ours["mpc_replan_iterations_max"] <= 4
    croc = result["crocoddyl"]
    if croc == CROCODDYL_MISSING:
        return
    assert croc["cost_rel_diff"] < 1e-8 and croc["max_path_diff_um"] < 1e-3
    assert result["ratio_crocoddyl_over_ours_cold"] > 0
