"""Broyden uncalibrated visual servoing (paper eq. broyden, visual_servoing) on a synthetic camera."""

import numpy as np
import pytest

from rvc.control.visual_servo import BroydenJacobian, ServoParams, observe, probe_jacobian, servo_step


def camera(rotation_deg: float, px_per_mm: float, offset=(320.0, 240.0)):
    c, s = np.cos(np.radians(rotation_deg)), np.sin(np.radians(rotation_deg))
    K = px_per_mm * 1e3 * np.array([[c, -s], [s, c]]) @ np.diag([1.0, -1.0])
    return K, (lambda p: K @ p + np.asarray(offset))


def servo(est, project, p, goal, params, steps=30):
    for _ in range(steps):
        est = observe(est, p, project(p), params)
        p = p + servo_step(est, goal, project(p), params, max_step_m=0.5e-3)
    return est, p


@pytest.mark.parametrize("rotation", [0.0, 35.0, 90.0, 180.0, -120.0])
def test_converges_from_identity_to_the_true_jacobian(rotation):
    K, project = camera(rotation, 150.0)
    params = ServoParams()
    est, p = BroydenJacobian.initial(), np.zeros(2)
    for goal in ([420, 200], [250, 330], [380, 380], [300, 150]):  # several goals excite both directions
        est, p = servo(est, project, p, np.array(goal, float), params)
        assert np.linalg.norm(project(p) - goal) < 0.05
    assert est.updates > 3
    assert np.linalg.norm(est.J - K) / np.linalg.norm(K) < 0.15


def test_adapts_to_a_magnification_change_without_recalibration():
    K, project = camera(20.0, 136.33)
    params = ServoParams()
    est, p = servo(BroydenJacobian.initial(), project, np.zeros(2), np.array([400.0, 300.0]), params)
    _, zoomed = camera(20.0, 250.0, offset=(300.0, 260.0))  # zoom and a moved microscope
    est, p = servo(est, zoomed, p, np.array([250.0, 200.0]), params)
    assert np.linalg.norm(zoomed(p) - [250.0, 200.0]) < 0.05


def test_no_update_without_significant_motion_in_both_spaces():
    params = ServoParams()
    est = observe(BroydenJacobian.initial(), [0, 0], [100, 100], params)
    same = observe(est, [1e-6, 0], [140, 100], params)  # image moved, robot did not (e.g. Z motion)
    assert same.updates == 0 and np.array_equal(same.J, est.J)
    small = observe(est, [50e-6, 0], [107, 100], params)  # a few pixels: mostly the tracker's scatter
    assert small.updates == 0
    moved = observe(est, [150e-6, 0], [120, 100], params)
    assert moved.updates == 1


def test_ill_conditioned_jacobian_falls_back_to_the_last_good_one():
    params = ServoParams()
    good = np.array([[1.0e5, 0.0], [0.0, 1.0e5]])
    est = BroydenJacobian(J=np.array([[1.0e5, 0.0], [0.0, 1.0]]), last_good=good)
    dp = servo_step(est, [110, 110], [100, 100], params, max_step_m=1.0)
    np.testing.assert_allclose(dp, np.linalg.solve(good, [10, 10]))
    # A Broyden update that makes J singular keeps the previous Jacobian as the fallback
    K, project = camera(180.0, 136.33)
    est = observe(BroydenJacobian.initial(), [0, 0], project(np.zeros(2)), params)
    est = observe(est, [200e-6, 0], project(np.array([200e-6, 0])), params)
    assert np.linalg.cond(est.J) > params.max_condition
    np.testing.assert_allclose(est.last_good, BroydenJacobian.initial().J)


def test_step_is_limited_and_inputs_are_checked():
    est = BroydenJacobian.initial()
    dp = servo_step(est, [10000, 0], [0, 0], ServoParams(), max_step_m=0.2e-3)
    assert np.linalg.norm(dp) == pytest.approx(0.2e-3)
    with pytest.raises(ValueError, match="non-singular"):
        BroydenJacobian.initial(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="beta"):
        ServoParams(beta=1.5)


def test_probe_jacobian_recovers_a_turned_and_mirrored_camera_from_two_moves():
    th = np.radians(35)
    J_true = 190e3 * np.array([[np.cos(th), np.sin(th)], [np.sin(th), -np.cos(th)]])  # turned 35 deg, v mirrored
    xy = [np.zeros(2), np.array([150e-6, 0]), np.array([150e-6, 150e-6])]
    pts = [(p, np.array([300.0, 200.0]) + J_true @ p) for p in xy]
    est = probe_jacobian(BroydenJacobian.initial(), pts, ServoParams())
    np.testing.assert_allclose(est.J, J_true, rtol=1e-9)
    assert est.updates == 1 and est.ref_xy is None


def test_probe_jacobian_keeps_the_prior_when_the_probe_shows_nothing_usable():
    prior, params = BroydenJacobian.initial(), ServoParams()
    still = [(np.array([0, 0]), np.zeros(2)), (np.array([150e-6, 0]), np.zeros(2)), (np.array([150e-6, 150e-6]), np.zeros(2))]
    assert probe_jacobian(prior, still, params) is prior  # the tracker saw no motion
    line = [(np.array([0, 0]), np.zeros(2)), (np.array([150e-6, 0]), np.array([20.0, 0])),
            (np.array([300e-6, 0]), np.array([40.0, 0]))]
    assert probe_jacobian(prior, line, params) is prior  # both moves along one line
    assert probe_jacobian(prior, still[:2], params) is prior  # one move only
