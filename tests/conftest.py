"""Fixtures shared by the control tests: one kinematic model and one optimiser (building it takes ~1 s)."""

import pytest

from rvc.control.rcm_trajectory import RcmTrajectoryOptimizer
from rvc.robot.kinematics import SherKinematics


@pytest.fixture(scope="session")
def kin():
    return SherKinematics()


@pytest.fixture(scope="session")
def opt():
    return RcmTrajectoryOptimizer()
