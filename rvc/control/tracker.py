"""Task-space trajectory tracking through the body Jacobian (paper, Robot Control).

The state to track is the trajectory state closest to the current tip pose
plus a look-ahead; its body twist, moved to the current tip frame, plus a
proportional pose feedback gain * log(g^-1 g_ref), is mapped to joint
velocities with V = J_r(q) qdot (paper eq. body_jacobian) by weighted least
squares, since the 5-DoF SHER cannot spin the tool about its own axis freely.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from rvc.control.rcm_trajectory import Trajectory
from rvc.robot.kinematics import as_joint_vector


def _interp_pose(traj: Trajectory, sigma: float) -> tuple[pin.SE3, np.ndarray]:
    """Pose and body twist at fractional index ``sigma`` (geodesic in rotation, linear otherwise)."""
    j = min(int(sigma), len(traj.t) - 2)
    s = sigma - j
    R = traj.R[j] @ pin.exp3(s * pin.log3(traj.R[j].T @ traj.R[j + 1]))
    p = (1 - s) * traj.p[j] + s * traj.p[j + 1]
    return pin.SE3(R, p), (1 - s) * traj.V[j] + s * traj.V[j + 1]


class TrajectoryTracker:
    """Maps a planned :class:`Trajectory` to SHER joint velocities, one control cycle at a time.

    ``lookahead`` (s, along the trajectory; about one control cycle, so that a
    command held for a cycle aims where the plan will be) sets the state to
    track, ``gain`` (1/s) the pose feedback.  The least squares weights the angular rows by
    ``rotation_weight_m`` (1 rad counts like that many metres at the tip) and
    the spin about the tool axis, which the kinematics set, by a further
    ``spin_weight``.  Within ``goal_tolerance_m`` and ``goal_tolerance_rad``
    (tool axis direction) of the final pose it commands zero.
    """

    def __init__(self, kin, lookahead: float = 1 / 30, gain: float = 5.0, rotation_weight_m: float = 0.02,
                 spin_weight: float = 1e-3, goal_tolerance_m: float = 1e-7, goal_tolerance_rad: float = 1e-6):
        for name, value in [("lookahead", lookahead), ("gain", gain), ("rotation_weight_m", rotation_weight_m),
                            ("spin_weight", spin_weight), ("goal_tolerance_m", goal_tolerance_m),
                            ("goal_tolerance_rad", goal_tolerance_rad)]:
            if not np.isfinite(value) or value < 0 or (value == 0 and name != "lookahead"):
                raise ValueError(f"{name} must be finite and > 0 (lookahead >= 0), got {value!r}")
        self.kin = kin
        self.lookahead, self.gain = float(lookahead), float(gain)
        L = float(rotation_weight_m)
        self.row_weights = np.array([1.0, 1.0, 1.0, L, L, L * spin_weight])
        self.goal_tolerance_m, self.goal_tolerance_rad = float(goal_tolerance_m), float(goal_tolerance_rad)

    def twist_to_joint_velocities(self, q, V) -> np.ndarray:
        """qdot minimising ||W (J_r(q) qdot - V)||, scaled down uniformly to the SHER velocity limits."""
        V = np.asarray(V, dtype=float)
        if V.shape != (6,) or not np.isfinite(V).all():
            raise ValueError(f"V must be a finite body twist of shape (6,), got {V!r}")
        J = self.kin.body_jacobian(q)
        qd = np.linalg.lstsq(self.row_weights[:, None] * J, self.row_weights * V, rcond=None)[0]
        return qd * min(1.0, float((self.kin.velocity_limit / np.maximum(np.abs(qd), 1e-300)).min()))

    def closest(self, g: pin.SE3, traj: Trajectory) -> float:
        """Fractional index of the trajectory pose closest to ``g`` (position plus weighted angle)."""
        cos = (np.einsum("kij,ij->k", traj.R, g.rotation) - 1.0) / 2.0
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        i = int(np.argmin(np.linalg.norm(traj.p - g.translation, axis=1) + self.row_weights[3] * angle))
        best = (np.inf, float(i))
        for j in (i - 1, i):  # refine on the segments either side of i
            if 0 <= j < len(traj.t) - 1:
                d = traj.p[j + 1] - traj.p[j]
                s = float(np.clip((g.translation - traj.p[j]) @ d / (d @ d), 0.0, 1.0)) if d @ d > 0 else 0.0
                best = min(best, (float(np.linalg.norm(traj.p[j] + s * d - g.translation)), j + s))
        return best[1]

    def joint_velocities(self, q, traj: Trajectory) -> tuple[np.ndarray, int]:
        """Joint velocities for this cycle and the index of the state tracked (closest + look-ahead)."""
        q = as_joint_vector(q)
        g = self.kin.tip_pose(q)
        n = len(traj.t) - 1
        axis_err = np.linalg.norm(np.cross(g.rotation[:, 2], traj.R[-1][:, 2]))
        if np.linalg.norm(g.translation - traj.p[-1]) < self.goal_tolerance_m and axis_err < self.goal_tolerance_rad:
            return np.zeros(5), n
        sigma = min(self.closest(g, traj) + self.lookahead / traj.t[1], float(n))
        g_ref, V_ref = _interp_pose(traj, sigma)
        err = g.actInv(g_ref)  # g^-1 g_ref
        V = err.act(pin.Motion(V_ref)).vector + self.gain * pin.log6(err).vector
        return self.twist_to_joint_velocities(q, V), int(round(sigma))
