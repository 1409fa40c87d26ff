"""Whole cannulations in simulation with ORACLE detectors (simulator truth in place of the
networks, for tests only): the control stack from the three clicks to the hold."""

import numpy as np
import pytest

from rvc.config import load_scenario
from rvc.perception.tip_motion import GrazeWatch
from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector
from rvc.trials.campaign import run_eye, summarize, write_campaign
from rvc.trials.report import write_report


def oracle_detectors(world):
    return OracleTipDetector(world, noise_px=0.3, seed=world.scenario.seed), OracleContactDetector(world), \
        OraclePunctureDetector(world)


@pytest.mark.slow
def test_back_to_back_procedures_end_in_hold_with_the_tip_in_the_lumen(tmp_path):
    # trial 0 without MPC, trial 1 with MPC, same eye back to back (paper protocol)
    trials = run_eye(load_scenario(), eye=0, per_eye=2, mpc_from=1, detectors=oracle_detectors)
    assert [t["mpc"] for t in trials] == [False, True]
    for t in trials:
        assert t["outcome"] == "hold", t["message"]
        assert t["in_lumen"] and not t["double_puncture"] and not t["damage"]
        assert t["success"]
        assert t["xy_error_um"] < 16.0
        assert t["rcm_error_max_um"] < 5.0
        assert abs(t["puncture_overshoot_um"][2]) < 26.0
    s = summarize(trials, wall_s=1.0)
    assert s["n_success"] == 2 and s["double_punctures"] == 0
    write_campaign(trials, s, tmp_path)  # and the report of it (issue 6): table and figures
    report = write_report(tmp_path).read_text()
    assert "| placement error xy, um | mean" in report and "mean 9, max 16" in report
    assert report.count("| hold | yes |") == 2 and "0 double punctures" in report  # each trial's success
    assert {f.name for f in (tmp_path / "figures").glob("*.png")} == {
        "A_B_goals_trajectories.png", "C-J_pixel_error_ncc.png", "K-P_per_trial.png"}
    # same seed, same result
    again = run_eye(load_scenario(), eye=0, per_eye=1, mpc_from=1, detectors=oracle_detectors)
    assert again[0]["xy_error_um"] == pytest.approx(trials[0]["xy_error_um"], abs=1e-9)
    assert np.allclose(again[0]["telemetry"][-1]["q"], trials[0]["telemetry"][-1]["q"])


@pytest.mark.slow
def test_an_advisory_puncture_detector_is_shown_but_the_insertion_ends_on_the_other_cues():
    def advisory(world):
        tip, contact, puncture = oracle_detectors(world)
        puncture.stops_insertion = False
        return tip, contact, puncture

    (t,) = run_eye(load_scenario(), eye=0, per_eye=1, mpc_from=0, detectors=advisory)
    # the oracle tip never falls back into the vein, so nothing but the cap ends this insertion
    assert t["outcome"] == "aborted" and "insertion cap" in t["message"], t["message"]
    inserting = [r for r in t["telemetry"] if r["phase"] == "insert"]
    assert max(r["puncture_probability"] or 0.0 for r in inserting) == 1.0  # its fire was logged


class _BrokenTip:
    def detect(self, frame, exclude=(), in_tissue=False):
        raise ValueError("weights gave NaN")

    def reset(self):
        pass


def test_a_failing_detector_ends_in_a_safe_explained_stop():
    from rvc.procedure.loop import ProcedureLoop
    from rvc.sim.world import SimWorld

    world = SimWorld(load_scenario())
    loop = ProcedureLoop(world.robot, world.camera, _BrokenTip(), OracleContactDetector(world),
                         OraclePunctureDetector(world), kin=world.kin)
    loop.set_goal((320, 240))
    loop.set_rcm()
    loop.request("start")
    with pytest.raises(ValueError, match="NaN"):
        loop.run(world.step, world.clock.now, lambda lp: False, 1.0)
    assert loop.state.phase.value == "aborted" and "weights gave NaN" in loop.state.message
    assert loop.plan is None and not np.any(world.robot.last_sent)


def test_mpc_replans_keep_a_slow_insertion_at_its_planned_speed():
    # regression: re-plans that started from the commanded twist fed the tracker's look-ahead back into the
    # plan, and a 6 s insertion at 0.025 mm/s sped up until it ran away by millimetres at the speed limit
    from rvc.procedure.loop import ProcedureLoop
    from rvc.sim.world import SimWorld

    world = SimWorld(load_scenario())
    loop = ProcedureLoop(world.robot, world.camera, *oracle_detectors(world), kin=world.kin)
    loop.set_rcm()
    pose = world.kin.tip_pose(world.robot.q_true)
    start, goal = pose.translation.copy(), pose.translation + 150e-6 * pose.rotation[:, 2]
    loop._plan_to(goal, 6.0, world.clock.now())
    path = [start]
    for _ in range(7 * 30):  # 7 s of 30 Hz re-plans, 250 Hz control
        for _ in range(8):
            loop.control_tick()
            world.step(1 / 240)
        loop._plan_to(None, 0.0, world.clock.now())
        path.append(world.kin.tip_pose(world.robot.q_true).translation.copy())
    path = np.array(path)
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) * 30
    assert speed.max() < 2.5 * 0.025e-3  # a smooth 6 s profile peaks at ~1.9x its mean
    assert np.linalg.norm(path[-1] - goal) < 5e-6
    off_line = np.linalg.norm(np.cross(path - start, goal - start), axis=1) / np.linalg.norm(goal - start)
    assert off_line.max() < 10e-6


