"""SHER forward kinematics and Jacobians through Pinocchio (paper, Robot Control).

The paper writes the forward kinematics as a product of exponentials,
g(q) = exp(xi_1 q_1) ... exp(xi_5 q_5) g(0), and maps joint velocities to the
end-effector twist with the body manipulator Jacobian, V = J_r(q) qdot.  Here
Pinocchio evaluates both from the URDF shipped in ``rvc/robot/data``; the
end effector is the needle tip frame, whose z axis is the insertion direction.
"""

from __future__ import annotations

from importlib import resources

import numpy as np
import pinocchio as pin

N_JOINTS = 5


def urdf_xml() -> str:
    """Text of the packaged SHER URDF (works from a source tree or an installed wheel)."""
    return resources.files("rvc.robot").joinpath("data/sher.urdf").read_text(encoding="utf-8")


def as_joint_vector(value, name: str = "q") -> np.ndarray:
    """``value`` as a new float array of shape (5,); ValueError naming ``name`` otherwise."""
    arr = np.array(value, dtype=float)
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"{name} must have shape ({N_JOINTS},), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


class SherKinematics:
    """Kinematic model of the 5-DoF SHER with the bent glass micropipette.

    Joints ``x, y, z`` (prismatic, m) and ``roll, tilt`` (revolute, rad).  One
    Pinocchio ``Data`` per instance: give each thread its own instance.
    """

    TIP_FRAME = "needle_tip"
    ELBOW_FRAME = "needle_elbow"
    SHAFT_FRAME = "tool"
    TIP_SEGMENT_M = 4.0e-3
    ELBOW_DEG = 45
    CENTERLINE_SHAFT_M = 8.0e-3

    def __init__(self, urdf: str | None = None):
        """Build from URDF text; ``None`` uses the packaged ``sher.urdf``."""
        self.model = pin.buildModelFromXML(urdf_xml() if urdf is None else urdf)
        self.data = self.model.createData()
        self.joint_names = list(self.model.names)[1:]
        if self.joint_names != ["x", "y", "z", "roll", "tilt"] or self.model.nv != N_JOINTS:
            raise ValueError(f"expected joints x, y, z, roll, tilt; the URDF has {self.joint_names}")
        for frame in (self.TIP_FRAME, self.ELBOW_FRAME, self.SHAFT_FRAME):
            if not self.model.existFrame(frame):
                raise ValueError(f"the URDF has no frame '{frame}'")
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        self.velocity_limit = self.model.velocityLimit.copy()
        self._tip_id = self.model.getFrameId(self.TIP_FRAME)
        self._elbow_id = self.model.getFrameId(self.ELBOW_FRAME)
        self._shaft_id = self.model.getFrameId(self.SHAFT_FRAME)
        joint_axes = pin.computeJointJacobians(self.model, self.data, np.zeros(N_JOINTS))
        self.prismatic = np.linalg.norm(joint_axes[3:], axis=0) == 0.0

    def _place_frames(self, q) -> None:
        pin.forwardKinematics(self.model, self.data, as_joint_vector(q))
        pin.updateFramePlacements(self.model, self.data)

    def frame_pose(self, q, name: str) -> pin.SE3:
        """Pose of frame ``name`` in the base frame at joint positions ``q``."""
        if not self.model.existFrame(name):
            raise ValueError(f"unknown frame '{name}'")
        self._place_frames(q)
        return pin.SE3(self.data.oMf[self.model.getFrameId(name)])

    def tip_pose(self, q) -> pin.SE3:
        """g(q): the needle tip frame in the base frame."""
        self._place_frames(q)
        return pin.SE3(self.data.oMf[self._tip_id])

    def body_jacobian(self, q) -> np.ndarray:
        """J_r(q), 6 x 5: tip twist in the tip frame (linear rows, then angular)."""
        return pin.computeFrameJacobian(self.model, self.data, as_joint_vector(q), self._tip_id, pin.LOCAL)

    def spatial_jacobian(self, q) -> np.ndarray:
        """6 x 5 Jacobian of the tip velocity expressed in base-aligned axes at the tip."""
        return pin.computeFrameJacobian(
            self.model, self.data, as_joint_vector(q), self._tip_id, pin.LOCAL_WORLD_ALIGNED
        )

    def needle_centerline(self, q, n_tip: int = 24, n_shaft: int = 24) -> tuple[np.ndarray, np.ndarray]:
        """Points along the needle in the base frame and their arclength from the tip.

        Index 0 is the tip; ``n_tip`` points run back to the elbow (inclusive),
        then ``n_shaft`` points run up the shaft to ``CENTERLINE_SHAFT_M`` past it.
        """
        if int(n_tip) != n_tip or n_tip < 2 or int(n_shaft) != n_shaft or n_shaft < 1:
            raise ValueError(f"need integers n_tip >= 2 and n_shaft >= 1, got {n_tip}, {n_shaft}")
        self._place_frames(q)
        tip = self.data.oMf[self._tip_id]
        elbow = self.data.oMf[self._elbow_id].translation
        shaft_down = self.data.oMf[self._shaft_id].rotation[:, 2]
        s_tip = np.linspace(0.0, self.TIP_SEGMENT_M, int(n_tip))
        s_shaft = self.CENTERLINE_SHAFT_M * np.arange(1, int(n_shaft) + 1) / int(n_shaft)
        points = np.vstack(
            (
                tip.translation - s_tip[:, None] * tip.rotation[:, 2],
                elbow - s_shaft[:, None] * shaft_down,
            )
        )
        return points, np.concatenate((s_tip, self.TIP_SEGMENT_M + s_shaft))

    def within_limits(self, q) -> bool:
        """True when every joint is inside its URDF position limits."""
        q = as_joint_vector(q)
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def clip_to_limits(self, q) -> np.ndarray:
        """``q`` clipped into the URDF position limits (a new array)."""
        return np.clip(as_joint_vector(q), self.lower, self.upper)
