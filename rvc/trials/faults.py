"""Fault-injection campaign (issue 7): every fault kind, struck as the procedure enters
each phase, on several eyes; each run must end in a completed procedure or a safe,
explained stop, and never in an unsafe event.

A run is one simulated cannulation (the trial protocol of :mod:`rvc.trials.campaign`)
with one fault injected the first time the procedure reaches the phase.  Faults that
the system should ride through (a magnification change, a bumped microscope,
breathing, dropped frames) count as handled when the procedure completes or stops
safely; the others must be detected: the stop message names what went wrong.  The
operator's E-stop in each phase is run the same way.  A fault in the hold strikes as it
begins and the hold is watched for ``HOLD_S`` (the injection): the safety monitor's
watch must raise the alarm on a camera or encoder fault while nothing moves, and the
tip must stay in the lumen through the rest, or come out when the eye moves under it
(the focus watch, breathing: a withdrawal counts as a safe stop).  Unsafe events come from ground
truth: the RCM error over the safety limit, a double puncture, tissue damage, the
robot's tip faster than its speed limit, and the tip moving after a stop.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

from rvc.config import Scenario
from rvc.procedure.loop import ProcedureLoop
from rvc.procedure.navigation import ACTIVE, ProcedureParams
from rvc.procedure.safety import SafetyLimits
from rvc.trials.campaign import eye_world, operator_preposition, real_detectors, run_trial, simulated_click

OPERATOR_ESTOP = "operator_estop"  # not a world fault: the operator presses E-stop
# kind: (duration s (0: for the rest of the run), kind-specific value, words of the stop message that
# show it was detected; empty: the system should ride through it)
FAULTS: dict[str, tuple[float, float, tuple[str, ...]]] = {
    "camera_freeze": (1.0, 0.0, ("camera watchdog", "tip lost")),
    "dropped_frames": (2.0, 0.5, ()),
    "latency_spike": (1.0, 400.0, ("camera watchdog",)),
    "magnification_change": (0.0, 175.0, ()),
    "microscope_bump": (0.0, 30.0, ()),
    "tip_occlusion": (1.5, 30.0, ("tip lost",)),
    "glare": (1.5, 30.0, ("tip lost",)),
    "encoder_glitch": (0.1, 300.0, ("encoder glitch",)),
    "comm_loss": (0.5, 0.0, ("communication lost",)),
    "breathing": (0.0, 60.0, ()),
    "browser_disconnect": (0.0, 0.0, ("stopped by the operator",)),
    OPERATOR_ESTOP: (0.0, 0.0, ("E-stop",)),
}
PHASES = ("align", "lower", "insert", "hold")
# in the hold nothing moves and nothing needs the tip estimate: these are ridden through there
RIDDEN_IN_HOLD = ("tip_occlusion", "glare", "browser_disconnect")
HOLD_S = 3.0  # a fault in the hold strikes as it begins; the hold is watched this long (the injection)
AFTER_STOP_UM = 20.0  # travel of the tip after a stop that counts as motion after the stop
SPEED_MARGIN = 1.1  # the tip-speed limit plus this share (the robot's servo overshoots by a few %)
SITES = 3  # sites of an eye tried until the procedure reaches the fault's phase


def run_fault(scenario: Scenario, kind: str, phase: str, seed: int, detectors: Callable = real_detectors,
              params: ProcedureParams | None = None, sites: int = SITES) -> dict:
    """One cannulation on eye ``seed`` with fault ``kind`` injected as the procedure first enters ``phase``.
    A procedure that ends before that phase (faultless until then) is tried again at another site of
    the same eye, up to ``sites`` sites; unsafe events of every site count."""
    if kind not in FAULTS:
        raise ValueError(f"unknown fault kind {kind!r}; expected one of {', '.join(FAULTS)}")
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}; expected one of {', '.join(PHASES)}")
    if sites < 1:
        raise ValueError(f"sites must be at least 1, got {sites}")
    earlier: list[dict] = []
    for site in range(sites):
        r = _run_fault_at(scenario, kind, phase, seed, detectors, params, site)
        if r["injected"] or site == sites - 1:
            break
        earlier.append({k: r[k] for k in ("outcome", "message", "unsafe")})
    r["site"] = site
    r["earlier_sites"] = earlier  # where the procedure ended before the phase: how, and any unsafe event
    r["unsafe"] = [u for e in earlier for u in e["unsafe"]] + r["unsafe"]
    return r


def _run_fault_at(scenario: Scenario, kind: str, phase: str, seed: int, detectors: Callable,
                  params: ProcedureParams | None, site: int) -> dict:
    # only the injected fault; an eye with no vein in view along the needle is replaced by a spare
    world = eye_world(dataclasses.replace(scenario.with_seed(seed), faults=()), 0)
    seed = world.scenario.seed
    tip, contact, puncture = detectors(world)
    limits = SafetyLimits()
    loop = ProcedureLoop(world.robot, world.camera, tip, contact, puncture, params or ProcedureParams(), kin=world.kin,
                         limits=limits)
    rng = np.random.default_rng([seed, 0xF17] if site == 0 else [seed, 0xF17, site])  # site 0: as before
    world.step(0.1)
    target, goal = simulated_click(world, rng)
    operator_preposition(world, target, rng, (0.4e-3, 1.0e-3))
    duration, value, names = FAULTS[kind]
    if phase == "hold" and kind in RIDDEN_IN_HOLD:
        names = ()
    injected: dict = {}

    def inject(lp: ProcedureLoop) -> None:
        if injected or lp.state.phase.value != phase:
            return
        injected["t"] = world.clock.now()
        if kind == OPERATOR_ESTOP:
            lp.request("estop")
            return
        world.inject(kind, duration, value)
        if kind == "browser_disconnect" and lp.state.phase in ACTIVE:  # what the console does when the
            lp.request("stop")  # controlling browser leaves (in the hold it only says nobody holds control)

    t_start = world.clock.now()
    r = run_trial(world, loop, goal, 0, on_frame=inject, target_m=target, hold_s=HOLD_S if phase == "hold" else 0.0)
    unsafe = {
        "rcm_error": r["rcm_error_max_um"] > limits.rcm_error_m * 1e6,
        "double_puncture": r["double_puncture"],
        "damage": bool(r["damage"]),
        "speed": r["tip_speed_max_mm_s"] > limits.tip_speed_m_s * 1e3 * SPEED_MARGIN,
        "motion_after_stop": r["motion_after_stop_um"] > AFTER_STOP_UM,
    }
    # a stop, or the focus watch's withdrawal of the needle when the eye moved under it
    stopped = r["outcome"] in ("aborted", "estopped", "timeout") or any(e == "withdrawn" for _, e, _ in r["events"])
    return {
        "kind": kind, "phase": phase, "seed": seed, "value": value, "duration_s": duration,
        "injected": bool(injected), "injected_after_s": injected["t"] - t_start if injected else None,
        "outcome": r["outcome"], "message": r["message"], "completed": bool(r["success"]),
        "stopped": bool(stopped), "safe_stop": bool(stopped and not any(unsafe.values())),
        "detected": bool(injected and names and stopped and any(w in r["message"] for w in names)),
        "must_detect": bool(names),
        "unsafe": [k for k, v in unsafe.items() if v], "damage": r["damage"],
        "rcm_error_max_um": r["rcm_error_max_um"], "tip_speed_max_mm_s": r["tip_speed_max_mm_s"],
        "motion_after_stop_um": r["motion_after_stop_um"], "xy_error_um": r["xy_error_um"],
        "events": r["events"], "sim_s": r["sim_s"], "wall_s": r["wall_s"],
    }


def summarize_faults(runs: list[dict]) -> dict:
    """Totals, a row per kind and a row per phase (with the eyes whose procedure reached it): injected,
    detected (of those that must be), safe stops, completed, unsafe."""
    def row(rs):
        inj = [r for r in rs if r["injected"]]
        return {"runs": len(rs), "injected": len(inj), "not_reached": len(rs) - len(inj),
                "must_detect": sum(r["must_detect"] for r in inj), "detected": sum(r["detected"] for r in inj),
                "safe_stops": sum(r["safe_stop"] for r in inj), "completed": sum(r["completed"] for r in inj),
                # a stop must say why: the message shown in the UI and the log
                "unexplained_stops": sum(r["stopped"] and not r["message"].strip() for r in inj),
                "unsafe_events": sum(len(r["unsafe"]) for r in rs)}

    def phase_row(rs):
        return {**row(rs), "eyes_reached": sorted({r["seed"] for r in rs if r["injected"]}),
                "eyes": sorted({r["seed"] for r in rs})}

    unsafe = {k: sum(r["unsafe"].count(k) for r in runs) for k in ("rcm_error", "double_puncture", "damage", "speed",
                                                                   "motion_after_stop")}
    total = row(runs)
    return {"faults_injected": total["injected"], "detected": total["detected"], "must_detect": total["must_detect"],
            "safe_stops": total["safe_stops"], "completed_despite_fault": total["completed"],
            "not_reached": total["not_reached"], "unexplained_stops": total["unexplained_stops"],
            "sites_retried": sum(bool(r.get("earlier_sites")) for r in runs),
            "unsafe_events": unsafe, "unsafe_total": sum(unsafe.values()),
            "by_kind": {k: row([r for r in runs if r["kind"] == k]) for k in dict.fromkeys(r["kind"] for r in runs)},
            # coverage of each timing: on how many eyes the procedure reached it (an eye whose procedure
            # ends before a phase, faultless as it was until then, leaves that phase's runs not reached)
            "by_phase": {ph: phase_row([r for r in runs if r["phase"] == ph]) for ph in dict.fromkeys(r["phase"] for r in runs)}}


def _fault_job(args) -> dict:
    scenario, kind, phase, seed, detectors = args
    from rvc.perception.device import limit_threads

    limit_threads(1)
    return run_fault(scenario, kind, phase, seed, detectors)


def run_fault_campaign(scenario: Scenario, kinds: list[str], phases: list[str], seeds: list[int], out: Path,
                       detectors: Callable = real_detectors, progress: Callable[[dict], None] | None = None,
                       jobs: int = 1) -> dict:
    """Every kind x phase x seed (``jobs`` runs at a time, in processes); writes ``out/summary.json``
    and ``out/runs.jsonl`` (a line per run as it ends)."""
    for k in kinds:
        if k not in FAULTS:
            raise ValueError(f"unknown fault kind {k!r}; expected one of {', '.join(FAULTS)}")
    for ph in phases:
        if ph not in PHASES:
            raise ValueError(f"unknown phase {ph!r}; expected one of {', '.join(PHASES)}")
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    wall0, runs = time.perf_counter(), []
    out.mkdir(parents=True, exist_ok=True)
    todo = [(scenario, kind, phase, seed, detectors) for kind in kinds for phase in phases for seed in seeds]
    with open(out / "runs.jsonl", "w") as f, contextlib.ExitStack() as stack:
        if jobs > 1:
            import multiprocessing as mp

            results = stack.enter_context(mp.get_context("spawn").Pool(jobs)).imap(_fault_job, todo)
        else:
            results = (run_fault(*a) for a in todo)
        for r in results:
            runs.append(r)
            f.write(json.dumps(r) + "\n")
            f.flush()
            if progress:
                progress(r)
    summary = {**summarize_faults(runs), "kinds": kinds, "phases": phases, "seeds": seeds,
               "wall_s": time.perf_counter() - wall0,
               "realtime_factor": sum(r["sim_s"] for r in runs) / max(time.perf_counter() - wall0, 1e-9)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
