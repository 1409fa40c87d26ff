"""The held-out tip figures: the pull toward the needle's shadow (rvc.perception.tip_eval)."""

import dataclasses

import numpy as np
import pytest

from rvc.config import load_scenario
from rvc.perception.tip_eval import evaluate_tip
from rvc.sim.datasets import shadow_direction_px
from rvc.sim.world import SimWorld
from rvc.types import TipEstimate


def test_the_shadow_lies_away_from_the_light_as_the_microscope_sees_it():
    base = load_scenario()
    mic = dataclasses.replace(base.microscope, tilt_deg=0.0, rotation_deg=0.0, light_azimuth_deg=-120.0)
    world = SimWorld(dataclasses.replace(base, microscope=mic))
    d = shadow_direction_px(world, world.tip_pose.translation)
    # image u along +X, v along -Y: the shadow away from a light at -120 degrees lies toward +X, +Y (up in the image)
    np.testing.assert_allclose(d, [np.cos(np.radians(60)), -np.sin(np.radians(60))], atol=1e-6)
    turned = SimWorld(dataclasses.replace(base, microscope=dataclasses.replace(mic, rotation_deg=90.0)))
    d90 = shadow_direction_px(turned, turned.tip_pose.translation)
    assert abs(float(np.dot(d, d90))) < 1e-6  # the picture turned a quarter: so is the shadow's direction


class _PulledDetector:
    """Tracks every tip ``pull`` px toward its shadow (and acquires it exactly)."""

    reacquire_below = 0.25

    def __init__(self, truth, pull):
        self.truth, self.pull, self.k = truth, pull, 0

    def track(self, frame, around):
        (u, v), d = self.truth[self.k]
        return TipEstimate(u + self.pull * d[0], v + self.pull * d[1], 0.9, frame.t)

    def acquire(self, frame):
        (u, v), _ = self.truth[self.k]
        self.k += 1
        return TipEstimate(u, v, 0.9, frame.t)


def test_the_eval_reports_the_pull_toward_the_shadow_per_height_band():
    rng = np.random.default_rng(0)
    truth, samples = [], []
    for k in range(20):
        ang = rng.uniform(-np.pi, np.pi)
        d = [float(np.cos(ang)), float(np.sin(ang))]
        uv = (100.0 + k, 200.0)
        truth.append((uv, d))
        samples.append((np.zeros((480, 640, 3), np.uint8), uv, {"height_um": 20.0 if k % 2 else 300.0,
                                                                 "shadow_dir_px": d}))
    out = evaluate_tip(_PulledDetector(truth, 0.4), samples, np.random.default_rng(1))
    assert out["track_by_height"]["0-150 um"]["toward_shadow_px"] == pytest.approx(0.4)
    assert out["track_by_height"]["150-600 um"]["toward_shadow_px"] == pytest.approx(0.4)
    assert out["track"]["median_px"] == pytest.approx(0.4)
    assert out["acquire"]["median_px"] == pytest.approx(0.0, abs=1e-9)
