"""Static look-alikes of the tip: the watch, the decoder's exclusion, and procedures that meet one (beside the
goal: the tip dead-reckoned)."""

import numpy as np
import pytest
import torch

from rvc.config import load_scenario
from rvc.perception.decoy_watch import StaticDecoyWatch
from rvc.perception.tip_net import decode
from rvc.perception.tip_odometry import TipOdometry
from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector
from rvc.trials.campaign import run_eye
from rvc.types import TipEstimate

J = 136.33e3 * np.array([[0.0, -1.0], [1.0, 0.0]])  # px per m: the image rotated 90 degrees from the robot


def _feed(watch, estimates, robot_xy, dt=1 / 30, conf=0.8, M=None):
    fired = []
    for k, (px, xy) in enumerate(zip(estimates, robot_xy)):
        fired.append(watch.update(TipEstimate(px[0], px[1], conf, k * dt), [xy[0], xy[1], 0.0], J, M))
    return fired


def _moves(n, total_px):
    """Robot XY moving the tip ``total_px`` along the image's u axis over ``n`` frames (through ``J``)."""
    step = np.linalg.solve(J, [total_px / (n - 1), 0.0])
    return [k * step for k in range(n)]


def test_an_estimate_that_stays_put_while_the_robot_moves_the_tip_is_a_decoy():
    w = StaticDecoyWatch()
    xy = _moves(40, 19.0)  # 1.3 s of frames
    fired = _feed(w, [(300.0 + 0.1 * (k % 3), 200.0) for k in range(40)], xy)
    assert any(fired) and len(w.decoys) == 1
    (u, v, r), = w.excluded(None)
    assert (u, v) == pytest.approx((300.1, 200.0), abs=0.2) and r == w.radius_px


def test_an_estimate_that_follows_the_robot_is_no_decoy():
    w = StaticDecoyWatch()
    xy = _moves(40, 39.0)
    assert not any(_feed(w, [(300.0 + k * 1.0 + 0.5 * (k % 2), 200.0) for k in range(40)], xy))
    # nor is a still estimate while the robot has moved the tip less than min_explained_px
    w2 = StaticDecoyWatch()
    assert not any(_feed(w2, [(300.0, 200.0)] * 40, _moves(40, 9.0)))
    # nor one the robot moved enough in less than min_window_s (a lag of the image behind the encoders)
    w4 = StaticDecoyWatch()
    assert not any(_feed(w4, [(300.0, 200.0)] * 20, _moves(20, 30.0)))
    # nor frames below the confidence floor
    w3 = StaticDecoyWatch()
    assert not any(_feed(w3, [(300.0, 200.0)] * 40, _moves(40, 19.0), conf=0.05))


def test_decoys_move_with_the_retina_and_reset_with_a_procedure():
    w = StaticDecoyWatch()
    M = np.array([[1.0, 0.0, 4.0], [0.0, 1.0, -2.0]])  # the retina moved 4 px right, 2 up since Start
    _feed(w, [(304.0, 198.0)] * 40, _moves(40, 19.0), M=M)
    assert w.decoys and np.allclose(w.decoys[0], [300.0, 200.0])  # kept in Start coordinates
    M2 = np.array([[1.0, 0.0, -6.0], [0.0, 1.0, 3.0]])
    (u, v, _), = w.excluded(M2)
    assert (u, v) == pytest.approx((294.0, 203.0))
    w.reset()
    assert w.excluded(None) == []
    with pytest.raises(ValueError, match="max_ratio"):
        StaticDecoyWatch(max_ratio=1.5)


def test_decode_leaves_the_excluded_discs_out_of_the_map():
    logits = torch.full((1, 64, 64), -10.0)
    logits[0, 20, 10] = 8.0  # the look-alike, stronger
    logits[0, 40, 50] = 6.0  # the tip
    (d,) = decode(logits)
    assert (d.u, d.v) == pytest.approx((10, 20), abs=0.1)
    (e,) = decode(logits, exclude=[(10.0, 20.0, 4.0)])
    assert (e.u, e.v) == pytest.approx((50, 40), abs=0.1)
    assert e.confidence > d.confidence * 0.5  # the mass left is the tip's


