"""Goal clicks that need confirmation (issue 7, bad input): off any vessel, or near the edge;
outside the image is refused."""

import numpy as np
import pytest

from rvc.config import load_scenario
from rvc.perception.goal_check import goal_warnings
from rvc.sim.world import SimWorld
from rvc.trials.campaign import simulated_click


@pytest.fixture(scope="module")
def world_frame():
    world = SimWorld(load_scenario())
    world.step(0.1)
    return world, world.camera.grab().image


def test_a_click_on_a_vein_needs_no_confirmation(world_frame):
    world, image = world_frame
    for seed in range(4):
        _, px = simulated_click(world, np.random.default_rng(seed))
        assert goal_warnings(image, px) == []


def test_bare_retina_and_the_edge_are_flagged_and_outside_is_refused(world_frame):
    _, image = world_frame
    assert any("no vessel" in w for w in goal_warnings(image, (100, 100)))  # bare retina in the default eye
    assert any("image edge" in w for w in goal_warnings(image, (320, 5)))
    with pytest.raises(ValueError, match="outside the 640x480 image"):
        goal_warnings(image, (700, 20))


def test_a_goal_far_from_the_seen_tip_is_flagged(world_frame):
    world, image = world_frame
    _, px = simulated_click(world, np.random.default_rng(0))
    assert goal_warnings(image, px, tip_px=(px[0] - 100, px[1])) == []
    far = goal_warnings(image, px, tip_px=(px[0] - 350, px[1] - 40))
    assert len(far) == 1 and "352 px from the needle tip" in far[0]
