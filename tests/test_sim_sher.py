"""Simulated SHER low level (paper, Robot Control): clipping, latency, PD tracking, encoders, E-stop."""

import numpy as np
import pytest

from rvc.config import RobotConfig
from rvc.robot.kinematics import SherKinematics
from rvc.sim.clock import SimClock, WallClock
from rvc.sim.sher import SimSher

DT = 1.0 / 30.0


@pytest.fixture(scope="module")
def kin():
    return SherKinematics()


def make(kin, q0=None, **cfg):
    clock = SimClock()
    robot = SimSher(kin, RobotConfig(**cfg), clock, np.zeros(5) if q0 is None else np.asarray(q0, float))
    return robot, clock


def run(robot, clock, seconds, dt=DT, command=None):
    """Advance ``seconds``; ``command`` is re-sent every ``dt`` (as the control loop does: the
    robot's IO watchdog drops a command that is not renewed)."""
    for _ in range(round(seconds / dt)):
        if command is not None:
            robot.command_velocity(command)
        clock.advance(dt)
        robot.step(dt)


def test_clocks():
    clock = SimClock(1.0)
    assert clock.advance(0.5) == 1.5 and clock.now() == 1.5
    for bad in (-1e-3, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="dt"):
            clock.advance(bad)
    wall = WallClock()
    assert 0.0 <= wall.now() < 1.0


def test_velocity_clipped_to_limits_and_returned(kin):
    robot, _ = make(kin)
    sent = robot.command_velocity([0.01, -0.002, 0.0, -2.0, 0.1])
    np.testing.assert_allclose(sent, [0.005, -0.002, 0.0, -0.5, 0.1])
    np.testing.assert_array_equal(robot.last_sent, sent)
    sent[0] = 99.0
    assert robot.last_sent[0] == 0.005


def test_no_command_toward_a_position_limit(kin):
    q0 = [0.025, -0.025, 0.0, np.deg2rad(30), 0.0]
    robot, clock = make(kin, q0)
    sent = robot.command_velocity([0.001, -0.001, 0.001, 0.1, 0.1])
    np.testing.assert_array_equal(sent[[0, 1, 3]], 0.0)
    assert sent[2] == 0.001 and sent[4] == 0.1
    away = robot.command_velocity([-0.001, 0.001, 0.0, -0.1, 0.0])
    np.testing.assert_allclose(away, [-0.001, 0.001, 0.0, -0.1, 0.0])
    near, _ = make(kin, [0.025 - 20e-6, 0, 0, 0, 0])
    assert 0.0 < near.command_velocity([0.005, 0, 0, 0, 0])[0] < 0.001


def test_joints_stop_at_their_limits(kin):
    robot, clock = make(kin, [0.0249, 0, 0, 0, -0.52], latency_ms=20.0)
    for _ in range(30):
        robot.command_velocity([0.005, 0, 0, 0, -0.5])
        clock.advance(DT)
        robot.step(DT)
        assert kin.within_limits(robot.q_true)
    assert robot.q_true[0] == pytest.approx(0.025, abs=2e-6)
    runaway, clock = make(kin, [0.0249, 0, 0, 0, -0.52], latency_ms=0.0)
    runaway.command_velocity([0.005, 0, 0, 0, -0.5])
    for _ in range(300):
        runaway.step(0.001)
        assert kin.within_limits(runaway.q_true)
    assert runaway.q_true[0] == 0.025 and runaway.q_true[4] == kin.lower[4]
    np.testing.assert_array_equal(runaway.qd_true, 0.0)


def test_latency_delays_motion(kin):
    moving, clock = make(kin, latency_ms=4.0)
    moving.command_velocity([0.001, 0, 0, 0.1, 0])
    moving.step(0.004)
    np.testing.assert_array_equal(moving.q_true, 0.0)
    moving.step(0.001)
    assert moving.q_true[0] > 0.0
    late, late_clock = make(kin, latency_ms=4.0)
    now, now_clock = make(kin, latency_ms=0.0)
    for robot in (late, now):
        robot.command_velocity([0.001, 0, 0, 0.1, 0])
    trace = {}
    for name, robot in (("late", late), ("now", now)):
        trace[name] = []
        for _ in range(100):
            robot.step(0.001)
            trace[name].append(robot.q_true)
    np.testing.assert_allclose(np.array(trace["late"])[4:], np.array(trace["now"])[:-4], atol=1e-15)


