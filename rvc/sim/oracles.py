"""Oracle detectors that read the simulator's ground truth: for tests only.

They stand in for the three networks/detectors in procedure tests (issue 4)
so the control stack can be checked apart from perception.  They implement
the same protocols as the real detectors (:mod:`rvc.interfaces`) and are
named as oracles everywhere they are used; the console and the campaign never
use them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rvc.sim.world import SimWorld
from rvc.types import Frame, TipEstimate


class OracleTipDetector:
    """The true tip pixel of the frame's exposure time, plus optional Gaussian noise."""

    def __init__(self, world: SimWorld, noise_px: float = 0.0, seed: int = 0):
        self.world, self.noise_px = world, noise_px
        self.rng = np.random.default_rng(seed)

    def detect(self, frame: Frame, exclude=(), in_tissue: bool = False) -> TipEstimate:
        """The truth: ``exclude`` (static look-alikes) cannot mislead it, and it sees the tip in the
        tissue as well as in free space."""
        u, v = self.world.truth_at(frame.t).tip_px + self.rng.normal(0, self.noise_px, 2) * (self.noise_px > 0)
        return TipEstimate(float(u), float(v), 1.0, frame.t)

    def reset(self) -> None:
        pass


@dataclass(frozen=True)
class OracleReading:
    score: float
    drop: float
    contact: bool
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)
    probability: float | None = None
    punctured: bool = False


class OracleContactDetector:
    """Fires on the first frame exposed after the true contact (the frame just grabbed)."""

    def __init__(self, world: SimWorld):
        self.world = world

    def _truth(self):
        return self.world.truth_at(self.world.camera.grab().t)

    def start(self, image, tip_px) -> OracleReading:
        return OracleReading(1.0, 0.0, False)

    def update(self, image, tip_px) -> OracleReading:
        hit = self._truth().contact
        return OracleReading(0.0 if hit else 1.0, 1.0 if hit else 0.0, hit)

    def reset(self) -> None:
        pass


class OraclePunctureDetector:
    """Fires on the first frame exposed after the true puncture; its fire ends the insertion."""

    stops_insertion = True

    def __init__(self, world: SimWorld):
        self.world = world

    def update(self, frame: Frame, tip_px) -> OracleReading:
        hit = self.world.truth_at(frame.t).punctured
        return OracleReading(0.0, 0.0, False, probability=float(hit), punctured=hit)

    def reset(self, insert_speed_m_s: float | None = None) -> None:
        pass
