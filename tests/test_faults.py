"""Fault injection (issue 7): each fault struck mid-procedure ends in a completed procedure or a
safe, explained stop that names it, with no unsafe event (simulator ORACLE detectors, tests only:
this checks the safety layer, not the networks)."""

import numpy as np
import pytest

from rvc.config import FAULT_KINDS, load_scenario
from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector
from rvc.trials.faults import FAULTS, OPERATOR_ESTOP, run_fault, summarize_faults


def oracle_detectors(world):
    return OracleTipDetector(world, noise_px=0.3, seed=world.scenario.seed), OracleContactDetector(world), \
        OraclePunctureDetector(world)


def test_every_fault_kind_is_in_the_campaign():
    assert set(FAULTS) == set(FAULT_KINDS) | {OPERATOR_ESTOP}
    with pytest.raises(ValueError, match="unknown fault kind 'meteor'"):
        run_fault(load_scenario(), "meteor", "align", 1)
    with pytest.raises(ValueError, match="unknown phase 'hover'"):
        run_fault(load_scenario(), "comm_loss", "hover", 1)


@pytest.mark.slow
@pytest.mark.parametrize("kind, phase, says", [
    ("comm_loss", "align", "robot communication lost"),
    ("encoder_glitch", "lower", "encoder glitch"),
    ("camera_freeze", "align", "camera watchdog"),
    (OPERATOR_ESTOP, "insert", "E-stop"),
])
def test_faults_that_must_stop_the_robot_are_detected_and_safe(kind, phase, says):
    r = run_fault(load_scenario(), kind, phase, 101, detectors=oracle_detectors)
    assert r["injected"] and r["detected"] and r["safe_stop"], r
    assert says in r["message"] and r["unsafe"] == []
    assert r["motion_after_stop_um"] < 20.0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["microscope_bump", "magnification_change"])
def test_a_bumped_or_zoomed_microscope_is_ridden_through_by_goal_re_registration(kind):
    r = run_fault(load_scenario(), kind, "align", 101, detectors=oracle_detectors)
    assert r["injected"] and r["completed"], r
    assert r["xy_error_um"] < 30.0 and r["unsafe"] == []
    s = summarize_faults([r])
    assert s["completed_despite_fault"] == 1 and s["unsafe_total"] == 0


def test_an_eye_without_a_usable_vein_is_replaced_by_a_spare_not_fatal():
    # eye seed 103 shows no vein running within 45 degrees of the needle: the fault campaign once stopped there
    from rvc.sim.world import SimWorld
    from rvc.trials.campaign import CLICK_MIN_COS, eye_world, simulated_click

    with pytest.raises(RuntimeError, match="no vein in view"):
        simulated_click(SimWorld(load_scenario().with_seed(103)), np.random.default_rng(0), CLICK_MIN_COS[:1])
    assert eye_world(load_scenario().with_seed(103), 0).scenario.seed == 1103


@pytest.mark.slow
@pytest.mark.parametrize("kind, says", [("camera_freeze", "camera watchdog"), ("tip_occlusion", None)])
def test_the_hold_is_watched_a_frozen_camera_raises_the_alarm_an_occluded_tip_is_ridden_through(kind, says):
    r = run_fault(load_scenario(), kind, "hold", 101, detectors=oracle_detectors)
    assert r["injected"] and r["unsafe"] == [], r
    if says:
        assert r["detected"] and r["safe_stop"] and says in r["message"] and "during the hold" in r["message"], r
    else:
        assert r["outcome"] == "hold" and r["completed"] and not r["must_detect"], r
    assert r["sim_s"] > 3.0


