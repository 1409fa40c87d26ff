"""The safety monitor (issue 7): every command is clipped into the velocity, tip-speed and
acceleration limits, or vetoed with a reason (RCM error, tracking error, camera watchdog,
insertion and lowering caps, joint travel, non-finite commands); a stop always passes."""

import numpy as np
import pytest

from rvc.control.rcm_trajectory import Trajectory
from rvc.procedure.safety import SafetyLimits, SafetyMonitor

Q0 = np.array([0.0, 0.001, -0.001, -0.08, 0.12])


def _check(mon, qd, t=1.0, q=Q0, **kw):
    args = {"plan": None, "rcm_m": None, "last_frame_t": t, "contact_xyz": None, "lower_start_z": None}
    args.update(kw)
    return mon.check(t, q, np.asarray(qd, float), **args)


def _on_axis_rcm(kin, q=Q0, d=0.02):
    g = kin.tip_pose(q)
    return g.translation - d * g.rotation[:, 2]


def test_a_stop_always_passes_unchanged(kin):
    mon = SafetyMonitor(kin)
    v = _check(mon, np.zeros(5), last_frame_t=-100.0, rcm_m=np.array([1.0, 1.0, 1.0]))
    assert v.stop is None and not np.any(v.qd) and not v.clipped


def test_velocity_is_scaled_into_the_limits_keeping_its_direction(kin):
    mon = SafetyMonitor(kin, SafetyLimits(accel_per_s=1e6, tip_speed_m_s=1.0))
    qd = np.array([3.0, -1.0, 0.5, 0.0, 0.0]) * kin.velocity_limit
    v = _check(mon, qd)
    assert v.stop is None and v.clipped
    assert np.all(np.abs(v.qd) <= kin.velocity_limit + 1e-15)
    np.testing.assert_allclose(v.qd / np.linalg.norm(v.qd), qd / np.linalg.norm(qd))


def test_tip_speed_and_acceleration_are_limited(kin):
    lim = SafetyLimits(tip_speed_m_s=0.5e-3)
    mon = SafetyMonitor(kin, lim)
    qd = np.array([1e-3, 0, 0, 0, 0])  # 1 mm/s along X: twice the tip-speed limit
    first = _check(mon, qd, t=1.0)
    assert first.clipped and np.linalg.norm((kin.spatial_jacobian(Q0) @ first.qd)[:3]) <= 0.5e-3 + 1e-12
    mon = SafetyMonitor(kin, lim := SafetyLimits(tip_speed_m_s=1.0))
    _check(mon, np.zeros(5), t=2.0)
    jump = _check(mon, np.array([0, 0, 0, 0.8, 0]) * kin.velocity_limit, t=2.004)  # 0 -> 0.8 x limit in 4 ms
    assert jump.qd[3] == pytest.approx(kin.velocity_limit[3] * lim.accel_per_s * 0.004)


def test_rcm_error_over_the_limit_is_vetoed(kin):
    mon = SafetyMonitor(kin)
    rcm = _on_axis_rcm(kin)
    assert _check(mon, [1e-5, 0, 0, 0, 0], rcm_m=rcm).stop is None
    axis = kin.tip_pose(Q0).rotation[:, 2]
    side = np.cross(axis, [0.0, 0.0, 1.0])
    v = _check(mon, [1e-5, 0, 0, 0, 0], rcm_m=rcm + 80e-6 * side / np.linalg.norm(side))  # 80 um off the tool axis
    assert v.stop.startswith("RCM error 80 um") and not np.any(v.qd)


def test_camera_watchdog_and_tracking_error(kin):
    mon = SafetyMonitor(kin)
    assert "camera watchdog" in _check(mon, [1e-5, 0, 0, 0, 0], t=5.0, last_frame_t=4.6).stop
    assert _check(mon, [1e-5, 0, 0, 0, 0], t=5.0, last_frame_t=4.85).stop is None  # 0.15 s: within 0.25 s
    inserting = kin.tip_pose(Q0).translation  # past contact the puncture cues need every frame
    assert "while inserting" in _check(mon, [1e-5, 0, 0, 0, 0], t=5.0, last_frame_t=4.85, contact_xyz=inserting).stop
    tip = kin.tip_pose(Q0).translation
    far = Trajectory(t=np.zeros(2), p=tip + np.array([[400e-6, 0, 0], [500e-6, 0, 0]]), R=None, V=None, u=None,
                     p_rcm=None, solve_ms=0.0, iterations=0, success=True, status="")
    assert "tracking error: tip 400 um" in _check(mon, [1e-5, 0, 0, 0, 0], plan=far).stop


def test_insertion_and_lowering_caps_are_hard(kin):
    mon = SafetyMonitor(kin)
    g = kin.tip_pose(Q0)
    contact = g.translation - 200e-6 * g.rotation[:, 2]  # the tip is 200 um past contact along its axis
    assert "insertion cap: 200 um" in _check(mon, [0, 0, -1e-5, 0, 0], contact_xyz=contact).stop
    assert "lowering cap" in _check(mon, [0, 0, -1e-5, 0, 0], lower_start_z=float(g.translation[2]) + 4e-3).stop
    assert _check(mon, [0, 0, -1e-5, 0, 0], contact_xyz=g.translation.copy()).stop is None


def test_joint_travel_and_bad_commands(kin):
    mon = SafetyMonitor(kin)
    q = Q0.copy()
    q[0] = kin.upper[0] - 1e-6
    assert "joint x would leave its travel" in _check(mon, [1e-3, 0, 0, 0, 0], q=q).stop
    assert _check(mon, [-1e-3, 0, 0, 0, 0], q=q).stop is None  # moving back in is allowed
    assert "non-finite" in _check(mon, [np.nan, 0, 0, 0, 0]).stop
    with pytest.raises(ValueError, match="rcm_error_m"):
        SafetyLimits(rcm_error_m=0.0)


def test_stale_and_jumping_encoder_readings_are_vetoed(kin):
    mon = SafetyMonitor(kin)
    qd = [1e-5, 0, 0, 0, 0]
    assert _check(mon, qd, t=1.0).stop is None
    for k in range(11):  # the same reading, tick after tick
        assert _check(mon, qd, t=1.0).stop is None
    assert "robot communication lost" in _check(mon, qd, t=1.0).stop
    mon = SafetyMonitor(kin)
    assert _check(mon, qd, t=1.0).stop is None
    assert _check(mon, qd, t=1.004, q=Q0 + [2e-6, 0, 0, 0, 0]).stop is None  # moving, within the counts
    jumped = Q0 + [200e-6, 0, 0, 0, 0]  # 200 um in 4 ms = 50 mm/s: no stage moves that fast
    assert "encoder glitch: joint x jumped 198 um in 4 ms" in _check(mon, qd, t=1.008, q=jumped).stop


def test_the_hold_is_watched_for_camera_and_encoder_faults(kin):
    mon = SafetyMonitor(kin)
    assert mon.watch(1.0, Q0, last_frame_t=0.98) is None
    assert "camera watchdog: no fresh frame for 0.30 s" in mon.watch(1.28, Q0, last_frame_t=0.98)
    for k in range(11):
        assert mon.watch(1.28, Q0, last_frame_t=1.27) is None
    assert "robot communication lost" in mon.watch(1.28, Q0, last_frame_t=1.27)
    assert "encoder glitch" in mon.watch(1.284, Q0 + [0, 0, 300e-6, 0, 0], last_frame_t=1.27)
