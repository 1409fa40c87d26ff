"""Operator models of the comparison study (rvc/trials/operators.py): tremor amplitude,
minimum-jerk sub-movements, and a modelled surgeon's trial whose reaction delays and
figures come out of the simulator's truth."""

import numpy as np
import pytest

from rvc.config import load_scenario
from rvc.sim.world import SimWorld
from rvc.trials.campaign import operator_preposition, simulated_click
from rvc.trials.compare import write_comparison
from rvc.trials.operators import OperatorModel, Tremor, for_mode, min_jerk, run_operator_trial


def test_tremor_has_its_rms_and_physiological_band():
    tremor = Tremor(182e-6, np.random.default_rng(0))
    t = np.arange(0, 20, 1e-3)
    x = np.array([tremor(s) for s in t])
    assert np.sqrt(np.mean(np.sum(x**2, axis=1))) == pytest.approx(182e-6, rel=0.15)
    spectrum = np.abs(np.fft.rfft(x[:, 0]))
    f = np.fft.rfftfreq(len(t), 1e-3)
    assert 6.0 <= f[np.argmax(spectrum)] <= 12.0


def test_cooperative_control_filters_the_tremor_and_modes_are_checked():
    assert for_mode("assisted").tremor_rms_m == pytest.approx(0.05 * 182e-6)
    assert for_mode("freehand").tremor_rms_m == pytest.approx(182e-6)
    with pytest.raises(ValueError, match="operator mode"):
        OperatorModel("telepathic")


def test_minimum_jerk_profile():
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0 and min_jerk(0.5) == pytest.approx(0.5)
    assert min_jerk(-1.0) == 0.0 and min_jerk(2.0) == 1.0
    s = np.linspace(0, 1, 101)
    assert np.all(np.diff([min_jerk(x) for x in s]) >= 0)


def _prepositioned():
    """The default eye with a simulated goal click, the needle brought above it by the operator."""
    sc = load_scenario(None)
    world = SimWorld(sc.with_seed(sc.seed))
    world.step(0.1)
    rng = np.random.default_rng(0)
    target, goal = simulated_click(world, rng)
    operator_preposition(world, target, rng, (0.4e-3, 1.0e-3))
    return world, rng, target, goal


@pytest.mark.slow
def test_assisted_trial_reacts_to_truth_with_human_delays(tmp_path):
    world, rng, target, goal = _prepositioned()
    model = for_mode("assisted")
    r = run_operator_trial(world, model, goal, 0, rng, target_m=target)
    assert r["outcome"] == "hold" and r["mode"] == "assisted"
    rows, truth = r["telemetry"], r["truth"]
    t0 = truth[0]["t"] - rows[0]["t"]
    punct = next(g["t"] - t0 for g in truth if g["punctured"])
    hold = r["duration_s"]
    assert hold - punct >= model.reaction_s - 0.01  # the surgeon stops a reaction time after seeing it
    assert r["xy_error_um"] is not None and r["rcm_error_max_um"] > 22.0  # no virtual RCM in cooperative mode
    from rvc.trials.campaign import summarize, write_campaign

    write_campaign([r], summarize([r], 1.0), tmp_path / "assisted")
    from rvc.trials.report import write_report

    assert write_report(tmp_path / "assisted").is_file()  # the campaign report takes operator trials too
    report = write_comparison([tmp_path / "assisted"], tmp_path / "cmp")
    assert "assisted" in report.read_text() and (tmp_path / "cmp" / "figures" / "I_z_overshoot.png").is_file()


def test_the_operator_backs_a_needle_left_in_the_tissue_out_along_itself_before_moving_on():
    """Session 32: after a stop 0.4 mm down, the jog to the next site went straight through the tissue and
    cut an artery (the next trial began with the tip on the tissue)."""
    world, rng, _, _ = _prepositioned()
    q = world.robot.q_true.copy()
    tip = world.kin.tip_pose(q).translation
    deep = world.eye.surface_z(tip[:2]) - 0.3e-3 - tip[2]  # straight down, 0.3 mm into the tissue
    world.place_needle(q + np.r_[0.0, 0.0, deep, 0.0, 0.0])
    world.step(0.05)
    assert world.truth().contact
    damage = len(world.truth().damage)
    pose = world.tip_pose
    start, axis = pose.translation.copy(), pose.rotation[:, 2]
    in_tissue, step = [], world.step

    def watched(dt, render=True):
        step(dt, render)
        p = world.tip_pose.translation
        if p[2] < world.eye.surface_z(p[:2]):
            in_tissue.append(p - start)

    world.step = watched
    target, _ = simulated_click(world, rng)
    operator_preposition(world, target, rng, (0.4e-3, 1.0e-3))
    assert in_tissue and max(np.linalg.norm(np.cross(d, axis)) for d in in_tissue) < 5e-6  # only along the needle
    truth = world.truth()
    assert not truth.contact and truth.damage[damage:] == ()
    tip = world.tip_pose.translation
    assert 0.1e-3 <= tip[2] - world.eye.surface_z(tip[:2]) <= 0.3e-3  # above the next site, as asked
