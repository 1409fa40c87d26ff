"""Protocols the procedure runs against: a real SHER driver or the simulator."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from rvc.types import Frame, JointState


class Robot(Protocol):
    """Joint-velocity interface of a 5-DoF SHER (paper, robot control)."""

    def read_state(self) -> JointState:
        """Latest encoder readings with their timestamp."""

    def command_velocity(self, qd: np.ndarray) -> np.ndarray:
        """Send joint velocities; returns what was actually sent after clipping."""

    def stop(self) -> None:
        """Command zero velocity at once."""


class Microscope(Protocol):
    """Top-down monocular camera."""

    def grab(self) -> Frame | None:
        """The newest delivered frame, or ``None`` if none has arrived yet."""


class Clock(Protocol):
    def now(self) -> float:
        """Seconds since the clock started."""
