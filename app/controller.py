"""The console's controller thread: owns the SimWorld and the ProcedureLoop and runs
them on the wall clock (DESIGN.md: the same loop as the headless campaign).

The world is stepped by the elapsed wall time in control ticks of ``CONTROL_DT``
(control_tick, world.step, frame_cycle).  When computing is slower than real
time the simulation lags (at most ``MAX_LAG_S`` is caught up at once) and the
real-time factor shows it.  Operator calls are queued and run in this thread
between ticks, so the UI never touches the loop while a tick runs and never
stalls it; only the E-stop acts at once, from the caller's thread.  Readers
take immutable :class:`Snapshot` objects.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from rvc.config import Scenario
from rvc.procedure.loop import JOG_SPEED_MAX_M_S, ProcedureLoop
from rvc.procedure.navigation import Phase, ProcedureParams
from rvc.procedure.recording import ProcedureRecorder, new_recording_folder
from rvc.sim.world import SimWorld
from rvc.trials.campaign import bench_start, real_detectors

CONTROL_DT = 0.004  # 250 Hz control ticks
MAX_LAG_S = 0.1  # sim time caught up per wake-up at most; beyond that the sim falls behind
CALL_TIMEOUT_S = 5.0
TRAIL_LEN = 3000
RTF_WINDOW_S = 2.0
PROCEDURE = (Phase.ALIGN, Phase.LOWER, Phase.CONTACT, Phase.INSERT, Phase.PUNCTURE, Phase.HOLD, Phase.RETRACT)
STOPPED = (Phase.ABORTED, Phase.ESTOPPED)
# manual jog (test mode): direction -> (unit step, in the needle's frame); X/Y/Z in the robot frame
JOG_DIRECTIONS = {"X-": ((-1, 0, 0), False), "X+": ((1, 0, 0), False), "Y-": ((0, -1, 0), False),
                  "Y+": ((0, 1, 0), False), "Up": ((0, 0, 1), False), "Down": ((0, 0, -1), False),
                  "Needle in": ((0, 0, 1), True), "Needle out": ((0, 0, -1), True)}
RECORD_AFTER_STOP_S = 5.0  # a stopped procedure's recording goes on this long, then ends (the stop stays)


@dataclass(frozen=True)
class Snapshot:
    """What the UI shows after one processed frame (all copies: safe to read from any thread)."""

    seq: int
    image: np.ndarray | None
    record: dict | None
    phase: Phase
    message: str
    goal_px: tuple[float, float] | None
    rcm_m: np.ndarray | None
    tool_axis: np.ndarray
    plan_p: np.ndarray | None
    q: np.ndarray  # true joints (3-D robot)
    needle: np.ndarray  # true needle centreline, tip first (m)
    trail: np.ndarray  # true tip positions since Start (m)
    sim_t: float
    elapsed_s: float | None  # since Start
    rtf: float  # real-time factor of the simulation
    rcm_max_um: float | None  # largest RCM error since Start
    jacobian_change: float | None  # relative change of the Broyden Jacobian at its last update
    truth_phase: str
    events: tuple = field(default_factory=tuple)  # (t, event, message), all so far
    error: str | None = None
    recording: str | None = None  # the folder the current (or last) procedure is recorded in, and its state
    eye: str = ""  # which simulated eye: scenario and seed


class SnapshotThread(ABC):
    """A thread that publishes immutable :class:`Snapshot` objects to the console's readers
    (the live :class:`Controller` and the replay of a recording)."""

    JOIN_S = 5.0

    def _init_thread(self, name: str, first: Snapshot) -> None:
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._snapshot = first
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    @abstractmethod
    def _run(self) -> None:
        """The thread's body: publish snapshots with :meth:`_set_snapshot` until ``_stop`` is set."""

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self.JOIN_S)

    def snapshot(self) -> Snapshot:
        return self._snapshot

    def wait_snapshot(self, after_seq: int, timeout: float) -> Snapshot:
        """The first snapshot newer than ``after_seq`` (or the current one after ``timeout``)."""
        with self._cond:
            self._cond.wait_for(lambda: self._snapshot.seq > after_seq or self._stop.is_set(), timeout)
            return self._snapshot

    def _set_snapshot(self, snap: Snapshot) -> None:
        with self._cond:
            self._snapshot = snap
            self._cond.notify_all()


