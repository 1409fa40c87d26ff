"""Data that crosses the controller boundary: what a real SHER and microscope give.

A :class:`Frame` carries the image and its timestamp and nothing else; a
:class:`JointState` carries encoder readings and their timestamp.  Simulator
ground truth never travels in these types (DESIGN.md, ground truth rule).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One microscope image: H x W x 3 uint8 RGB, and its capture time in seconds."""

    image: np.ndarray
    t: float


@dataclass(frozen=True)
class JointState:
    """Encoder readings (m for the X, Y, Z stages, rad for roll and tilt) at time ``t``."""

    q: np.ndarray
    t: float


@dataclass(frozen=True)
class TipEstimate:
    """Detected needle tip in image pixels with a confidence in [0, 1] the controller gates on."""

    u: float
    v: float
    confidence: float
    t: float