class _LookAlike(OracleTipDetector):
    """The truth, except that once the Jacobian is learnt a fixed image point ``offset_px`` from the
    goal, toward where the tip then is, takes the estimate once the tip comes within ``capture_px`` of it and
    holds it until the tip is twice that away (a vessel end the network prefers, sticky as the tracker's
    crop follows it), unless the caller excludes it."""

    def __init__(self, world, offset_px, capture_px=30.0):
        super().__init__(world, noise_px=0.3, seed=world.scenario.seed)
        self.decoy, self.offset_px, self.capture_px, self.held = None, offset_px, capture_px, False

    def watch(self, lp) -> None:
        st = lp.state
        if self.decoy is None and st.goal_px is not None and st.servo.updates >= 2 and lp.records:
            goal, tip = np.array(st.goal_px), np.array(lp.records[-1]["tip_px"])
            self.decoy = goal + self.offset_px * (tip - goal) / np.linalg.norm(tip - goal)

    def detect(self, frame, exclude=(), in_tissue=False):
        est = super().detect(frame)
        if self.decoy is None or any(np.hypot(self.decoy[0] - u, self.decoy[1] - v) <= r for u, v, r in exclude):
            return est
        off = np.hypot(*(np.array([est.u, est.v]) - self.decoy))
        self.held = off <= (2 * self.capture_px if self.held else self.capture_px)
        return TipEstimate(float(self.decoy[0]), float(self.decoy[1]), 0.6, frame.t) if self.held else est


def _trial_with_a_look_alike(offset_px=25.0, also=lambda world, lp: None, capture_px=30.0):
    made = []

    def detectors(world):
        made.append(_LookAlike(world, offset_px, capture_px))
        return made[-1], OracleContactDetector(world), OraclePunctureDetector(world)

    def on_frame(world, lp):
        made[-1].watch(lp)
        also(world, lp)

    (t,) = run_eye(load_scenario(), eye=0, per_eye=1, mpc_from=1, detectors=detectors,  # no MPC: the paper's first half
                   on_frame=on_frame)
    assert made[-1].decoy is not None  # the look-alike was there
    return t


@pytest.mark.slow
def test_a_procedure_that_meets_a_static_look_alike_leaves_it_out_and_reaches_the_hold():
    t = _trial_with_a_look_alike()
    events = [e for _, e, _ in t["events"]]
    assert "decoy" in events and events.index("decoy") < events.index("aligned")
    assert t["outcome"] == "hold" and t["in_lumen"], t["message"]


@pytest.mark.slow
def test_without_the_watch_the_same_look_alike_holds_the_alignment(monkeypatch):
    monkeypatch.setattr(StaticDecoyWatch, "update", lambda self, *a: False)
    t = _trial_with_a_look_alike()
    assert t["outcome"] == "aborted" and "could not align" in t["message"], t["message"]


@pytest.mark.slow
def test_beside_a_look_alike_by_the_goal_the_tip_is_dead_reckoned_to_the_hold():
    # taken for the tip from 12 px on, as the network took eye 1's (paper campaign, 4th site): a short carry
    t = _trial_with_a_look_alike(offset_px=10.0, capture_px=12.0)
    events = [e for _, e, _ in t["events"]]
    assert events.index("decoy") == events.index("dead reckoning") - 1 < events.index("aligned")
    assert t["outcome"] == "hold" and t["in_lumen"] and not t["double_puncture"], t["message"]
    assert t["xy_error_um"] < 16.0


@pytest.mark.slow
def test_with_nothing_to_reckon_from_a_look_alike_by_the_goal_ends_the_procedure_asking_for_another_goal(monkeypatch):
    monkeypatch.setattr(TipOdometry, "start", lambda self, decoy_px: False)
    t = _trial_with_a_look_alike(offset_px=10.0)
    assert t["outcome"] == "aborted" and "click a goal farther" in t["message"], t["message"]
    assert t["duration_s"] < 15.0  # said at once, not after the first alignment's 25 s


@pytest.mark.slow
def test_the_microscope_moving_while_the_tip_is_dead_reckoned_is_a_safe_stop():
    bumped = []

    def bump(world, lp):
        if not bumped and any(e == "dead reckoning" for _, e, _ in lp.events):
            bumped.append(world.inject("microscope_bump", 0.0, 30.0))

    t = _trial_with_a_look_alike(offset_px=10.0, also=bump, capture_px=12.0)
    assert bumped and t["outcome"] == "aborted" and "dead-reckoned" in t["message"], t["message"]
    assert t["motion_after_stop_um"] < 5.0 and not t["damage"]


def test_a_jacobian_far_from_a_scaled_rotation_is_not_trusted_to_explain_motion():
    w = StaticDecoyWatch()
    skewed = J @ np.diag([1.8, 1.0])  # learnt 1.8 x too large along one robot axis
    fired = [w.update(TipEstimate(300.0, 200.0, 0.8, k / 30), [*_moves(40, 19.0)[k], 0.0], skewed, None)
             for k in range(40)]
    assert not any(fired)