@pytest.mark.slow
def test_the_tip_detector_is_told_the_needle_is_in_the_tissue_from_the_contact_to_the_hold():
    """The shipped detector tracks with its tissue network there (rvc.perception.tip_detector)."""
    in_tissue_at = {}

    class Told(OracleTipDetector):
        def detect(self, frame, exclude=(), in_tissue=False):
            in_tissue_at[frame.t] = in_tissue
            return super().detect(frame, exclude, in_tissue)

    def detectors(world):
        return Told(world, noise_px=0.3, seed=world.scenario.seed), OracleContactDetector(world), \
            OraclePunctureDetector(world)

    (t,) = run_eye(load_scenario(), eye=0, per_eye=1, mpc_from=1, detectors=detectors)
    assert t["outcome"] == "hold", t["message"]
    tel = t["telemetry"]  # each record: the phase after its frame's step; the detector saw the one before
    told = [in_tissue_at[r["t"]] for r in tel[1:]]
    assert told == [before["phase"] in ("contact", "insert", "puncture", "hold") for before in tel[:-1]]
    assert any(told) and not all(told)


def test_the_tip_is_detected_at_the_overlay_rate_before_start_and_in_the_withdrawal_and_on_every_frame_between(
        monkeypatch):
    from rvc.perception.retina_motion import RetinaMotion
    from rvc.procedure.loop import ProcedureLoop
    from rvc.procedure.navigation import Phase
    from rvc.sim.world import SimWorld

    world = SimWorld(load_scenario())
    tip, contact, puncture = oracle_detectors(world)
    seen, retina = [], []
    detect = tip.detect
    tip.detect = lambda frame, exclude=(), in_tissue=False: (seen.append(frame.t), detect(frame, exclude, in_tissue))[1]
    transform = RetinaMotion.transform
    monkeypatch.setattr(RetinaMotion, "transform", lambda self, image: (retina.append(1), transform(self, image))[1])
    loop = ProcedureLoop(world.robot, world.camera, tip, contact, puncture, kin=world.kin, overlay_detect_period_s=0.1)
    frames = []
    loop.run(world.step, world.clock.now, lambda lp: (frames.append(lp.records[-1]["t"]), False)[1], 1.0)
    assert loop.state.phase is Phase.IDLE and len(frames) >= 28
    assert 9 <= len(seen) <= 11  # 10 Hz of the 30 Hz frames
    assert np.all(np.diff(seen) >= 0.1 - 1e-9)
    loop.set_goal((320.0, 240.0))
    loop.set_rcm()
    loop.request("start")
    n0, frames[:] = len(seen), []
    loop.run(world.step, world.clock.now, lambda lp: (frames.append(lp.records[-1]["t"]), False)[1], 0.5)
    assert loop.state.phase is Phase.ALIGN and len(seen) - n0 == len(frames)  # the Start frame on: every frame
    assert len(retina) == len(frames) - 1  # the goal re-registered on every frame after the Start frame
    loop.request("stop")
    loop.run(world.step, world.clock.now, lambda lp: lp.state.phase is Phase.ABORTED, 0.5)
    loop.request("retract")  # the withdrawal waits on the robot: the tip only feeds the overlay
    n0, r0 = len(seen), len(retina)
    withdrawal = []
    loop.run(world.step, world.clock.now, lambda lp: (withdrawal.append(lp.records[-1]["phase"]), lp.state.phase is Phase.IDLE)[1], 6.0)
    assert loop.state.phase is Phase.IDLE and withdrawal.count("retract") >= 60  # 0.5 mm at 0.15 mm/s
    assert len(seen) - n0 <= withdrawal.count("retract") / 3 + 2 and np.all(np.diff(seen[n0 + 1:]) >= 0.1 - 1e-9)
    assert len(retina) == r0 + 1  # only on the request's own frame, still stopped
    with pytest.raises(ValueError, match="overlay_detect_period_s"):
        ProcedureLoop(world.robot, world.camera, tip, contact, puncture, kin=world.kin, overlay_detect_period_s=-1.0)


@pytest.mark.slow
def test_the_console_protocol_starts_from_the_bench_and_clicks_each_site_after_the_last_retraction():
    from rvc.trials.campaign import BENCH_TIP_HEIGHT_M

    seen = {}

    def watch(world, lp):
        if "start" not in seen:  # the first frame of the first trial: where the bench left the needle
            tip = world.tip_pose.translation
            seen["start"] = tip[2] - world.eye.surface_z(tip[:2])

    trials = run_eye(load_scenario(), eye=0, per_eye=2, mpc_from=0, detectors=oracle_detectors, protocol="console",
                     on_frame=watch)
    assert seen["start"] == pytest.approx(BENCH_TIP_HEIGHT_M, abs=10e-6)
    assert [t["protocol"] for t in trials] == ["console", "console"] and all(t["mpc"] for t in trials)
    for t in trials:
        assert t["outcome"] == "hold" and t["in_lumen"] and t["success"], t["message"]
    with pytest.raises(ValueError, match="unknown protocol 'bench'"):
        run_eye(load_scenario(), eye=0, per_eye=1, mpc_from=0, detectors=oracle_detectors, protocol="bench")


