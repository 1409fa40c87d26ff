"""Goal re-registration: the retina's image motion since Start, a similarity transform fitted to
ORB matches against the Start frame (a bumped microscope, a breathing eye or a magnification change
moves the clicked vein in the image)."""

import dataclasses

import cv2
import numpy as np
import pytest

from rvc.config import load_scenario
from rvc.perception.retina_motion import RetinaMotion
from rvc.procedure.navigation import NavState, Observation, current_goal
from rvc.sim.microscope import project
from rvc.sim.world import SimWorld
from rvc.trials.campaign import simulated_click


@pytest.fixture(scope="module")
def world():
    w = SimWorld(load_scenario())
    w.step(0.1)
    return w


@pytest.fixture(scope="module")
def frame(world):
    return world.camera.grab().image


@pytest.mark.parametrize("dx, dy", [(0.0, 0.0), (3.3, -1.7), (-25.0, 12.5)])
def test_a_shifted_frame_gives_its_shift(frame, dx, dy):
    moved = cv2.warpAffine(frame, np.float32([[1, 0, dx], [0, 1, dy]]), (640, 480))
    inner = (slice(40, 440), slice(40, 600))  # new content comes in at the edges, as when the microscope moves
    m = RetinaMotion(frame[inner]).transform(moved[inner])
    assert m.inliers >= 30 and m.scale == pytest.approx(1.0, abs=0.01)
    assert m.apply((280.0, 200.0)) == pytest.approx((280.0 + dx, 200.0 + dy), abs=1.0)  # 5-7 um


@pytest.mark.parametrize("px_per_mm", [175.0, 210.0])
def test_a_magnification_change_carries_the_clicked_vein_point_with_it(world, px_per_mm):
    cam = world.camera_state
    zoomed = dataclasses.replace(cam, px_per_mm=px_per_mm)
    for seed in range(50):  # a clicked vein point that stays in view once zoomed
        target, goal = simulated_click(world, np.random.default_rng(seed))
        u, v = project(zoomed, target[None])[0]
        if 40 < u < 600 and 40 < v < 440:
            break
    scene = world.render_scene(world.clock.now())
    ref, now = world.renderer.render(scene, cam), world.renderer.render(scene, zoomed)
    m = RetinaMotion(ref).transform(now)
    truth = project(zoomed, target[None])[0]
    assert 0 < truth[0] < 640 and 0 < truth[1] < 480
    assert np.hypot(*(truth - goal)) > 30.0  # the clicked pixel no longer marks the vein
    assert np.hypot(*(np.array(m.apply(goal)) - truth)) < 2.5  # about 10 um at 210 px/mm
    assert m.scale == pytest.approx(px_per_mm / cam.px_per_mm, rel=0.02)


def test_nothing_to_match_is_no_motion_with_no_support(frame):
    m = RetinaMotion(frame).transform(np.zeros_like(frame))
    assert m.inliers == 0 and m.apply((10.0, 20.0)) == (10.0, 20.0)


def test_the_goal_moves_with_the_retina_and_sizes_must_match(frame):
    st = NavState(goal_px=(300.0, 200.0))
    obs = Observation(t=0.0, tip_xyz=np.zeros(3), tip_axis=np.array([0, 0, -1.0]), goal_shift_px=(4.0, -2.0))
    np.testing.assert_allclose(current_goal(st, obs), [304.0, 198.0])
    with pytest.raises(ValueError, match="differs"):
        RetinaMotion(frame).transform(frame[:240])


def test_the_image_jump_at_the_tip_is_the_microscopes_shift_or_zoom_not_the_slow_drift():
    from rvc.perception.retina_motion import image_jump_px
    from rvc.procedure.loop import CAMERA_JUMP_PX

    still = np.eye(2, 3)
    drift = np.array([[1.0, 0.0, 5.3], [0.0, 1.0, -2.0]])  # the eye has drifted since Start ...
    breath = drift + np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.2]])  # ... and a frame of breathing on
    assert image_jump_px(drift, breath, (400.0, 300.0)) < CAMERA_JUMP_PX
    bumped = drift + np.array([[0.0, 0.0, 18.0], [0.0, 0.0, -24.0]])  # a 30 px bump
    assert image_jump_px(drift, bumped, (400.0, 300.0)) == pytest.approx(30.0)
    zoom = np.array([[1.2, 0.0, -64.0], [0.0, 1.2, -48.0]])  # x 1.2 about the image centre (320, 240)
    assert image_jump_px(still, zoom, (420.0, 240.0)) == pytest.approx(20.0)
    assert image_jump_px(zoom, zoom, (420.0, 240.0)) == pytest.approx(0.0)
