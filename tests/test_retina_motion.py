"""Goal re-registration: the retina's image motion since Start, by phase correlation against the
Start frame (a bumped microscope or a breathing eye moves the clicked vein in the image)."""

import cv2
import numpy as np
import pytest

from rvc.config import load_scenario
from rvc.perception.retina_motion import RetinaMotion
from rvc.procedure.navigation import NavState, Observation, current_goal
from rvc.sim.world import SimWorld


@pytest.fixture(scope="module")
def frame():
    world = SimWorld(load_scenario())
    world.step(0.1)
    return world.camera.grab().image


@pytest.mark.parametrize("dx, dy", [(0.0, 0.0), (3.3, -1.7), (-25.0, 12.5)])
def test_a_shifted_frame_gives_its_shift(frame, dx, dy):
    moved = cv2.warpAffine(frame, np.float32([[1, 0, dx], [0, 1, dy]]), (640, 480))
    inner = (slice(40, 440), slice(40, 600))  # new content comes in at the edges, as when the microscope moves
    s = RetinaMotion(frame[inner]).shift(moved[inner])
    assert s.dx == pytest.approx(dx, abs=0.4) and s.dy == pytest.approx(dy, abs=0.4)
    assert s.response > 0.3


def test_the_goal_moves_with_the_retina_and_sizes_must_match(frame):
    st = NavState(goal_px=(300.0, 200.0))
    obs = Observation(t=0.0, tip_xyz=np.zeros(3), tip_axis=np.array([0, 0, -1.0]), goal_shift_px=(4.0, -2.0))
    np.testing.assert_allclose(current_goal(st, obs), [304.0, 198.0])
    with pytest.raises(ValueError, match="differs"):
        RetinaMotion(frame).shift(frame[:240])