def test_pd_tracks_constant_velocity(kin):
    robot, clock = make(kin)
    v = np.array([0.001, -0.002, 0.0005, 0.05, -0.1])
    run(robot, clock, 0.5, dt=0.004, command=v)
    np.testing.assert_allclose(robot.qd_true, v, rtol=0.02)
    s0 = robot.read_state()
    run(robot, clock, 0.5, dt=0.004, command=v)
    s1 = robot.read_state()
    np.testing.assert_allclose((s1.q - s0.q) / (s1.t - s0.t), v, rtol=0.02)


def test_pd_velocity_bandwidth_and_overshoot(kin):
    robot, _ = make(kin, latency_ms=0.0, bandwidth_hz=15.0)
    robot.command_velocity([0.004, 0, 0, 0, 0])
    speeds = []
    for _ in range(300):
        robot.step(0.001)
        speeds.append(robot.qd_true[0] / 0.004)
    assert max(speeds) < 1.15
    assert speeds[20] > 0.9
    assert speeds[-1] == pytest.approx(1.0, abs=1e-3)


def test_encoder_readings_are_quantised(kin):
    robot, clock = make(kin, encoder_um=1.0, encoder_urad=25.0)
    robot.command_velocity([0.0013, -0.0007, 0.0011, 0.031, -0.017])
    run(robot, clock, 0.3)
    state = robot.read_state()
    assert state.t == clock.now()
    res = np.array([1e-6] * 3 + [25e-6] * 2)
    np.testing.assert_allclose(state.q / res, np.round(state.q / res), atol=1e-6)
    assert np.all(np.abs(state.q - robot.q_true) <= res / 2 + 1e-15)
    assert np.any(state.q != robot.q_true)


def test_stop_is_immediate(kin):
    robot, clock = make(kin, latency_ms=10.0)
    robot.command_velocity([0.002, 0, 0, 0, 0])
    run(robot, clock, 0.5)
    robot.command_velocity([0.005, 0.005, 0, 0, 0])
    robot.stop()
    np.testing.assert_array_equal(robot.last_sent, 0.0)
    q_stop = robot.q_true
    run(robot, clock, 0.3)
    omega = 2 * np.pi * 15.0 / np.sqrt(3 + np.sqrt(10))  # critically damped PD, 15 Hz velocity bandwidth
    assert np.abs(robot.q_true - q_stop).max() <= 0.002 / (np.e * omega) + 1e-9  # braking overrun bound
    assert np.abs(robot.qd_true).max() < 1e-6
    assert robot.q_true[1] == pytest.approx(0.0, abs=1e-12)


def test_nan_command_raises_and_does_not_move(kin):
    robot, clock = make(kin)
    robot.command_velocity([0.001, 0, 0, 0, 0])
    run(robot, clock, 0.2)
    before_q, before_sent = robot.q_true, robot.last_sent
    for bad in ([np.nan, 0, 0, 0, 0], [0, 0, np.inf, 0, 0], [0.0] * 4):
        with pytest.raises(ValueError, match="qd"):
            robot.command_velocity(bad)
    np.testing.assert_array_equal(robot.last_sent, before_sent)
    np.testing.assert_array_equal(robot.q_true, before_q)
    with pytest.raises(ValueError, match="dt"):
        robot.step(float("nan"))
    with pytest.raises(ValueError, match="q0"):
        make(kin, [0.1, 0, 0, 0, 0])


def test_deterministic(kin):
    rng = np.random.default_rng(7)
    commands = rng.uniform(-1, 1, (40, 5)) * kin.velocity_limit
    finals = []
    for _ in range(2):
        robot, clock = make(kin, [0.024, -0.024, 0, 0.5, -0.5])
        states = []
        for qd in commands:
            robot.command_velocity(qd)
            clock.advance(DT)
            robot.step(DT)
            states.append(np.concatenate((robot.q_true, robot.qd_true, robot.read_state().q)))
        finals.append(np.array(states))
    np.testing.assert_array_equal(finals[0], finals[1])


def test_io_watchdog_holds_when_commands_stop_arriving(kin):
    robot, clock = make(kin, latency_ms=0.0)
    run(robot, clock, 0.2, dt=0.004, command=[0.001, 0, 0, 0, 0])
    assert robot.qd_true[0] > 0.0009
    robot.comm_lost = True  # commands are lost on the way; readings stop coming back
    stale = robot.read_state()
    run(robot, clock, 0.4, dt=0.004, command=[0.001, 0, 0, 0, 0])
    assert abs(robot.qd_true[0]) < 1e-6  # the watchdog dropped the command in force
    assert robot.read_state() is stale
    robot.comm_lost = False
    assert robot.read_state().t > stale.t
