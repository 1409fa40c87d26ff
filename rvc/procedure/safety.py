"""The safety monitor between the planner and the robot (issue 7; IEC 80601-2-77 stop
functions and no unintended motion; the dVRK's runtime checks: IO watchdog,
tracking-error limits, joint limits).

It sees every joint-velocity command the trajectory tracker makes, at the control
rate, with the encoder reading it was made from, and returns what may be sent:

* **clipped**: joint velocities scaled into the URDF velocity limits and the tip
  speed limit, and their change per tick into the acceleration limit (the scaling
  keeps the direction, so the RCM constraint of the plan is kept);
* **vetoed**, with the reason, which stops the robot and aborts the procedure:
  the RCM error past its limit, a joint about to leave its travel, the tip too far
  from the plan it tracks (tracking error), no fresh camera frame within the
  watchdog bound while moving, insertion travel past the contact point over the
  hard cap (independent of the navigation logic and of the puncture detector:
  even a detector that never fires cannot reach the far wall), lowering travel
  over its cap, encoder readings that stop coming (robot communication lost) or
  jump faster than the joints can move (an encoder glitch).

A zero command (stop) is never clipped or delayed.  The monitor only reads the
encoders and the kinematics, never the simulator's truth.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rvc.control.rcm_trajectory import Trajectory, rcm_distance_m
from rvc.robot.kinematics import SherKinematics


@dataclass(frozen=True)
class SafetyLimits:
    """The monitor's bounds (all > 0).  The paper's RCM error never exceeded 22 um."""

    rcm_error_m: float = 50e-6
    tracking_error_m: float = 150e-6  # tip to the nearest state of the plan it tracks
    camera_timeout_s: float = 0.25  # about 7 frames at 30 Hz
    # during the insertion (past contact) the puncture cues need every frame: a double puncture in the fault
    # campaign came from half the frames dropped while inserting; 0.12 s is the 26 ms latency plus 3 frames
    insert_camera_timeout_s: float = 0.12
    tip_speed_m_s: float = 1.5e-3  # the fastest phase (alignment) plans 0.5 mm/s
    velocity_fraction: float = 1.0  # of the URDF joint velocity limits
    accel_per_s: float = 20.0  # joint accelerations, in velocity limits per second (0 -> full in 50 ms)
    insertion_cap_m: float = 130e-6  # past the contact point along the tool axis (the navigation's own cap: 100 um)
    lowering_cap_m: float = 3.5e-3  # below the point where lowering started
    joint_margin_s: float = 0.05  # a joint may not reach its travel limit within this time at the command
    stale_ticks: int = 12  # control cycles without a fresh encoder reading (48 ms at 250 Hz)
    glitch_speed: float = 3.0  # readings implying a joint speed over this many velocity limits are a glitch

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"safety limit {f.name} must be finite and > 0, got {v!r}")


@dataclass(frozen=True)
class Verdict:
    qd: np.ndarray  # what may be sent (zeros when vetoed)
    stop: str | None = None  # why the monitor stopped the robot
    clipped: bool = False  # the command was scaled into a limit


class SafetyMonitor:
    def __init__(self, kin: SherKinematics, limits: SafetyLimits | None = None):
        self.kin = kin
        self.limits = limits or SafetyLimits()
        self._qd_prev = np.zeros(kin.model.nv)
        self._t_prev: float | None = None
        self._reading: tuple[float, np.ndarray] | None = None  # the last fresh encoder reading
        self._stale = 0

    def reset(self) -> None:
        """Forget the command history (after a stop); the encoder history is kept."""
        self._qd_prev = np.zeros_like(self._qd_prev)
        self._t_prev = None

    def check(self, t: float, q: np.ndarray, qd: np.ndarray, *, plan: Trajectory | None, rcm_m: np.ndarray | None,
              last_frame_t: float | None, contact_xyz: np.ndarray | None, lower_start_z: float | None) -> Verdict:
        """The command ``qd`` made at encoder time ``t`` from joints ``q``: clipped, or vetoed with the reason."""
        lim = self.limits
        qd = np.asarray(qd, float)
        if not np.isfinite(qd).all():
            return self._veto(f"safety: non-finite joint velocity command {qd.tolist()}")
        if (why := self._encoder_fault(t, np.asarray(q, float))) is not None:
            return self._veto(why)
        if not qd.any():
            return self._pass(t, qd)
        pose = self.kin.tip_pose(q)
        p, axis = pose.translation, pose.rotation[:, 2]
        if (why := self._camera_fault(t, last_frame_t, inserting=contact_xyz is not None)) is not None:
            return self._veto(why)
        if rcm_m is not None and (err := rcm_distance_m(p, axis, rcm_m)) > lim.rcm_error_m:
            return self._veto(f"RCM error {err * 1e6:.0f} um over its {lim.rcm_error_m * 1e6:.0f} um limit")
        if plan is not None and (dev := float(np.linalg.norm(plan.p - p, axis=1).min())) > lim.tracking_error_m:
            return self._veto(f"tracking error: tip {dev * 1e6:.0f} um from the planned path "
                              f"(limit {lim.tracking_error_m * 1e6:.0f} um)")
        if contact_xyz is not None and (ins := float((p - contact_xyz) @ axis)) > lim.insertion_cap_m:
            return self._veto(f"insertion cap: {ins * 1e6:.0f} um past contact "
                              f"(hard limit {lim.insertion_cap_m * 1e6:.0f} um)")
        if lower_start_z is not None and (low := lower_start_z - float(p[2])) > lim.lowering_cap_m:
            return self._veto(f"lowering cap: {low * 1e3:.2f} mm below the start of lowering "
                              f"(hard limit {lim.lowering_cap_m * 1e3:.2f} mm)")
        ahead = q + qd * lim.joint_margin_s
        leaving = np.flatnonzero(((ahead < self.kin.lower) & (qd < 0)) | ((ahead > self.kin.upper) & (qd > 0)))
        if leaving.size:
            j = int(leaving[0])
            return self._veto(f"joint {self.kin.joint_names[j]} would leave its travel ({q[j]:.4g} moving {qd[j]:+.3g}/s)")
        out = self._clip(t, q, qd)
        return self._pass(t, out, bool((np.abs(out - qd) > 1e-9 * np.abs(qd)).any()))

    def watch(self, t: float, q: np.ndarray, last_frame_t: float | None) -> str | None:
        """The checks that still matter while the robot holds still during a procedure (the hold for
        injection, or between moves): encoders that stop coming or jump, and a camera that stops;
        the reason to raise the alarm, or ``None``."""
        return self._encoder_fault(t, np.asarray(q, float)) or self._camera_fault(t, last_frame_t)

    def _camera_fault(self, t: float, last_frame_t: float | None, inserting: bool = False) -> str | None:
        limit = self.limits.insert_camera_timeout_s if inserting else self.limits.camera_timeout_s
        if last_frame_t is not None and t - last_frame_t > limit:
            return (f"camera watchdog: no fresh frame for {t - last_frame_t:.2f} s "
                    f"(limit {limit:.2f} s{' while inserting' if inserting else ''})")
        return None

    def _encoder_fault(self, t: float, q: np.ndarray) -> str | None:
        """Readings that stopped coming, or that jumped faster than any joint moves."""
        if self._reading is None or t > self._reading[0]:
            if self._reading is not None:
                t0, q0 = self._reading
                speed = np.abs(q - q0) / (t - t0)
                slack = 2e-6 / (t - t0)  # two encoder counts (1 um, 1 urad)
                over = np.flatnonzero(speed > self.limits.glitch_speed * self.kin.velocity_limit + slack)
                if over.size:
                    j = int(over[0])
                    unit, k = ("um", 1e6) if self.kin.prismatic[j] else ("mrad", 1e3)
                    self._reading = (t, q.copy())
                    return (f"encoder glitch: joint {self.kin.joint_names[j]} jumped {abs(q[j] - q0[j]) * k:.0f} {unit} "
                            f"in {(t - t0) * 1e3:.0f} ms")
            self._reading, self._stale = (t, q.copy()), 0
            return None
        self._stale += 1
        if self._stale >= self.limits.stale_ticks:
            return f"robot communication lost: no fresh encoder reading for {self._stale} control cycles"
        return None

    def _clip(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        lim = self.limits
        vmax = self.kin.velocity_limit * lim.velocity_fraction
        scale = min(1.0, float((vmax / np.maximum(np.abs(qd), 1e-12)).min()))
        tip_speed = float(np.linalg.norm((self.kin.spatial_jacobian(q) @ qd)[:3]))
        if tip_speed * scale > lim.tip_speed_m_s:
            scale = lim.tip_speed_m_s / tip_speed
        out = qd * scale
        if self._t_prev is not None:
            dv = out - self._qd_prev
            room = vmax * lim.accel_per_s * max(t - self._t_prev, 1e-4)
            k = min(1.0, float((room / np.maximum(np.abs(dv), 1e-12)).min()))
            out = self._qd_prev + k * dv
        return out

    def _pass(self, t: float, qd: np.ndarray, clipped: bool = False) -> Verdict:
        self._qd_prev, self._t_prev = qd.copy(), t
        return Verdict(qd, None, clipped)

    def _veto(self, why: str) -> Verdict:
        self._qd_prev = np.zeros_like(self._qd_prev)
        return Verdict(np.zeros_like(self._qd_prev), why)
