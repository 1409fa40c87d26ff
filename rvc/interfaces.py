"""Protocols the procedure runs against: a real SHER driver or the simulator."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from rvc.types import Frame, JointState, TipEstimate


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


class TipDetector(Protocol):
    """Needle-tip detection (paper: needle tip detection)."""

    def detect(self, frame: Frame, exclude=(), in_tissue: bool = False) -> TipEstimate:
        """Tip pixel and confidence in ``frame``; ``exclude``: image discs (u, v, radius) known not to
        hold the tip (static look-alikes the procedure found, :mod:`rvc.perception.decoy_watch`);
        ``in_tissue``: the procedure has the needle on or in the tissue (contact to hold)."""

    def reset(self) -> None:
        """Forget the tracked tip (re-acquire on the whole frame next)."""


class ContactDetector(Protocol):
    """Needle-vein contact from the needle's appearance (paper: NCC contact detection)."""

    def start(self, image: np.ndarray, tip_px) -> object:
        """Take the reference appearance when lowering starts."""

    def update(self, image: np.ndarray, tip_px) -> object:
        """A reading with ``score``, ``drop`` and ``contact`` for a later image."""

    def reset(self) -> None: ...


class PunctureDetector(Protocol):
    """Vein puncture from video (paper: recurrent CNN puncture detection).  ``stops_insertion``:
    whether its fire ends the insertion, or only shows and logs its probability (the tip-retreat
    cue and the insertion cap end it then)."""

    stops_insertion: bool

    def update(self, frame: Frame, tip_px) -> object:
        """A reading with ``probability`` (None between network steps) and ``punctured``."""

    def reset(self, insert_speed_m_s: float | None = None) -> None:
        """A new insertion starts, at this speed along the needle."""
