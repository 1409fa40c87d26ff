"""Glare over the tip (issue 7, perception gating): saturated pixels about the tip."""

import numpy as np

from rvc.config import load_scenario
from rvc.perception.glare import GLARE_SHARE, glare_over, glare_share
from rvc.sim.world import SimWorld, _patch


def test_a_rendered_frame_has_no_glare_at_the_tip_and_the_glare_fault_does():
    world = SimWorld(load_scenario(None))
    world.step(0.2)  # past the camera latency
    image = world.camera.grab().image.copy()
    tip = world.truth().tip_px
    assert glare_share(image, tip) < 0.05 and not glare_over(image, tip)
    _patch(image, tip, 30.0, bright=True)  # what the glare fault paints
    assert glare_share(image, tip) > 0.9 and glare_over(image, tip)
    dark = world.camera.grab().image.copy()
    _patch(dark, tip, 30.0, bright=False)  # debris or blood: dark, not glare
    assert not glare_over(dark, tip)


def test_glare_share_counts_the_disc_only_and_is_zero_off_the_image():
    image = np.zeros((480, 640, 3), np.uint8)
    image[:, 320:] = 255  # the right half saturated
    assert abs(glare_share(image, (320.0, 240.0)) - 0.5) < 0.05
    assert glare_share(image, (600.0, 240.0)) == 1.0
    assert glare_share(image, (-100.0, -100.0)) == 0.0
    assert GLARE_SHARE < 0.5
