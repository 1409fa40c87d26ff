"""SHER kinematics (paper, Robot Control): URDF, tip pose, body Jacobian, limits."""

from importlib import resources

import numpy as np
import pinocchio as pin
import pytest

from rvc.robot.kinematics import SherKinematics, urdf_xml

C25, S25 = np.cos(np.deg2rad(25)), np.sin(np.deg2rad(25))


@pytest.fixture(scope="module")
def kin():
    return SherKinematics()


def random_q(kin, rng):
    return rng.uniform(kin.lower, kin.upper)


def test_urdf_loads_through_importlib_resources():
    text = resources.files("rvc.robot").joinpath("data/sher.urdf").read_text()
    assert text == urdf_xml()
    model = pin.buildModelFromXML(text)
    assert model.nq == 5 and model.nv == 5
    assert SherKinematics(text).joint_names == ["x", "y", "z", "roll", "tilt"]


def test_joint_limits_come_from_urdf(kin):
    np.testing.assert_allclose(kin.lower, [-0.025] * 3 + [-np.deg2rad(30)] * 2)
    np.testing.assert_allclose(kin.upper, [0.025] * 3 + [np.deg2rad(30)] * 2)
    np.testing.assert_allclose(kin.velocity_limit, [0.005] * 3 + [0.5] * 2)
    assert kin.prismatic.tolist() == [True, True, True, False, False]


def test_tip_at_origin_pointing_along_insertion_at_zero(kin):
    tip = kin.tip_pose(np.zeros(5))
    np.testing.assert_allclose(tip.translation, 0.0, atol=1e-12)
    np.testing.assert_allclose(tip.rotation[:, 2], [C25, 0.0, -S25], atol=1e-12)
    np.testing.assert_allclose(tip.rotation[:, 1], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(tip.rotation[:, 0], np.cross(tip.rotation[:, 1], tip.rotation[:, 2]), atol=1e-12)


def test_elbow_is_tip_segment_behind_the_tip(kin):
    for q in (np.zeros(5), random_q(kin, np.random.default_rng(3))):
        tip = kin.tip_pose(q)
        elbow = kin.frame_pose(q, kin.ELBOW_FRAME)
        np.testing.assert_allclose(
            elbow.translation, tip.translation - kin.TIP_SEGMENT_M * tip.rotation[:, 2], atol=1e-12
        )
    shaft = kin.frame_pose(np.zeros(5), kin.SHAFT_FRAME).rotation[:, 2]
    bend = np.degrees(np.arccos(shaft @ kin.tip_pose(np.zeros(5)).rotation[:, 2]))
    assert bend == pytest.approx(kin.ELBOW_DEG)
    assert np.degrees(np.arcsin(-shaft[2])) == pytest.approx(70.0)


def test_roll_and_tilt_pivot_about_a_point_on_the_shaft(kin):
    pivot = kin.frame_pose(np.zeros(5), kin.SHAFT_FRAME).translation
    elbow = kin.frame_pose(np.zeros(5), kin.ELBOW_FRAME).translation
    assert np.linalg.norm(pivot - elbow) == pytest.approx(0.060)
    q = np.array([0.0, 0.0, 0.0, 0.3, -0.2])
    np.testing.assert_allclose(kin.frame_pose(q, kin.SHAFT_FRAME).translation, pivot, atol=1e-12)


def test_body_jacobian_matches_finite_differences(kin):
    rng = np.random.default_rng(0)
    eps = 1e-7
    for _ in range(5):
        q = random_q(kin, rng) * 0.9
        T0 = kin.tip_pose(q)
        fd = np.column_stack(
            [pin.log6(T0.inverse() * kin.tip_pose(q + eps * np.eye(5)[i])).vector / eps for i in range(5)]
        )
        J = kin.body_jacobian(q)
        assert J.shape == (6, 5)
        np.testing.assert_allclose(J, fd, atol=1e-6)
        Js = kin.spatial_jacobian(q)
        np.testing.assert_allclose(Js[:3], T0.rotation @ J[:3], atol=1e-12)
        np.testing.assert_allclose(Js[3:], T0.rotation @ J[3:], atol=1e-12)


def test_needle_centerline_runs_from_tip_up_the_shaft(kin):
    q = np.array([0.001, -0.002, 0.003, 0.1, -0.1])
    points, s = kin.needle_centerline(q, n_tip=5, n_shaft=4)
    assert points.shape == (9, 3) and s.shape == (9,)
    np.testing.assert_allclose(points[0], kin.tip_pose(q).translation, atol=1e-12)
    np.testing.assert_allclose(points[4], kin.frame_pose(q, kin.ELBOW_FRAME).translation, atol=1e-12)
    assert s[4] == pytest.approx(kin.TIP_SEGMENT_M)
    assert s[-1] == pytest.approx(kin.TIP_SEGMENT_M + kin.CENTERLINE_SHAFT_M)
    np.testing.assert_allclose(np.linalg.norm(np.diff(points, axis=0), axis=1), np.diff(s), atol=1e-12)
    with pytest.raises(ValueError, match="n_tip"):
        kin.needle_centerline(q, n_tip=1)


def test_limits_check_and_clip(kin):
    inside = np.array([0.01, -0.01, 0.0, 0.2, -0.2])
    outside = np.array([0.03, 0.0, -0.03, 0.0, 1.0])
    assert kin.within_limits(inside)
    assert not kin.within_limits(outside)
    clipped = kin.clip_to_limits(outside)
    assert kin.within_limits(clipped)
    np.testing.assert_allclose(clipped, [0.025, 0.0, -0.025, 0.0, np.deg2rad(30)])


@pytest.mark.parametrize(
    "bad, message",
    [(np.zeros(4), "shape"), (np.zeros((5, 1)), "shape"), ([0, 0, np.nan, 0, 0], "finite"), ([0, 0, 0, np.inf, 0], "finite")],
)
def test_bad_q_raises(kin, bad, message):
    for call in (kin.tip_pose, kin.body_jacobian, kin.spatial_jacobian, kin.within_limits, kin.clip_to_limits):
        with pytest.raises(ValueError, match=message):
            call(bad)
    with pytest.raises(ValueError, match="unknown frame"):
        kin.frame_pose(np.zeros(5), "no_such_frame")
