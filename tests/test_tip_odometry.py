"""Dead reckoning of the tip beside a look-alike: the anchor it takes and where it carries it."""

import numpy as np
import pytest

from rvc.perception.tip_odometry import TipOdometry
from rvc.types import TipEstimate

J = 136.33e3 * np.array([[0.0, -1.0], [1.0, 0.0]])  # px per m: the image rotated 90 degrees from the robot


def test_the_anchor_is_the_newest_confident_estimate_clear_of_the_look_alike():
    odo = TipOdometry(clear_px=6.0)
    odo.observe(TipEstimate(300.0, 200.0, 0.9, 0.0), [1e-3, 0.0, -1e-3])
    odo.observe(TipEstimate(310.0, 200.0, 0.9, 0.1), [2e-3, 0.0, -1e-3])  # the newest clear one
    odo.observe(TipEstimate(330.0, 200.0, 0.3, 0.2), [3e-3, 0.0, -1e-3])  # not confident: never an anchor
    odo.observe(TipEstimate(318.0, 200.0, 0.9, 0.3), [4e-3, 0.0, -1e-3])  # on the look-alike
    assert odo.start((320.0, 200.0)) and odo.active
    px, xy = odo.anchor
    assert px.tolist() == [310.0, 200.0] and xy.tolist() == [2e-3, 0.0]


def test_the_tip_is_carried_with_the_robot_through_the_jacobian():
    odo = TipOdometry()
    odo.observe(TipEstimate(310.0, 200.0, 0.9, 0.0), [2e-3, 1e-3, -1e-3])
    assert odo.start((330.0, 200.0))
    est = odo.estimate([2e-3 + 50e-6, 1e-3 - 20e-6, -1.2e-3], J, 1.5)  # Z travel does not move it
    assert (est.u, est.v) == pytest.approx((310.0 + 136.33e3 * 20e-6, 200.0 + 136.33e3 * 50e-6))
    assert est.confidence == 1.0 and est.t == 1.5


def test_no_anchor_without_a_confident_estimate_clear_of_it_and_reset_forgets():
    odo = TipOdometry(history_s=1.0)
    odo.observe(TipEstimate(310.0, 200.0, 0.9, 0.0), [0.0, 0.0, 0.0])
    odo.observe(TipEstimate(329.0, 200.0, 0.9, 1.5), [0.0, 0.0, 0.0])  # the clear one is now too old
    assert not odo.start((330.0, 200.0)) and not odo.active
    with pytest.raises(RuntimeError, match="no anchor"):
        odo.estimate([0.0, 0.0, 0.0], J, 2.0)
    odo.observe(TipEstimate(300.0, 200.0, 0.9, 2.0), [0.0, 0.0, 0.0])
    assert odo.start((330.0, 200.0))
    odo.reset()
    assert not odo.active and not odo.start((330.0, 200.0))


@pytest.mark.parametrize("kw", [dict(history_s=0.0), dict(min_confidence=1.0), dict(clear_px=-1.0)])
def test_bad_parameters_are_refused(kw):
    with pytest.raises(ValueError, match="tip-odometry"):
        TipOdometry(**kw)