class Controller(SnapshotThread):
    """The simulated bench and the procedure loop in one thread, driven by the wall clock.
    ``record_dir``: every procedure from Start is recorded in a new folder there
    (:mod:`rvc.procedure.recording`) until it is back in idle, or ``RECORD_AFTER_STOP_S`` after a stop."""

    def __init__(self, scenario: Scenario, detectors: Callable = real_detectors, params: ProcedureParams | None = None,
                 record_dir: Path | None = None):
        self._detectors, self._params = detectors, params
        self.world, self.loop = self._bench(scenario)
        self.eye_label = f"seed {scenario.seed}"
        self._calls: deque[tuple[Callable, Future]] = deque()
        self._trail: deque = deque(maxlen=TRAIL_LEN)
        self._rtf_hist: deque = deque()
        self._rcm_max: float | None = None
        self._last_J: np.ndarray | None = None
        self._last_updates = 0
        self._J_change: float | None = None
        self._error: str | None = None
        self.record_dir = None if record_dir is None else Path(record_dir)
        self._recorder: ProcedureRecorder | None = None
        self._recorded_events = 0  # loop events already written to the recording
        self._recording: str | None = None  # the current or last recording's folder, shown in the UI
        self._record_error: str | None = None  # why recording failed (disk full...): shown instead
        self._stopped_t: float | None = None
        lp = self.loop  # the NCC card's threshold, if it has one; False: the puncture network only advises
        self.gamma = getattr(lp.contact_detector, "gamma", lp.params.gamma)
        self.puncture_stops = lp.puncture_detector.stops_insertion
        self.min_tip_confidence = self.loop.params.min_tip_confidence
        self._seq = 0
        self._init_thread("rvc-controller", self._make_snapshot(None))

    def _bench(self, scenario: Scenario) -> tuple[SimWorld, ProcedureLoop]:
        world = SimWorld(scenario)
        bench_start(world)
        tip, contact, puncture = self._detectors(world)
        return world, ProcedureLoop(world.robot, world.camera, tip, contact, puncture, self._params, kin=world.kin)

    # ----------------------------------------------------------- thread API
    def close(self) -> None:
        """Stop the robot and the thread; end the recording."""
        self.loop.estop()
        super().close()
        self._end_recording("the console was closed")

    def call(self, fn: Callable[[ProcedureLoop], object]):
        """Run ``fn(loop)`` in the controller thread between ticks; its result or its exception."""
        if not self._thread.is_alive():
            raise RuntimeError("the controller is not running")
        fut: Future = Future()
        self._calls.append((fn, fut))
        try:
            return fut.result(timeout=CALL_TIMEOUT_S)
        except TimeoutError:
            if fut.cancel():  # not started: it never will be
                raise RuntimeError(f"the controller did not answer within {CALL_TIMEOUT_S:.0f} s (busy): "
                                   "nothing was changed, try again") from None
            return fut.result()

    # Operator actions (the three clicks and the stops).
    def set_goal(self, u: float, v: float) -> None:
        self._set_up(lambda lp: lp.set_goal((u, v)))

    def set_rcm(self) -> np.ndarray:
        return self._set_up(lambda lp: lp.set_rcm(None))

    def _set_up(self, fn: Callable[[ProcedureLoop], object]):
        """A set-up click (goal, RCM point) in the controller thread, published at once rather than
        with the next camera frame's snapshot: the click's readout then waits for no frame (issue 5:
        a click shown within 100 ms; the page's refresh right after the click read the old snapshot,
        and the goal appeared only with the next periodic refresh)."""
        def run(lp: ProcedureLoop):
            out = fn(lp)
            if self._snapshot.record is not None:
                self._publish(self._snapshot.record)
            return out
        return self.call(run)

    def request(self, name: str) -> None:
        self.call(lambda lp: lp.request(name))

    def estop(self) -> None:
        """Stops the robot at once, from the caller's thread (the loop's E-stop is thread-safe)."""
        self.loop.request("estop")

    # Test mode (issue 5 part 7): another eye, and manual jogs.
    def new_eye(self, scenario: Scenario, label: str | None = None) -> None:
        """A fresh simulated eye (``scenario``: a new seed, or another shipped scenario) in place of
        this one, only outside a procedure with the robot at rest.  It is built in the caller's thread
        (loading the networks takes a while) and swapped in between ticks; the robot starts at its
        bench pose over the new eye (:func:`rvc.trials.campaign.bench_start`) and the goal and RCM point are to be
        set again."""
        world, loop = self._bench(scenario)

        def swap(lp: ProcedureLoop) -> None:
            if lp.state.phase not in (Phase.IDLE, Phase.READY, *STOPPED) or lp.plan is not None:
                raise ValueError(f"a new eye only outside a procedure, with the robot at rest (now {lp.state.phase.value})")
            self._end_recording("the eye was changed")
            self.world, self.loop = world, loop
            self.eye_label = label or f"seed {scenario.seed}"
            self._trail.clear()
            self._rtf_hist.clear()
            self._rcm_max = self._last_J = self._J_change = self._error = None
            self._last_updates = 0

        self.call(swap)

    def jog(self, direction: str, step_m: float, gain: float) -> None:
        """One manual jog step of the tip, ``step_m`` toward ``direction`` (:data:`JOG_DIRECTIONS`) at
        ``gain`` of the loop's top jog speed (the paper's pedal gain), pivoting about the RCM point."""
        if direction not in JOG_DIRECTIONS:
            raise ValueError(f"unknown jog direction {direction!r}; expected one of {', '.join(JOG_DIRECTIONS)}")
        if not (np.isfinite(gain) and 0 < gain <= 1):
            raise ValueError(f"jog gain must be in (0, 1], got {gain!r}")
        unit, tool = JOG_DIRECTIONS[direction]
        self.call(lambda lp: lp.jog(step_m * np.asarray(unit, float), gain * JOG_SPEED_MAX_M_S, tool_frame=tool))

    # --------------------------------------------------------------- loop
    def _run(self) -> None:
        last = time.perf_counter()
        debt = 0.0
        while not self._stop.is_set():
            now = time.perf_counter()
            debt = min(debt + now - last, MAX_LAG_S)
            last = now
            if debt < CONTROL_DT:
                self._run_calls()
                time.sleep(CONTROL_DT - debt)
                continue
            while debt >= CONTROL_DT and not self._stop.is_set():
                self._tick()
                debt -= CONTROL_DT

    def _run_calls(self) -> None:
        while self._calls:
            fn, fut = self._calls.popleft()
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(self.loop))
            except Exception as e:  # handed back to the caller
                fut.set_exception(e)

    def _tick(self) -> None:
        self._run_calls()
        try:
            self.loop.control_tick()
            self.world.step(CONTROL_DT)
            record = self.loop.frame_cycle()
        except Exception as e:  # never leave the robot moving on an internal error
            self.loop.estop()
            self._error = f"{type(e).__name__}: {e}"
            record = None
        if self.record_dir is not None:
            self._record(record)
        if record is not None:
            self._publish(record)
        elif len(self.loop.events) != len(self._snapshot.events) and self._snapshot.record is not None:
            self._publish(self._snapshot.record)  # a stop between frames (camera watchdog): shown at once

    def _rtf(self) -> float:
        """Simulated over wall seconds across the last ``RTF_WINDOW_S`` of frames (1.0 until there are two)."""
        hist = self._rtf_hist
        hist.append((time.perf_counter(), self.world.clock.now()))
        while len(hist) > 2 and hist[-1][0] - hist[0][0] > RTF_WINDOW_S:
            hist.popleft()
        (w0, s0), (w1, s1) = hist[0], hist[-1]
        return (s1 - s0) / (w1 - w0) if w1 > w0 else 1.0

    def _publish(self, record: dict) -> None:
        st = self.loop.state
        if st.event == "start":
            self._trail.clear()
            self._rcm_max = None
        if st.phase in PROCEDURE:
            self._trail.append(self.world.truth().tip_m)
            if record["rcm_error_um"] is not None:
                self._rcm_max = max(self._rcm_max or 0.0, record["rcm_error_um"])
        J = np.asarray(record["jacobian"], float)
        if record["broyden_updates"] != self._last_updates and self._last_J is not None:
            self._J_change = float(np.linalg.norm(J - self._last_J) / np.linalg.norm(J))
        self._last_J, self._last_updates = J, record["broyden_updates"]
        self._set_snapshot(self._make_snapshot(record))

    def _record(self, record: dict | None) -> None:
        """Write to the procedure's recording: a new one at Start, each fresh frame (``record``), the
        loop's events as they happen (a stop between frames too); ended back in idle or
        ``RECORD_AFTER_STOP_S`` after a stop.  A disk error ends the recording, never the procedure."""
        st, lp = self.loop.state, self.loop
        try:
            if record is not None and st.event == "start":
                self._end_recording("a new procedure was started")
                sc = self.world.scenario
                folder = new_recording_folder(self.record_dir, f"seed{sc.seed}")
                self._recorder = ProcedureRecorder(folder, {"scenario": dataclasses.asdict(sc), "seed": sc.seed,
                                                            "goal_px": list(st.goal_px), "rcm_m": st.rcm_m.tolist()})
                self._recorded_events = next(i for i in range(len(lp.events) - 1, -1, -1) if lp.events[i][1] == "start")
                self._stopped_t = None
                self._recording, self._record_error = str(folder), None
            rec = self._recorder
            if rec is None:
                return
            if record is not None:
                rec.frame(record, lp.last_frame.image, self.world.truth().as_json())
            for t, e, m in lp.events[self._recorded_events:]:
                rec.event(t, e, m)
            self._recorded_events = len(lp.events)
            now = self.world.clock.now()
            if st.phase in STOPPED and self._stopped_t is None:
                self._stopped_t = now
            if st.phase in (Phase.IDLE, Phase.READY):
                self._end_recording(st.message)
            elif self._stopped_t is not None and now - self._stopped_t >= RECORD_AFTER_STOP_S:
                self._end_recording(st.message)
        except OSError as e:
            self._recorder = None
            self._record_error = f"recording failed: {e}"

    def _recording_status(self) -> str | None:
        if self._record_error is not None or self._recording is None:
            return self._record_error
        return f"{self._recording} ({'recording' if self._recorder else 'ended'})"

    def _end_recording(self, why: str) -> None:
        rec, self._recorder = self._recorder, None
        if rec is not None:
            try:
                rec.close(self.loop.state.phase.value, why)
            except OSError as e:
                self._record_error = f"recording failed: {e}"

    def _make_snapshot(self, record: dict | None) -> Snapshot:
        w, lp, st = self.world, self.loop, self.loop.state
        frame = w.camera.grab()
        plan = lp.plan
        pts, _ = w.needle_centerline()
        self._seq += 1
        return Snapshot(
            seq=self._seq,
            image=None if frame is None else frame.image,
            record=record,
            phase=st.phase,
            message=st.message,
            goal_px=st.goal_px,
            rcm_m=None if st.rcm_m is None else st.rcm_m.copy(),
            tool_axis=w.tip_pose.rotation[:, 2].copy(),
            plan_p=None if plan is None else plan.p.copy(),
            q=w.robot.q_true.copy(),
            needle=pts,
            trail=np.array(self._trail) if self._trail else np.zeros((0, 3)),
            sim_t=w.clock.now(),
            elapsed_s=None if st.started_t is None or st.phase not in PROCEDURE else w.clock.now() - st.started_t,
            rtf=self._rtf(),
            rcm_max_um=self._rcm_max,
            jacobian_change=self._J_change,
            truth_phase=w.truth().phase,
            events=tuple(lp.events),
            error=self._error,
            recording=self._recording_status(),
            eye=self.eye_label,
        )