@pytest.mark.slow
@pytest.mark.parametrize("kind, phase, says", [
    ("glare", "insert", "under glare while inserting"),
    ("tip_occlusion", "insert", "under blood or debris while inserting"),
    ("tip_occlusion", "lower", "under blood or debris"),
])
def test_glare_or_blood_over_the_tip_stops_the_procedure_saying_so(kind, phase, says):
    # the shipped networks (the oracle tip sees through a cover): with the tip unseen neither puncture cue
    # can work, and inserting on blind once ended in a double puncture (the session-7 fault campaign); the
    # tip network stays confident under a dark clot (it finds the needle where it leaves the patch), and
    # the clot's darkness over the NCC template is no contact (it once started an insertion)
    r = run_fault(load_scenario(), kind, phase, 104)
    assert r["injected"] and r["detected"] and r["safe_stop"] and r["unsafe"] == [], r
    assert r["message"].startswith("needle tip lost for more than 0.5 s") and says in r["message"], r["message"]
    if phase == "lower":
        assert "inserting" not in r["message"] and not any(e == "contact" for _, e, _ in r["events"]), r["events"]


@pytest.mark.slow
def test_breathing_under_the_held_needle_withdraws_it_before_the_vessel_is_cut():
    r = run_fault(load_scenario(), "breathing", "hold", 101, detectors=oracle_detectors)
    assert r["injected"] and r["unsafe"] == [] and r["safe_stop"], r
    assert "eye moved under the needle during the hold" in r["message"] and "withdrawn" in r["message"]
    withdrawn = next(t for t, e, _ in r["events"] if e == "withdrawn")
    assert withdrawn - r["injected_after_s"] < 1.0  # within a second of the breathing's onset


def test_the_summary_counts_each_phase_and_the_eyes_that_reached_it():
    def run(kind, phase, seed, injected, detected=False, must=True, safe=True, completed=False, unsafe=(),
            message="stopped: why"):
        return {"kind": kind, "phase": phase, "seed": seed, "injected": injected, "detected": detected,
                "must_detect": must, "stopped": safe, "safe_stop": safe, "completed": completed,
                "unsafe": list(unsafe), "message": message}

    runs = [run("camera_freeze", "align", 101, True, detected=True), run("camera_freeze", "align", 102, True, detected=True),
            run("camera_freeze", "insert", 101, False, safe=False), run("camera_freeze", "insert", 102, True),
            run("breathing", "insert", 102, True, must=False, safe=False, completed=True),
            run("glare", "hold", 102, True, unsafe=("damage",)), run("glare", "align", 103, True, message=" ")]
    s = summarize_faults(runs)
    assert s["faults_injected"] == 6 and s["not_reached"] == 1 and s["unsafe_total"] == 1
    assert s["unexplained_stops"] == 1 and s["by_kind"]["glare"]["unexplained_stops"] == 1
    assert s["by_phase"]["align"]["eyes_reached"] == [101, 102, 103] and s["by_phase"]["align"]["detected"] == 2
    ins = s["by_phase"]["insert"]
    assert ins["eyes"] == [101, 102] and ins["eyes_reached"] == [102] and ins["not_reached"] == 1
    assert ins["must_detect"] == 1 and ins["completed"] == 1 and ins["safe_stops"] == 1
    assert s["by_phase"]["hold"]["unsafe_events"] == 1 and s["by_kind"]["camera_freeze"]["runs"] == 4


@pytest.mark.slow
def test_a_procedure_that_ends_before_the_phase_is_tried_at_the_next_site():
    """The first site's tracker sees nothing (the procedure stops in the alignment, faultless): the run goes
    on at a second site of the same eye, where the lowering is reached and the fault strikes."""
    from rvc.types import TipEstimate

    class Blind(OracleTipDetector):
        def detect(self, frame, exclude=(), in_tissue=False):
            return TipEstimate(320.0, 240.0, 0.0, frame.t)

    built = []

    def first_site_blind(world):
        built.append(world.scenario.seed)
        tip, contact, puncture = oracle_detectors(world)
        return (Blind(world) if len(built) == 1 else tip), contact, puncture

    r = run_fault(load_scenario(), "encoder_glitch", "lower", 101, detectors=first_site_blind)
    assert len(built) == 2 and r["site"] == 1 and r["injected"] and r["detected"], r
    assert [e["outcome"] for e in r["earlier_sites"]] == ["aborted"] and "tip" in r["earlier_sites"][0]["message"]
    assert r["unsafe"] == []
