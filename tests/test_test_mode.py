"""The console's test mode (issue 5 part 7): manual robot-assisted jogs through the safety monitor, and
a new eye swapped in outside a procedure (oracle perception: the loop, not the networks)."""

from __future__ import annotations

import numpy as np
import pytest

from rvc.config import ScenarioError, load_scenario, shipped_scenarios
from rvc.control.rcm_trajectory import rcm_error_m
from rvc.procedure.loop import ProcedureLoop
from rvc.procedure.navigation import Phase, rcm_from_tip
from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector
from rvc.sim.world import SimWorld
from rvc.trials.campaign import simulated_click


def _bench(seed: int = 1):
    world = SimWorld(load_scenario().with_seed(seed))
    loop = ProcedureLoop(world.robot, world.camera, OracleTipDetector(world), OracleContactDetector(world),
                         OraclePunctureDetector(world), kin=world.kin)
    world.step(0.1)
    return world, loop


def _run(world, loop, seconds: float, until=lambda lp: False):
    loop.run(world.step, world.clock.now, until, seconds)


def test_a_jog_moves_the_tip_one_step_about_the_virtual_rcm_and_then_rests():
    world, loop = _bench()
    _run(world, loop, 0.2)
    pose0 = world.kin.tip_pose(world.robot.q_true)
    rcm = rcm_from_tip(pose0.translation, pose0.rotation[:, 2], loop.params)
    loop.jog([100e-6, 0.0, 0.0], 0.25e-3)
    _run(world, loop, 2.0, until=lambda lp: lp.plan is None)
    pose = world.kin.tip_pose(world.robot.q_true)
    assert loop.plan is None and loop.state.phase is Phase.IDLE  # done: the jog's plan is dropped, nothing moves
    assert pose.translation - pose0.translation == pytest.approx([100e-6, 0.0, 0.0], abs=5e-6)
    assert rcm_error_m(pose.translation, pose.rotation, rcm) < 5e-6  # the tool pivoted about the RCM point
    # along the needle: in by 50 um
    axis = pose.rotation[:, 2]
    loop.jog([0.0, 0.0, 50e-6], 0.25e-3, tool_frame=True)
    _run(world, loop, 2.0, until=lambda lp: lp.plan is None)
    moved = world.kin.tip_pose(world.robot.q_true).translation - pose.translation
    assert moved == pytest.approx(50e-6 * axis, abs=5e-6)


def test_stop_ends_a_jog_and_an_estop_refuses_the_next():
    world, loop = _bench()
    _run(world, loop, 0.2)
    loop.jog([0.0, 0.0, 1e-3], 0.5e-3)  # 1 mm up: 2 s
    _run(world, loop, 0.5)
    loop.request("stop")
    _run(world, loop, 0.1, until=lambda lp: lp.plan is None)
    assert loop.plan is None and not np.any(world.robot.last_sent)
    q = world.robot.q_true.copy()
    _run(world, loop, 0.5)
    assert world.robot.q_true == pytest.approx(q, abs=1e-6)  # stopped short, and stays
    loop.request("estop")
    with pytest.raises(ValueError, match="E-stopped: reset first"):
        loop.jog([0.0, 0.0, 50e-6], 0.25e-3)


def test_a_bad_jog_or_one_during_a_procedure_is_refused_and_nothing_moves():
    world, loop = _bench()
    _run(world, loop, 0.2)
    for delta, speed, what in (([0.0, 0.0], 1e-4, "3 finite"), ([np.nan, 0, 0], 1e-4, "3 finite"),
                               ([2e-3, 0, 0], 1e-4, "at most 1.0 mm"), ([0, 0, 0], 1e-4, "3 finite"),
                               ([1e-4, 0, 0], 1.0, "jog speed"), ([1e-4, 0, 0], -1e-4, "jog speed")):
        with pytest.raises(ValueError, match=what):
            loop.jog(delta, speed)
    assert loop.plan is None
    _, goal = simulated_click(world, np.random.default_rng(0))
    loop.set_goal(goal)
    loop.set_rcm()
    loop.request("start")
    _run(world, loop, 0.2, until=lambda lp: lp.state.phase is Phase.ALIGN)
    with pytest.raises(ValueError, match="outside a procedure .now align"):
        loop.jog([1e-4, 0, 0], 1e-4)


@pytest.mark.slow
def test_the_console_controller_swaps_in_a_new_eye_only_outside_a_procedure():
    from app.controller import Controller

    ctrl = Controller(load_scenario(), detectors=lambda w: (OracleTipDetector(w), OracleContactDetector(w),
                                                            OraclePunctureDetector(w)))
    ctrl.start()
    try:
        ctrl.new_eye(load_scenario("tilted").with_seed(77), "tilted, seed 77")
        assert ctrl.world.scenario.seed == 77 and ctrl.world.scenario.microscope.tilt_deg == 5.0
        s = ctrl.wait_snapshot(ctrl.snapshot().seq, 5.0)
        assert s.eye == "tilted, seed 77" and s.phase is Phase.IDLE
        ctrl.jog("Up", 50e-6, 0.5)
        with pytest.raises(ValueError, match="unknown jog direction"):
            ctrl.jog("sideways", 50e-6, 0.5)
        with pytest.raises(ValueError, match="jog gain"):
            ctrl.jog("Up", 50e-6, 2.0)
        _, goal = ctrl.call(lambda lp: simulated_click(ctrl.world, np.random.default_rng(1)))
        ctrl.set_goal(*goal)
        ctrl.set_rcm()
        ctrl.request("start")
        deadline = ctrl.snapshot().sim_t + 5.0
        while ctrl.snapshot().phase is not Phase.ALIGN and ctrl.snapshot().sim_t < deadline:
            ctrl.wait_snapshot(ctrl.snapshot().seq, 1.0)
        with pytest.raises(ValueError, match="only outside a procedure"):
            ctrl.new_eye(load_scenario().with_seed(5))
        assert ctrl.world.scenario.seed == 77  # nothing was changed
    finally:
        ctrl.close()


def test_shipped_scenarios_load_by_name_and_an_unknown_one_lists_them():
    assert shipped_scenarios()[0] == "default" and {"tilted", "small_veins", "breathing"} <= set(shipped_scenarios())
    assert load_scenario("breathing").motion.breathing_amplitude_um == 30.0
    with pytest.raises(ScenarioError, match="shipped scenarios: default"):
        load_scenario("no_such_scenario")