def estop_latency(scenario: Scenario, samples: int = 10, detectors=real_detectors) -> dict:
    """Issue 7: how long the API's E-stop (what the browser's button, the keyboard shortcut and a
    lost controlling browser call) takes to zero the commanded velocity, measured on the console's
    own controller thread while a procedure moves the robot; ``samples`` procedures, each
    started, stopped while aligning and reset."""
    from rvc.trials.campaign import simulated_click

    if samples < 1:
        raise ValueError(f"samples must be at least 1, got {samples}")
    ctrl = Controller(scenario, detectors=detectors)
    ctrl.start()
    robot, ms = ctrl.world.robot, []

    def wait(cond, what: str) -> None:
        deadline = time.monotonic() + 60.0
        while not cond():
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} did not happen within 60 s ({ctrl.snapshot().message})")
            time.sleep(0.002)

    try:
        for k in range(samples):
            _, goal = ctrl.call(lambda lp: simulated_click(ctrl.world, np.random.default_rng(k)))
            ctrl.set_goal(*goal)
            ctrl.set_rcm()
            ctrl.request("start")
            wait(lambda: np.any(robot.last_sent), "the robot moving after Start")
            t0 = time.perf_counter()
            ctrl.estop()
            ms.append((time.perf_counter() - t0) * 1e3)
            if np.any(robot.last_sent):
                raise RuntimeError("the E-stop returned with a non-zero velocity command")
            wait(lambda: ctrl.snapshot().phase is Phase.ESTOPPED, "the E-stop state")
            ctrl.request("reset")
            wait(lambda: ctrl.snapshot().phase is Phase.IDLE, "the reset")
    finally:
        ctrl.close()
    return {"median_ms": float(np.median(ms)), "max_ms": float(np.max(ms)), "samples": len(ms),
            "control_cycle_ms": CONTROL_DT * 1e3}
