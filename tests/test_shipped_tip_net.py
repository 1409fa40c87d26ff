"""The shipped tip weights load safely and find the tip on freshly rendered held-out frames
(a looser floor than the issue's targets, which `rvc eval tip` measures)."""

import numpy as np
import pytest

from rvc.config import load_scenario
from rvc.perception.tip_detector import DEFAULT_WEIGHTS, TipDetector
from rvc.sim.datasets import HELDOUT_SEEDS, tip_samples
from rvc.types import Frame


@pytest.mark.slow
def test_shipped_weights_track_the_tip_near_the_retina():
    det = TipDetector(DEFAULT_WEIGHTS)
    rng = np.random.default_rng(7)
    errors = []
    for image, (u, v), meta in tip_samples(load_scenario(), 30, HELDOUT_SEEDS, start=5):
        if meta["height_um"] > 150:  # near or on the tissue, where the controller relies on it
            continue
        est = det.track(Frame(image, 0.0), (u + rng.uniform(-20, 20), v + rng.uniform(-20, 20)))
        errors.append(np.hypot(est.u - u, est.v - v))
    assert len(errors) >= 5
    assert np.median(errors) < 6.0, errors