def test_a_fresh_plan_whose_warm_start_stalls_is_solved_again_from_the_cold_guess():
    import dataclasses

    from rvc.control.rcm_trajectory import RcmTrajectoryOptimizer
    from rvc.procedure.loop import ProcedureLoop
    from rvc.sim.world import SimWorld

    class Stalls(RcmTrajectoryOptimizer):
        """Every warm-started solve stops short of convergence (and, with ``cold_too``, every solve)."""

        def __init__(self, cold_too: bool):
            super().__init__()
            self.cold_too, self.calls = cold_too, []

        def solve(self, *args, warm_start: bool = True, **kw):
            self.calls.append(warm_start)
            plan = super().solve(*args, warm_start=warm_start, **kw)
            return dataclasses.replace(plan, success=False, status="1") if warm_start or self.cold_too else plan

    world = SimWorld(load_scenario())
    pose = world.kin.tip_pose(world.robot.q_true)
    goal = pose.translation + 65e-6 * pose.rotation[:, 2]
    for cold_too in (False, True):
        opt = Stalls(cold_too)
        loop = ProcedureLoop(world.robot, world.camera, *oracle_detectors(world), kin=world.kin, optimizer=opt)
        loop.set_rcm()
        if cold_too:
            with pytest.raises(RuntimeError, match="did not converge"):
                loop._plan_to(goal, 2.6, world.clock.now())
            assert loop.plan is None
        else:
            loop._plan_to(goal, 2.6, world.clock.now())
            assert loop.plan.success and np.allclose(loop.plan.p[-1], goal, atol=1e-7)
        assert opt.calls == [True, False]


def test_a_realignment_during_the_lowering_restarts_the_tip_slide_cue(monkeypatch):
    """Frames from before a re-alignment would read its correction of the drift as the tip's slide."""
    import dataclasses

    from rvc.procedure import loop as loop_module
    from rvc.procedure.navigation import Command, Phase
    from rvc.procedure.loop import ProcedureLoop
    from rvc.sim.world import SimWorld
    from rvc.types import TipEstimate

    world = SimWorld(load_scenario())
    loop = ProcedureLoop(world.robot, world.camera, *oracle_detectors(world), kin=world.kin)
    for k in range(3):
        loop.slide_detector.update(TipEstimate(300.0, 200.0, 0.9, 0.0), [0, 0, -k * 1e-5], np.eye(2), k * 1e-5)
    assert len(loop.slide_detector._frames) == 3

    def step(state, obs, params, event="drift"):
        return dataclasses.replace(state, phase=Phase.ALIGN, event=event), Command(restart_slide=event == "realigned")

    monkeypatch.setattr(loop_module.nav, "step", step)
    world.step(0.05)
    loop.frame_cycle()
    assert len(loop.slide_detector._frames) == 3  # another event keeps them
    monkeypatch.setattr(loop_module.nav, "step", lambda s, o, p: step(s, o, p, "realigned"))
    world.step(0.05)
    loop.frame_cycle()
    assert len(loop.slide_detector._frames) == 0


@pytest.mark.slow
def test_a_first_alignment_that_drags_the_tip_on_the_retina_lifts_it_off_and_holds_in_the_lumen(monkeypatch):
    """Eye 2's first site with MPC (the paper protocol's trial 12): the retina rises toward the goal, and
    servoed at constant height the tip caught on it and was dragged in stick-slip until the insertion cut
    into the retina (session 32); since the mechanics let a tip dragged onto a vein tent it (session 38),
    the drag itself pushes the tip into the vein unseen before the alignment ends.  With the grazing
    watch the tip is lifted off and the site holds."""
    (t,) = run_eye(load_scenario(), eye=2, per_eye=1, mpc_from=0, detectors=oracle_detectors)
    events = [e for _, e, _ in t["events"]]
    assert "graze" in events and events.index("graze") < events.index("aligned")
    assert t["outcome"] == "hold" and t["in_lumen"] and not t["damage"] and not t["double_puncture"], t["message"]
    monkeypatch.setattr(GrazeWatch, "update", lambda self, *a: False)
    (blind,) = run_eye(load_scenario(), eye=2, per_eye=1, mpc_from=0, detectors=oracle_detectors)
    t0, aligned = blind["truth"][0]["t"], next(t for t, e, _ in blind["events"] if e == "aligned")
    inserted = next(t for t, e, _ in blind["events"] if e == "insert")
    assert next(g["t"] for g in blind["truth"] if g["phase"] != "free") - t0 < aligned  # dragged on the tissue
    assert blind["damage"] or next(g["t"] for g in blind["truth"] if g["phase"] == "lumen") - t0 < inserted
