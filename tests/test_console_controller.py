"""The console's controller thread driven without a browser (oracle perception: the loop, not the networks)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from app.controller import Controller
from rvc.config import load_scenario
from rvc.procedure.navigation import Phase
from rvc.procedure.recording import read_recording
from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector
from rvc.trials.campaign import simulated_click


def oracles(world):
    return OracleTipDetector(world), OracleContactDetector(world), OraclePunctureDetector(world)


def wait_for(ctrl: Controller, cond, timeout_s: float, what: str):
    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end:
        s = ctrl.wait_snapshot(ctrl.snapshot().seq, timeout=0.5)
        if cond(s):
            return s
    raise AssertionError(f"timed out waiting for {what}; phase {ctrl.snapshot().phase}, {ctrl.snapshot().message}")


@pytest.mark.slow
def test_controller_three_clicks_estop_and_reset(tmp_path):
    ctrl = Controller(load_scenario(None), detectors=oracles, record_dir=tmp_path)
    ctrl.start()
    try:
        s = wait_for(ctrl, lambda s: s.record is not None and s.seq > 3, 60, "frames")
        assert s.image.shape == (480, 640, 3) and s.rtf > 0 and s.phase is Phase.IDLE

        with pytest.raises(ValueError, match="outside"):
            ctrl.set_goal(700.0, 10.0)
        assert ctrl.snapshot().goal_px is None

        _, goal = ctrl.call(lambda lp: simulated_click(ctrl.world, np.random.default_rng(3)))
        ctrl.set_goal(*goal)
        assert ctrl.snapshot().goal_px == pytest.approx(tuple(goal))  # published with the click, not the next frame
        rcm = ctrl.set_rcm()
        assert ctrl.snapshot().rcm_m == pytest.approx(rcm) and ctrl.snapshot().phase is Phase.READY
        s = wait_for(ctrl, lambda s: s.phase is Phase.READY, 10, "ready")
        assert s.goal_px == pytest.approx(tuple(goal)) and s.rcm_m == pytest.approx(rcm)

        ctrl.request("start")
        wait_for(ctrl, lambda s: s.phase is Phase.ALIGN and s.plan_p is not None, 30, "the servo to move")
        with pytest.raises(ValueError, match="before Start"):
            ctrl.set_goal(320.0, 240.0)

        ctrl.estop()
        s = wait_for(ctrl, lambda s: s.phase is Phase.ESTOPPED, 10, "the E-stop")
        # the servo settles exponentially within its stopping distance (0.2 s of wall clock is not
        # always 0.2 s of the simulated robot on a loaded machine: wait for it to come to rest)...
        q0, deadline = ctrl.world.robot.q_true.copy(), time.monotonic() + 3.0
        while time.monotonic() < deadline:
            time.sleep(0.1)
            q1 = ctrl.world.robot.q_true.copy()
            if np.max(np.abs(q1 - q0)) < 1e-8:
                break
            q0 = q1
        time.sleep(0.3)  # ...then nothing moves by a tenth of the encoder resolution (1 um, 25 urad)
        assert ctrl.world.robot.q_true == pytest.approx(q0, abs=1e-7)
        assert s.elapsed_s is None and s.plan_p is None

        ctrl.request("reset")
        s = wait_for(ctrl, lambda s: s.phase is Phase.IDLE, 10, "the reset")
        assert s.goal_px is None and s.error is None
        # the procedure was recorded from Start to the reset, E-stop and all (issue 5 part 8)
        assert s.recording is not None and s.recording.endswith("(ended)")
        rec = read_recording(Path(s.recording.rsplit(" (", 1)[0]))
        assert rec.end is not None and [e[1] for e in rec.events][:1] == ["start"] and "estop" in [e[1] for e in rec.events]
        assert len(rec.rows) == len(rec.frames) == len(rec.truth) > 3 and rec.meta["seed"] == ctrl.world.scenario.seed
        assert rec.rows[0]["phase"] == "align" and rec.rows[-1]["phase"] == "idle"
    finally:
        ctrl.close()
    with pytest.raises(RuntimeError, match="not running"):
        ctrl.set_rcm()


@pytest.mark.slow
def test_estop_latency_is_measured_on_a_moving_robot():
    from app.controller import estop_latency

    r = estop_latency(load_scenario(None), samples=2, detectors=oracles)
    assert r["samples"] == 2 and 0 < r["median_ms"] <= r["max_ms"] < 1000.0  # the figure is printed by rvc bench
    with pytest.raises(ValueError, match="samples"):
        estop_latency(load_scenario(None), samples=0, detectors=oracles)
