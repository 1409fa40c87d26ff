"""Glare, blood or debris over the tip (issue 7, perception gating): saturated or nearly black pixels about the tip."""

import numpy as np

from rvc.config import load_scenario
from rvc.perception.tip_cover import DARK_SHARE, GLARE_SHARE, dark_share, glare_share, tip_cover
from rvc.sim.world import SimWorld, _patch


def test_a_rendered_frame_has_nothing_over_the_tip_and_the_glare_and_occlusion_faults_do():
    world = SimWorld(load_scenario(None))
    world.step(0.2)  # past the camera latency
    image = world.camera.grab().image
    tip = world.truth().tip_px
    assert glare_share(image, tip) < 0.05 and dark_share(image, tip) < 0.2 and tip_cover(image, tip) is None
    glare = image.copy()
    _patch(glare, tip, 30.0, bright=True)  # what the glare fault paints
    assert glare_share(glare, tip) > 0.9 and tip_cover(glare, tip) == "glare"
    dark = image.copy()
    _patch(dark, tip, 30.0, bright=False)  # what the tip-occlusion fault paints: debris or blood
    assert glare_share(dark, tip) == 0.0 and dark_share(dark, tip) > 0.9 and tip_cover(dark, tip) == "blood or debris"
    # a clot beside the tip, not over it, hides nothing
    beside = image.copy()
    _patch(beside, (tip[0] + 60, tip[1]), 15.0, bright=False)
    assert tip_cover(beside, tip) is None


def test_the_shares_count_the_disc_only_and_are_zero_off_the_image():
    image = np.full((480, 640, 3), 120, np.uint8)
    image[:, 320:] = 255  # the right half saturated
    image[:240, :320] = 10  # the top left quarter black
    assert abs(glare_share(image, (320.0, 360.0)) - 0.5) < 0.05
    assert abs(dark_share(image, (320.0, 240.0)) - 0.25) < 0.05
    assert glare_share(image, (600.0, 240.0)) == 1.0 and dark_share(image, (100.0, 100.0)) == 1.0
    assert glare_share(image, (-100.0, -100.0)) == 0.0 and dark_share(image, (-100.0, -100.0)) == 0.0
    assert GLARE_SHARE < 0.5 and DARK_SHARE <= 0.5
