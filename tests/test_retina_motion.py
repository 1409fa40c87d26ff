"""Goal re-registration: the retina's image motion since Start, a similarity transform fitted to
the Start frame's corners tracked by Lucas-Kanade, or to ORB matches when too few of them agree (a
bumped microscope, a breathing eye or a magnification change moves the clicked vein in the image)."""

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


def test_a_breathing_eye_is_followed_to_a_fraction_of_a_pixel_while_the_needle_moves():
    """Session 32: ORB matches alone were 0.58 px off (median) under the breathing scenario's focus changes."""
    w = SimWorld(load_scenario("breathing"))
    w.step(0.1)
    start = w.camera.grab()
    target, goal = simulated_click(w, np.random.default_rng(3))
    seen_at = lambda t: project(w.camera_state, (target + w.eye_offset(t) - w.eye_offset(start.t))[None])[0]  # noqa: E731
    motion, errors, moved = RetinaMotion(start.image), [], []
    for k in range(75):  # 2.5 s: half a breath, the needle swept across the view
        w.robot.command_velocity(np.array([3e-3 * np.sin(k / 8), 3e-3 * np.cos(k / 10), 0.0, 0.0, 0.0]))
        w.step(1 / 30)
        frame = w.camera.grab()
        m = motion.transform(frame.image)
        truth = seen_at(frame.t)
        errors.append(np.hypot(*(np.array(m.apply(seen_at(start.t))) - truth)))
        moved.append(np.hypot(*(truth - seen_at(start.t))))
    assert max(moved) > 0.3  # the vein moved in the image ...
    assert np.median(errors) < 0.1 and max(errors) < 0.25  # ... and the transform followed it


def test_after_a_zoom_the_transform_is_kept_frame_after_frame(world):
    cam = world.camera_state
    scene = world.render_scene(world.clock.now())
    ref = world.renderer.render(scene, cam)
    zoomed = [world.renderer.render(scene, dataclasses.replace(cam, px_per_mm=cam.px_per_mm * k)) for k in (1.3, 1.31)]
    motion = RetinaMotion(ref)
    for k, image in zip((1.3, 1.31), zoomed):  # the jump: ORB; the next frame: tracked from it
        m = motion.transform(image)
        assert m.scale == pytest.approx(k, rel=0.003)
        assert m.apply((320.0, 240.0)) == pytest.approx((320.0, 240.0), abs=1.0)  # the zoom is about the centre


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
