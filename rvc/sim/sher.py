"""Simulated SHER low level behind the :class:`rvc.interfaces.Robot` protocol.

Paper, Robot Control: the tracker turns end-effector twists into joint
velocities that "the low-level robot controller tracks via PID control".  This
is that low level, simulated per joint:

* commands are clipped to the URDF velocity limits and slowed to zero toward a
  position limit, then take effect ``latency_ms`` later (a FIFO on the clock);
* a reference position integrates the commanded velocity, and a PD loop with
  velocity feed-forward drives a unit-inertia joint after it.  The gains make
  the closed loop critically damped, s^2 + 2 w s + w^2, with w chosen so the
  velocity response is 3 dB down at ``bandwidth_hz``.  The joint model has no
  friction or load, so the PD tracks a constant velocity with zero steady-state
  error and needs no integral term.  The loop is integrated exactly, so any
  ``control_hz`` is stable; commands are latched at control ticks;
* the true joints stop hard at their limits;
* encoders read positions rounded to ``encoder_um`` / ``encoder_urad``.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from rvc.config import RobotConfig
from rvc.interfaces import Clock
from rvc.robot.kinematics import SherKinematics, as_joint_vector
from rvc.types import JointState

# Critically damped PD with velocity feed-forward: the velocity response is
# (2 w s + w^2) / (s + w)^2, which is 3 dB down at w * sqrt(3 + sqrt(10)).
_BANDWIDTH_PER_OMEGA = math.sqrt(3.0 + math.sqrt(10.0))
# Tick boundaries are compared with this tolerance (in ticks) against float time.
_TICK_EPS = 1e-9
WATCHDOG_S = 0.1  # the robot's own controller holds when no command has arrived for this long (an IO watchdog)


class SimSher:
    """Joint-velocity SHER with latency, PD servo, hard stops, quantised encoders and an IO
    watchdog (no command for ``WATCHDOG_S``: the velocity command in force drops to zero).

    The world advances the clock and calls :meth:`step` with the same ``dt``
    (in either order): the robot counts its own ticks from the clock time at
    construction, and latency is measured on the clock.
    """

    def __init__(self, kinematics: SherKinematics, cfg: RobotConfig, clock: Clock, q0: np.ndarray):
        for key in ("control_hz", "bandwidth_hz", "encoder_um", "encoder_urad"):
            value = getattr(cfg, key)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"robot.{key} must be finite and > 0, got {value!r}")
        if not math.isfinite(cfg.latency_ms) or cfg.latency_ms < 0:
            raise ValueError(f"robot.latency_ms must be finite and >= 0, got {cfg.latency_ms!r}")
        q0 = as_joint_vector(q0, "q0")
        if not kinematics.within_limits(q0):
            raise ValueError(f"q0 {q0.tolist()} is outside the joint limits")
        self._clock = clock
        self._lower = kinematics.lower.copy()
        self._upper = kinematics.upper.copy()
        self._vlim = kinematics.velocity_limit.copy()
        self._resolution = np.where(kinematics.prismatic, cfg.encoder_um * 1e-6, cfg.encoder_urad * 1e-6)
        self._h = 1.0 / cfg.control_hz
        self._latency = cfg.latency_ms * 1e-3
        self._omega = 2.0 * math.pi * cfg.bandwidth_hz / _BANDWIDTH_PER_OMEGA
        # Commands scale down within (limit distance / horizon) of a limit: long
        # enough for the commands in flight and the servo lag to die out.
        self._horizon = 3.0 * (self._latency + 1.0 / self._omega)
        self._q = q0
        self._qd = np.zeros(5)
        self._r = q0.copy()
        self._v = np.zeros(5)
        self._sent = np.zeros(5)
        self._pending: deque[tuple[int, np.ndarray]] = deque()
        self._t0 = clock.now()
        self._elapsed = 0.0
        self._ticks = 0
        # faults the world sets (rvc.sim.world): commands and readings lost, an encoder offset
        self.comm_lost = False
        self.encoder_offset = np.zeros(5)
        self._last_reading = JointState(q=self._encoders(), t=clock.now())
        self._last_command_t = clock.now()

    # Robot protocol -----------------------------------------------------

    def read_state(self) -> JointState:
        """Encoder readings (rounded to the encoder resolution) stamped ``clock.now()``; while
        communication is lost, the last reading that came through."""
        if not self.comm_lost:
            self._last_reading = JointState(q=self._encoders() + self.encoder_offset, t=self._clock.now())
        return self._last_reading

    def command_velocity(self, qd: np.ndarray) -> np.ndarray:
        """Clip and queue joint velocities; returns a copy of what was sent.

        Each joint is clipped to its velocity limit and, toward a position
        limit, to (distance to the limit less half an encoder count) / horizon,
        so a joint within half a count of its limit gets zero toward it.  The command takes effect ``latency_ms`` later.
        """
        qd = as_joint_vector(qd, "qd")
        if self.comm_lost:  # the command never arrives; the sender cannot tell
            return qd.copy()
        self._last_command_t = self._clock.now()
        q = self._encoders()
        dead = 0.5 * self._resolution
        up = np.minimum(self._vlim, np.maximum(self._upper - q - dead, 0.0) / self._horizon)
        down = np.minimum(self._vlim, np.maximum(q - self._lower - dead, 0.0) / self._horizon)
        sent = np.minimum(np.maximum(qd, -down), up)
        tick = math.ceil((self._clock.now() + self._latency - self._t0) / self._h - _TICK_EPS)
        self._pending.append((tick, sent))
        self._sent = sent
        return sent.copy()

    def stop(self) -> None:
        """E-stop: drop queued commands, zero the command and hold the current position, at once."""
        self._pending.clear()
        self._v = np.zeros(5)
        self._sent = np.zeros(5)
        self._r = self._q.copy()

    def carry_to(self, q: np.ndarray) -> None:
        """Free-hand trials (operator models): the needle is in the surgeon's hand, not driven by the
        stages; its pose follows ``q`` directly (no controller, no limits)."""
        self._pending.clear()
        self._v = np.zeros(5)
        self._sent = np.zeros(5)
        self._qd = np.zeros(5)
        self._q = np.asarray(q, float).copy()
        self._r = self._q.copy()

    # Simulator side -----------------------------------------------------

    @property
    def q_true(self) -> np.ndarray:
        """True joint positions (simulator truth, never for the controller)."""
        return self._q.copy()

    @property
    def qd_true(self) -> np.ndarray:
        """True joint velocities (simulator truth)."""
        return self._qd.copy()

    @property
    def last_sent(self) -> np.ndarray:
        """The last command sent after clipping (zero after :meth:`stop`)."""
        return self._sent.copy()

    def step(self, dt: float) -> None:
        """Advance the joints by ``dt`` seconds in whole control ticks.

        Time left over from a partial tick carries into the next call.  Runs of
        ticks with one command in force and no limit in reach are integrated in
        one exact step; near a limit the ticks run one by one with hard stops.
        """
        if not math.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        self._elapsed += dt
        if self._clock.now() - self._last_command_t > WATCHDOG_S and (self._v.any() or self._pending):
            self._pending.clear()
            self._v = np.zeros(5)
        target = math.floor(self._elapsed / self._h + _TICK_EPS)
        while self._ticks < target:
            while self._pending and self._pending[0][0] <= self._ticks:
                self._v = self._pending.popleft()[1]
            end = min(target, self._pending[0][0]) if self._pending else target
            self._run(end - self._ticks)
            self._ticks = end

    def _encoders(self) -> np.ndarray:
        return np.round(self._q / self._resolution) * self._resolution

    def _run(self, n: int) -> None:
        """``n`` ticks under the command in force."""
        v = self._held_at_limits(self._v)
        if self._clear_of_limits(v, n * self._h):
            self._advance(v, n * self._h)
            return
        for _ in range(n):
            self._advance(self._held_at_limits(self._v), self._h)
            self._r = np.clip(self._r, self._lower, self._upper)
            above, below = self._q > self._upper, self._q < self._lower
            self._q = np.clip(self._q, self._lower, self._upper)
            self._qd = np.where(above, np.minimum(self._qd, 0.0), np.where(below, np.maximum(self._qd, 0.0), self._qd))

    def _held_at_limits(self, v: np.ndarray) -> np.ndarray:
        """``v`` with zero where the reference sits at a limit and ``v`` points out of it."""
        outward = ((self._r >= self._upper) & (v > 0)) | ((self._r <= self._lower) & (v < 0))
        return np.where(outward, 0.0, v)

    def _clear_of_limits(self, v: np.ndarray, T: float) -> bool:
        """True when neither the reference nor the joints can pass a limit within ``T``.

        With tracking error e = r - q, e(t) = (e0 + b t) exp(-w t), b = de0 + w e0,
        and t exp(-w t) <= 1 / (e w), which bounds e(t) from both sides.
        """
        e0 = self._r - self._q
        b = (v - self._qd) + self._omega * e0
        e_max = np.maximum(e0, 0.0) + np.maximum(b, 0.0) / (math.e * self._omega)
        e_min = np.minimum(e0, 0.0) + np.minimum(b, 0.0) / (math.e * self._omega)
        r1 = self._r + v * T
        return bool(
            (np.minimum(self._r, r1) - e_max >= self._lower).all()
            and (np.maximum(self._r, r1) - e_min <= self._upper).all()
        )

    def _advance(self, v: np.ndarray, T: float) -> None:
        """Exact solution of the PD loop over ``T`` with commanded velocity ``v`` held."""
        w = self._omega
        e0 = self._r - self._q
        de0 = v - self._qd
        b = de0 + w * e0
        decay = math.exp(-w * T)
        self._r = self._r + v * T
        self._q = self._r - (e0 + b * T) * decay
        self._qd = v - (de0 - w * b * T) * decay
