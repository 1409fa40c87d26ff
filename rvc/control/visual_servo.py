"""Uncalibrated 2-D visual servoing (paper, "Hand-eye Calibration and Visual Servoing").

The image Jacobian ``J_calib`` maps a change of the tool-tip XY position in the
robot frame (m) to the change of its image position (px).  It is never
calibrated: Broyden's update (paper eq. ``broyden``),

    J <- J + beta (di - J dp) dp^T / (dp^T dp),

refines it whenever both the robot and the image motion since the last update
are significant, so a change of magnification or a moved microscope is
absorbed on the fly.  The servo step is ``dp = J^-1 (i_goal - i_tt)`` (paper
eq. ``visual_servoing``); when ``J`` is ill-conditioned the last well-conditioned
Jacobian is used instead (the paper's fallback).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Identity prior in the units of the problem: 1 px per um is the right order for
# the paper's 136 px/mm microscope; the sign and rotation are learnt online.
IDENTITY_PX_PER_M = 136.33e3


@dataclass(frozen=True)
class BroydenJacobian:
    """The estimate ``J`` (2 x 2, px per m), its last well-conditioned value and the
    reference point (robot XY, image px) that the next update is measured from."""

    J: np.ndarray
    last_good: np.ndarray
    ref_xy: np.ndarray | None = None
    ref_px: np.ndarray | None = None
    updates: int = 0

    @staticmethod
    def initial(prior: np.ndarray | None = None) -> "BroydenJacobian":
        """Start from ``prior`` (2 x 2, px/m) or from the scaled identity (paper: any non-singular matrix)."""
        J = IDENTITY_PX_PER_M * np.eye(2) if prior is None else np.array(prior, dtype=float)
        if J.shape != (2, 2) or not np.all(np.isfinite(J)) or abs(np.linalg.det(J)) < 1e-12:
            raise ValueError(f"Jacobian prior must be a finite non-singular 2x2 matrix, got {prior!r}")
        return BroydenJacobian(J=J, last_good=J.copy())


@dataclass(frozen=True)
class ServoParams:
    """Broyden step size (Table II beta) and what counts as significant motion.

    The tip network's estimates scatter by 1-3 px with outliers beyond; an update from a
    move of a few pixels learns mostly that scatter.  Replaying ``observe`` over the
    alignments recorded in three 24-trial campaigns (sessions 6-7, script, not a
    command) against the simulator's true Jacobian: relative error median 0.60 / p90 1.79
    with 15 um and 1.5 px, 0.22 / 0.71 with 50 um and 5 px, 0.14 / 0.40 with 120 um and 8 px,
    0.14 / 0.40 with 120 um and 10 px (these defaults), 0.11 / 0.46 with 120 um and 12 px,
    0.25 / 0.57 with 160 um and 16 px."""

    beta: float = 0.5
    min_robot_motion_m: float = 120e-6
    min_image_motion_px: float = 10.0
    max_condition: float = 50.0

    def __post_init__(self):
        if not 0.0 < self.beta <= 1.0:
            raise ValueError(f"beta must be in (0, 1], got {self.beta!r}")
        if self.min_robot_motion_m <= 0 or self.min_image_motion_px <= 0 or self.max_condition <= 1:
            raise ValueError("servo motion thresholds must be > 0 and max_condition > 1")


def observe(est: BroydenJacobian, tip_xy: np.ndarray, tip_px: np.ndarray, params: ServoParams) -> BroydenJacobian:
    """Feed one (robot tip XY, image tip px) pair taken at the same instant.

    The first pair becomes the reference; a later pair updates ``J`` by Broyden's
    formula once both motions since the reference are significant, and becomes
    the new reference.
    """
    tip_xy = np.asarray(tip_xy, dtype=float)[:2]
    tip_px = np.asarray(tip_px, dtype=float)[:2]
    if est.ref_xy is None:
        return BroydenJacobian(est.J, est.last_good, tip_xy, tip_px, est.updates)
    dp = tip_xy - est.ref_xy
    di = tip_px - est.ref_px
    if np.linalg.norm(dp) < params.min_robot_motion_m or np.linalg.norm(di) < params.min_image_motion_px:
        return est
    J = est.J + params.beta * np.outer(di - est.J @ dp, dp) / float(dp @ dp)
    good = J if np.linalg.cond(J) <= params.max_condition else est.last_good
    return BroydenJacobian(J, good, tip_xy, tip_px, est.updates + 1)


def probe_jacobian(est: BroydenJacobian, points, params: ServoParams) -> BroydenJacobian:
    """The Jacobian by finite differences over probe moves (paper: "perform orthogonal motions on
    the robot and populate its elements"), for a setup with no Jacobian learnt yet: ``points`` are
    (robot XY, settled image px) pairs, the first where the probe started and one after each
    move.  Broyden's update learns only along the moves made, so from the identity prior a
    microscope whose image axes are turned or mirrored against the robot's (the simulated one:
    image v along robot -Y) sent the first alignments' tips out of view or round the goal (18 % of
    first trials ran out of time against 2 % of later ones, whose Jacobian was learnt; sessions
    10-11).  ``est`` is returned unchanged (Broyden takes over from the prior) when the probe
    moves or the tip's motion are too small or the result is ill-conditioned."""
    xy = np.array([p[0] for p in points], float)
    px = np.array([p[1] for p in points], float)
    dP, dI = np.diff(xy, axis=0).T, np.diff(px, axis=0).T  # columns: the moves
    if dP.shape[1] < 2 or np.linalg.matrix_rank(dP, tol=params.min_robot_motion_m / 2) < 2 or (
            np.linalg.norm(dI, axis=0).min() < params.min_image_motion_px):
        return est
    J = dI @ np.linalg.pinv(dP)
    if not np.all(np.isfinite(J)) or np.linalg.cond(J) > params.max_condition:
        return est
    return BroydenJacobian(J, J.copy(), None, None, est.updates + 1)


def restart_reference(est: BroydenJacobian) -> BroydenJacobian:
    """Forget the reference pair (after a pause in which the pairs were not comparable)."""
    return BroydenJacobian(est.J, est.last_good, None, None, est.updates)


def servo_step(est: BroydenJacobian, goal_px, tip_px, params: ServoParams, max_step_m: float) -> np.ndarray:
    """``dp = J^-1 (i_goal - i_tt)`` in robot XY (m), no longer than ``max_step_m``."""
    J = est.J if np.linalg.cond(est.J) <= params.max_condition else est.last_good
    err = np.asarray(goal_px, dtype=float) - np.asarray(tip_px, dtype=float)
    dp = np.linalg.solve(J, err)
    n = float(np.linalg.norm(dp))
    return dp if n <= max_step_m else dp * (max_step_m / n)


def needle_heading_px(J: np.ndarray, axis) -> np.ndarray:
    """Unit image direction in which the needle points: its axis (robot frame) through the image Jacobian."""
    forward = np.asarray(J, float) @ np.asarray(axis, float)[:2]
    return forward / max(float(np.linalg.norm(forward)), 1e-12)
