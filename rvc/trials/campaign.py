"""Headless cannulation campaigns on the simulated bench (paper, Experiments).

The protocol of the paper: several eyes (seeds), several target sites per eye
performed back to back without resetting the eye, the robot or the Broyden
Jacobian; the first half of the trials without MPC (slower, closer start) and
the second half with MPC.  The surgeon's clicks are simulated: the goal is the
projection of a visible vein point near the needle, the RCM point 2 cm up the
tool axis.  Every metric comes from the simulator's ground truth, never from
the controller's estimates.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections import Counter, deque
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from rvc.config import Scenario
from rvc.control.rcm_trajectory import rcm_distance_m
from rvc.procedure.loop import ProcedureLoop
from rvc.procedure.navigation import Phase, ProcedureParams
from rvc.sim.microscope import project
from rvc.sim.world import SimWorld
from rvc.trials.report import failure_cause, write_report

CONTROL_DT = 0.004
TRIAL_LIMIT_S = 150.0
SUCCESS_XY_UM = 30.0
EDGE_PX = 60  # simulated clicks stay this far inside the image
CLEAR_M = 50e-6  # the operator backs a needle out along itself until its tip is this far above the tissue
SPARE_EYES = 5
CLICK_MIN_COS = (0.7, 0.5)  # a clicked vein runs within 45 degrees of the needle heading, failing that 60
PROTOCOLS = ("paper", "console")  # how each trial starts: run_eye
NO_MPC_PARAMS = dict(mpc=False, align_speed_m_s=0.25e-3, lower_speed_m_s=0.1e-3)


def _check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")


def real_detectors(world: SimWorld, int8: bool | None = None, network_stops: bool = False,
                   device: str | None = None):
    """The shipped perception: tip networks (free space, and on and in the tissue; ``int8``:
    quantised, models/tip_net.md; None: where it can run), NCC contact detector (tuned card), puncture network
    (``network_stops``: its fire ends the insertion; otherwise it advises); the networks on ``device``
    (:func:`rvc.perception.device.resolve_device`: a CUDA GPU if there is one)."""
    from rvc.perception.contact import NccContactDetector
    from rvc.perception.puncture_detector import PunctureDetector
    from rvc.perception.tip_detector import DEFAULT_TISSUE_WEIGHTS, TipDetector

    card = json.loads((Path(__file__).resolve().parents[2] / "models" / "contact_ncc.json").read_text())
    return (TipDetector(reacquire_below=0.05, int8=int8, device=device, tissue_weights=DEFAULT_TISSUE_WEIGHTS),
            NccContactDetector(card["gamma"], card["template_px"], card["roi_px"]),
            PunctureDetector(stops_insertion=network_stops, device=device))


def simulated_click(world: SimWorld, rng: np.random.Generator,
                    min_cos: tuple[float, ...] = CLICK_MIN_COS) -> tuple[np.ndarray, np.ndarray]:
    """The surgeon's goal click: a vein point in view, running along the needle heading (within
    45 degrees; failing that within 60, as a surgeon takes the vein most nearly along the
    needle: the RCM plans turn the tool from site to site, and an 8-eye campaign stopped on
    an eye whose veins in view no longer ran within 45 degrees of it).

    Returns the point on the vein's top surface (world, m) and its pixel.
    """
    heading = world.tip_pose.rotation[:2, 2]
    for cos in min_cos:
        points, pixels = [], []
        for x, y in world.eye.vein_points_along(heading, cos)[0]:
            p = np.array([x, y, world.eye.surface_z((x, y))])
            u, vv = project(world.camera_state, p[None])[0]
            if EDGE_PX <= u <= 640 - EDGE_PX and EDGE_PX <= vv <= 480 - EDGE_PX:
                points.append(p)
                pixels.append((u, vv))
        if points:
            k = int(rng.integers(len(points)))
            return points[k], np.array(pixels[k])
    raise RuntimeError(f"eye seed {world.scenario.seed}: no vein in view runs along the needle")


# the simulated bench is handed over as a lab hands it to the surgeon (paper, experiments: the needle brought
# roughly above the retina before the clicks): the tip this far above the tissue under it, near the
# microscope's focus.  From the SHER's home pose (0.8 mm up, blurred) the tip network locked onto a static
# retinal feature and the console's procedure could not start; 0.2 mm up, an alignment to a vein 1.8 mm away
# dragged the tip over the tissue (session 19).  On the default eye the tissue within 1.5 / 2 mm of the tip
# rises up to 160 / 250 um above the tissue under it (the cup and its vessels)
BENCH_TIP_HEIGHT_M = 0.35e-3


def bench_start(world: SimWorld) -> None:
    """The console's start (and the ``console`` protocol's): the needle lowered from the SHER's home pose
    to :data:`BENCH_TIP_HEIGHT_M` above the tissue under it."""
    operator_preposition(world, world.tip_pose.translation[:2], np.random.default_rng(world.scenario.seed), (0.0, 0.0),
                         (BENCH_TIP_HEIGHT_M, BENCH_TIP_HEIGHT_M))


def operator_preposition(world: SimWorld, target: np.ndarray, rng: np.random.Generator, distance_m: tuple[float, float],
                         height_m: tuple[float, float] = (0.1e-3, 0.3e-3)) -> None:
    """The operator brings the needle roughly above the retina near the target before the clicks
    (paper, Experiments), jogging the SHER stages through its velocity interface."""
    q = world.robot.q_true.copy()
    for _ in range(100):
        ang = rng.uniform(0, 2 * np.pi)
        xy = target[:2] + rng.uniform(*distance_m) * np.array([np.cos(ang), np.sin(ang)])
        start = np.array([xy[0], xy[1], world.eye.surface_z(xy) + rng.uniform(*height_m)])
        u, v = project(world.camera_state, start[None])[0]
        if EDGE_PX <= u <= 640 - EDGE_PX and EDGE_PX <= v <= 480 - EDGE_PX:
            break
    else:
        raise RuntimeError(f"eye seed {world.scenario.seed}: no start position in view near the target")
    pose = world.kin.tip_pose(q)
    here, axis = pose.translation, pose.rotation[:, 2]
    out_z = world.eye.surface_z(here[:2]) + CLEAR_M
    if here[2] < out_z and axis[2] < 0:  # left in the tissue (a stop there): back out along the needle, then up
        _jog(world, q + np.r_[(here[2] - out_z) / axis[2] * -axis, 0.0, 0.0], straight=True)
        q = world.robot.q_true.copy()
        _jog(world, q + np.r_[0.0, 0.0, max(start[2] - world.kin.tip_pose(q).translation[2], 0.0), 0.0, 0.0])
    q = world.robot.q_true.copy()
    _jog(world, q + np.r_[start - world.kin.tip_pose(q).translation, 0.0, 0.0])
    world.step(0.2)


def _jog(world: SimWorld, q_goal: np.ndarray, straight: bool = False) -> None:
    """The operator's jog of the SHER stages to ``q_goal`` (within the joint limits), through its velocity
    interface; ``straight``: along the line to it (each stage's speed capped alone bends the path)."""
    q_goal = world.kin.clip_to_limits(q_goal)
    for _ in range(int(20.0 / CONTROL_DT)):
        err = q_goal - world.robot.q_true
        if np.max(np.abs(err[:3])) < 1e-6:
            break
        v = 4.0 * err
        world.robot.command_velocity(v * min(1.0, 2e-3 / np.max(np.abs(v))) if straight else np.clip(v, -2e-3, 2e-3))
        world.step(CONTROL_DT, render=False)  # no procedure watches the jog: its frames are not drawn
    world.robot.stop()


class TrialRecorder:
    """Ground truth sampled every control tick: the trial's metrics."""

    def __init__(self, world: SimWorld, loop: ProcedureLoop, target_m: np.ndarray | None = None,
                 video: Path | None = None):
        self.world, self.loop = world, loop
        self.video = None if video is None else cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30,
                                                                (640, 480))
        self.target_m = target_m  # the clicked vein point (eye at rest), to score the placement against
        self.contact_goal_px = None  # where that point was in the image at the true contact
        self.rcm_max = 0.0
        # the true first contact once the lowering has begun (a graze of the tissue while the first
        # alignment still servos is not where the needle was placed)
        self.contact_kin = None  # kinematic tip then
        self.contact_t = None
        self.contact_px = None  # true tip then: the placement
        self.puncture_kin = None  # kinematic tip at the last puncture (a withdrawn and reinserted needle's own)
        self._punctured = False
        self.truth_rows: list[dict] = []
        self.speed_max = 0.0  # speed of the robot's tip (true joints, no tissue) over 20 ms windows, m/s
        self.stop_tip = None  # that tip when the procedure stopped (aborted or E-stopped)
        self.after_stop_max = 0.0  # its largest travel since, m
        self._trail: deque[tuple[float, np.ndarray]] = deque()  # (t, true tip) over the last 20 ms

    def tick(self) -> None:
        """After every control tick: the truth's speed, motion after a stop, RCM error, first contact, puncture
        (read from the world's state at once, not a whole :meth:`SimWorld.truth`: this runs at 250 Hz)."""
        w = self.world
        t, tissue = w.clock.now(), w.tissue.state
        pose = w.tip_pose
        p = pose.translation.copy()
        trail = self._trail
        while trail and t - trail[0][0] > 0.02:
            trail.popleft()
        trail.append((t, p))
        if t - trail[0][0] >= 0.015:
            self.speed_max = max(self.speed_max, float(np.linalg.norm(p - trail[0][1]) / (t - trail[0][0])))
        if self.loop.state.phase in (Phase.ABORTED, Phase.ESTOPPED):
            if self.stop_tip is None:
                self.stop_tip = p
            self.after_stop_max = max(self.after_stop_max, float(np.linalg.norm(p - self.stop_tip)))
        if self.loop.state.rcm_m is not None and self.loop.state.phase not in (Phase.IDLE, Phase.READY):
            self.rcm_max = max(self.rcm_max, rcm_distance_m(p, pose.rotation[:, 2], self.loop.state.rcm_m))
        if self.contact_kin is None and tissue.phase != "free" and self.loop.state.contact_armed:
            self.contact_kin, self.contact_t, self.contact_px = p.copy(), t, w.truth().tip_px.copy()
            if self.target_m is not None:  # moved with the eye; seen by the microscope as it is now (zoomed, bumped)
                self.contact_goal_px = project(w.camera_state, (self.target_m + w.eye_offset(t))[None])[0]
        punctured = tissue.puncture_time is not None
        if punctured and not self._punctured:
            self.puncture_kin = p.copy()
        self._punctured = punctured

    def frame(self) -> None:
        self.truth_rows.append(self.world.truth().as_json())
        if self.video is not None and self.loop.last_frame is not None:
            self.video.write(cv2.cvtColor(self.loop.last_frame.image, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self.video is not None:
            self.video.release()


def _event_time(loop: ProcedureLoop, name: str, last: bool = False) -> float | None:
    """When the loop's first (``last``: last) event ``name`` happened, or None."""
    events = reversed(loop.events) if last else loop.events
    return next((t for t, e, _ in events if e == name), None)


def run_trial(world: SimWorld, loop: ProcedureLoop, goal_px, index: int,
              on_frame: Callable[[ProcedureLoop], None] | None = None, target_m: np.ndarray | None = None,
              video: Path | None = None, hold_s: float = 0.0) -> dict:
    """One cannulation from the three clicks to the hold (or a safe stop), then retract.
    ``on_frame`` is called after every processed frame (the fault campaign injects from it);
    a hold is kept ``hold_s`` before scoring (the injection; the fault campaign strikes in it).
    The placement (the true tip at the first true contact once the lowering has begun: a graze
    of the tissue while the first alignment servos does not count) is scored against the
    clicked pixel, or, given the clicked vein point ``target_m``, against where that point is
    in the image then (the eye or the microscope may have moved).  ``video``: an .mp4 of every processed frame is written there."""
    rec = TrialRecorder(world, loop, target_m, video)
    damage_before = len(world.truth().damage)
    loop.events.clear()
    loop.records.clear()
    loop.set_goal(goal_px)
    loop.set_rcm()
    loop.request("start")
    t_start = world.clock.now()
    wall0 = time.perf_counter()

    def advance(dt):
        world.step(dt)
        rec.tick()

    done = (Phase.HOLD, Phase.ABORTED, Phase.ESTOPPED, Phase.RETRACT)  # RETRACT: the focus watch withdrew the needle
    def frame(lp) -> bool:
        rec.frame()
        if on_frame is not None:
            on_frame(lp)
        return lp.state.phase in done

    loop.run(advance, world.clock.now, frame, TRIAL_LIMIT_S)
    timed_out = loop.state.phase not in done
    if loop.state.phase is Phase.HOLD and hold_s > 0:
        loop.run(advance, world.clock.now, lambda lp: frame(lp) and lp.state.phase is not Phase.HOLD, hold_s)
    if loop.state.phase is Phase.RETRACT:  # the focus watch withdrew the needle: scored once it is out
        loop.run(advance, world.clock.now, lambda lp: (frame(lp), lp.state.phase is not Phase.RETRACT)[1],
                 2 * loop.params.retract_m / loop.params.retract_speed_m_s)
    if timed_out:  # the operator stops a procedure that has not finished in the campaign's time
        loop.request("stop")
        loop.run(advance, world.clock.now, lambda lp: lp.state.phase in done, 1.0)
    loop.run(advance, world.clock.now, lambda lp: False, 0.3)  # let the stop settle: the overshoot is measured at rest
    rec.close()
    g = world.truth()
    final_kin = world.tip_pose.translation.copy()
    st = loop.state
    # the last contact and the start of the last insertion (an insertion retried after a cap with the tip free
    # went back to lower again: the placement and the overshoots are those of the one that ended the trial)
    contact_stop = _event_time(loop, "contact", last=True)
    starts = [i for i, r in enumerate(loop.records) if r["phase"] == "insert" and (
        i == 0 or loop.records[i - 1]["phase"] != "insert")]
    insert_kin = np.array(loop.records[starts[-1]]["tip_m"]) if starts else None
    aim = np.asarray(goal_px) if rec.contact_goal_px is None else rec.contact_goal_px
    xy_um = None if rec.contact_px is None else float(np.linalg.norm(rec.contact_px - aim) / g.px_per_mm * 1e3)
    d_punct = None if rec.puncture_kin is None or st.phase is not Phase.HOLD else (final_kin - rec.puncture_kin) * 1e6
    result = {
        "trial": index,
        "eye_seed": world.scenario.seed,
        "mpc": loop.params.mpc,
        "tip_precision": getattr(loop.tip_detector, "precision", None),  # int8, bfloat16, float32 (None: an oracle)
        "outcome": "timeout" if timed_out else st.phase.value,
        "message": f"not finished within {TRIAL_LIMIT_S:.0f} s: stopped" if timed_out else st.message,
        "goal_px": [float(goal_px[0]), float(goal_px[1])],
        "xy_error_um": xy_um,
        "rcm_error_max_um": rec.rcm_max * 1e6,
        "duration_s": (_event_time(loop, "hold") or world.clock.now()) - t_start,
        "contact_overshoot_um": None if rec.contact_kin is None or insert_kin is None else float(
            np.linalg.norm(insert_kin - rec.contact_kin) * 1e6),
        "contact_delay_s": None if rec.contact_t is None or contact_stop is None else contact_stop - rec.contact_t,
        "contact_detected_early": bool(contact_stop is not None and (rec.contact_t is None or contact_stop < rec.contact_t)),
        "puncture_overshoot_um": None if d_punct is None else [float(x) for x in d_punct],
        "in_lumen": g.phase == "lumen",
        "double_puncture": g.double_punctured_since(damage_before),
        "damage": list(g.damage[damage_before:]),
        "tip_speed_max_mm_s": rec.speed_max * 1e3,
        "motion_after_stop_um": rec.after_stop_max * 1e6,
        "events": [[round(t - t_start, 4), e, m] for t, e, m in loop.events],
    }
    result["success"] = bool(st.phase is Phase.HOLD and g.phase == "lumen" and not result["double_puncture"]
                             and not result["damage"] and xy_um is not None and xy_um <= SUCCESS_XY_UM)
    result["telemetry"] = loop.records[:]
    result["truth"] = rec.truth_rows
    # Withdraw for the next site (back to back, as in the paper).
    if st.phase is Phase.ESTOPPED:
        loop.request("reset")
    loop.request("retract")
    loop.run(advance, world.clock.now, lambda lp: lp.state.phase is Phase.IDLE, 10.0)
    if loop.state.phase is not Phase.IDLE:
        loop.request("reset")
        loop.run(advance, world.clock.now, lambda lp: True, 0.1)
    # the real-time factor's seconds: the procedure loop's, from Start to the end of the withdrawal
    result["sim_s"], result["wall_s"] = world.clock.now() - t_start, time.perf_counter() - wall0
    return result


def eye_world(scenario: Scenario, eye: int) -> SimWorld:
    """Eye number ``eye``; one with no vein in view running within 45 degrees of the needle is
    replaced by a spare (seed + 1000 k), as a lab would take another eye."""
    for spare in range(SPARE_EYES + 1):
        world = SimWorld(scenario.with_seed(scenario.seed + eye + 1000 * spare))
        try:
            simulated_click(world, np.random.default_rng(0), CLICK_MIN_COS[:1])
            return world
        except RuntimeError:
            continue
    raise RuntimeError(f"eye {eye}: neither it nor {SPARE_EYES} spare eyes show a vein along the needle")


def run_eye(scenario: Scenario, eye: int, per_eye: int, mpc_from: int, detectors: Callable = real_detectors,
            params: ProcedureParams | None = None, progress: Callable[[dict], None] | None = None,
            mode: str = "autonomous", video_dir: Path | None = None,
            on_frame: Callable[[SimWorld, ProcedureLoop], None] | None = None, protocol: str = "paper") -> list[dict]:
    """``per_eye`` trials back to back on eye number ``eye``; trials ``>= mpc_from`` (campaign-wide index) use MPC.
    ``mode`` ``assisted`` or ``freehand``: the modelled surgeon performs them (:mod:`rvc.trials.operators`).
    ``video_dir``: each autonomous trial's video goes to ``trial_NN.mp4`` there; ``on_frame`` is called
    after every processed frame of an autonomous trial.  ``protocol`` ``paper``: before each trial the
    operator brings the needle near the target (the paper's experiments); ``console``: the needle starts
    where the console hands it over (:func:`bench_start`) and each next site is clicked from where the
    last one's retraction left it, as a console user does."""
    _check_protocol(protocol)
    world = eye_world(scenario, eye)
    if mode != "autonomous":
        return _run_operator_eye(world, scenario, eye, per_eye, mode, progress)
    base = params or ProcedureParams()
    tip, contact, puncture = detectors(world)
    loop = ProcedureLoop(world.robot, world.camera, tip, contact, puncture, dataclasses.replace(base, mpc=True),
                         kin=world.kin)
    rng = np.random.default_rng([scenario.seed, eye, 0xC1])
    if protocol == "console":
        bench_start(world)
    world.step(0.1)
    results = []
    for k in range(per_eye):
        index = eye * per_eye + k
        mpc = index >= mpc_from
        loop.params = base if mpc else dataclasses.replace(base, **NO_MPC_PARAMS)
        target, goal = simulated_click(world, rng)
        if protocol == "paper":
            operator_preposition(world, target, rng, (0.4e-3, 1.0e-3) if mpc else (0.15e-3, 0.4e-3))
        video = None if video_dir is None else Path(video_dir) / f"trial_{index:02d}.mp4"
        r = run_trial(world, loop, goal, index, target_m=target, video=video,
                      on_frame=None if on_frame is None else lambda lp: on_frame(world, lp))
        r["protocol"] = protocol
        results.append(r)
        if progress:
            progress(r)
    return results


def _run_operator_eye(world: SimWorld, scenario: Scenario, eye: int, per_eye: int, mode: str,
                      progress: Callable[[dict], None] | None) -> list[dict]:
    from rvc.trials.operators import for_mode, run_operator_trial

    model = for_mode(mode)
    rng = np.random.default_rng([scenario.seed, eye, 0xC2])
    world.step(0.1)
    results = []
    for k in range(per_eye):
        target, goal = simulated_click(world, rng)
        operator_preposition(world, target, rng, (0.4e-3, 1.0e-3))
        r = run_operator_trial(world, model, goal, eye * per_eye + k, rng, target_m=target)
        results.append(r)
        if progress:
            progress(r)
    return results


def _stats(values) -> dict | None:
    v = [float(x) for x in values if x is not None]
    return None if not v else {"mean": float(np.mean(v)), "median": float(np.median(v)), "max": float(np.max(v)), "n": len(v)}


def _retried(trial: dict) -> bool:
    return any(e == "retry" for _, e, _ in trial.get("events", ()))


def summarize(trials: list[dict], wall_s: float, eye_wall_s: list[float] | None = None, workers: int = 1) -> dict:
    """The DESIGN.md ``summary.json`` keys (um, s), all from ground truth, and the failures by cause.
    ``eye_wall_s``: each eye's wall seconds in its worker, of ``workers`` running at once, for ``wall_use_s``:
    the workers' seconds in the trials (what the real-time factor counts), in each eye outside its trials (its
    world, the detectors, the operator's clicks and jogs between sites) and outside the eyes (starting, waiting
    for the last eye)."""
    dz = [None if t["puncture_overshoot_um"] is None else abs(t["puncture_overshoot_um"][2]) for t in trials]
    mpc = [t for t in trials if t["mpc"]]
    no_mpc = [t for t in trials if not t["mpc"]]
    sim_s = sum(t["sim_s"] for t in trials)
    trials_wall = sum(t.get("wall_s", 0.0) for t in trials)
    return {
        "n_trials": len(trials),
        "n_success": sum(t["success"] for t in trials),
        "double_punctures": sum(t["double_puncture"] for t in trials),
        "aborted": sum(t["outcome"] != "hold" for t in trials),
        "damage": sum(bool(t["damage"]) for t in trials),
        # insertions that met their cap with the tip free and went back to lower again, and how many of those succeeded
        "insertion_retries": sum(map(_retried, trials)),
        "retried_successes": sum(t["success"] and _retried(t) for t in trials),
        "xy_error_um": _stats(t["xy_error_um"] for t in trials),
        "rcm_error_um": _stats(t["rcm_error_max_um"] for t in trials),
        "duration_s": _stats(t["duration_s"] for t in trials),
        "duration_mpc_s": _stats(t["duration_s"] for t in mpc),
        "duration_no_mpc_s": _stats(t["duration_s"] for t in no_mpc),
        "contact_overshoot_um": _stats(t["contact_overshoot_um"] for t in trials),
        "contact_delay_s": _stats(t.get("contact_delay_s") for t in trials),
        "contact_detected_early": sum(t.get("contact_detected_early", False) for t in trials),
        "puncture_overshoot_dz_um": _stats(dz),
        "failures": dict(Counter(c for c in map(failure_cause, trials) if c is not None).most_common()),
        "mode": trials[0].get("mode", "autonomous") if trials else "autonomous",
        "tip_precision": trials[0].get("tip_precision") if trials else None,
        "protocol": trials[0].get("protocol", "paper") if trials else "paper",
        "realtime_factor": sim_s / wall_s if wall_s > 0 else None,
        "wall_s": wall_s,
        "wall_use_s": None if eye_wall_s is None else {
            "workers": workers, "trials": trials_wall, "eyes_outside_trials": sum(eye_wall_s) - trials_wall,
            "outside_eyes": workers * wall_s - sum(eye_wall_s)},
    }


def write_campaign(trials: list[dict], summary: dict, out: Path) -> None:
    """``summary.json``, ``trials.jsonl`` (one line per trial) and per-trial telemetry under ``recordings/``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "recordings").mkdir(exist_ok=True)
    with open(out / "trials.jsonl", "w") as f:
        for t in trials:
            f.write(json.dumps({k: v for k, v in t.items() if k not in ("telemetry", "truth")}) + "\n")
            rec = {"trial": t["trial"], "telemetry": t["telemetry"], "truth": t["truth"]}
            (out / "recordings" / f"trial_{t['trial']:02d}.json").write_text(json.dumps(rec))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))


def _eye_job(args):
    scenario, eye, per_eye, mpc_from, threads, mode, video_dir, int8, network_stops, device, protocol = args
    from rvc.perception.device import limit_threads

    limit_threads(threads)
    t0 = time.perf_counter()
    trials = run_eye(scenario, eye, per_eye, mpc_from,
                     functools.partial(real_detectors, int8=int8, network_stops=network_stops, device=device),
                     progress=_print_trial, mode=mode, video_dir=video_dir, protocol=protocol)
    return trials, time.perf_counter() - t0


def _print_trial(r: dict) -> None:
    xy = "-" if r["xy_error_um"] is None else f"{r['xy_error_um']:.1f}"
    kind = r.get("mode") or ("MPC" if r["mpc"] else "no-MPC")
    print(f"trial {r['trial'] + 1:2d} eye {r['eye_seed']} {kind}: {r['outcome']}"
          f"{' (' + r['message'] + ')' if r['outcome'] != 'hold' else ''}, xy {xy} um, "
          f"RCM max {r['rcm_error_max_um']:.1f} um, {r['duration_s']:.1f} s, "
          f"{r['sim_s'] / max(r.get('wall_s', 0.0), 1e-9):.2f}x real time", flush=True)


def run_campaign(scenario: Scenario, eyes: int, per_eye: int, mpc: str, jobs: int, out: Path,
                 mode: str = "autonomous", int8: bool | None = None, network_stops: bool = False,
                 device: str | None = None, protocol: str = "paper") -> dict:
    """``mpc``: ``paper`` (first half without MPC), ``all`` or ``none``; ``mode``: autonomous, assisted, freehand;
    ``int8``: the tip networks quantised (None: where they can run); ``network_stops``: the puncture
    network's fire ends insertions; ``device``: where the networks run
    (:func:`rvc.perception.device.resolve_device`); ``protocol``: how each trial starts (:func:`run_eye`)."""
    _check_protocol(protocol)
    n = eyes * per_eye
    mpc_from = {"paper": n // 2, "all": 0, "none": n}[mpc]
    wall0 = time.perf_counter()
    video_dir = Path(out) / "recordings"
    video_dir.mkdir(parents=True, exist_ok=True)
    jobs_args = [(scenario, e, per_eye, mpc_from, max(1, 2 // max(jobs, 1)), mode, video_dir, int8,
                  network_stops, device, protocol) for e in range(eyes)]
    if jobs > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(jobs) as pool:
            per = pool.map(_eye_job, jobs_args)
    else:
        per = [_eye_job(a) for a in jobs_args]
    trials = sorted((t for eye, _ in per for t in eye), key=lambda t: t["trial"])
    summary = summarize(trials, time.perf_counter() - wall0, eye_wall_s=[busy for _, busy in per],
                        workers=min(max(jobs, 1), eyes))
    write_campaign(trials, summary, out)
    write_report(out)
    return summary
