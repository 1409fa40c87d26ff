"""The procedure loop: detectors, navigation, RCM optimiser, tracker and robot
(paper, Fig. workflow; DESIGN.md: the same loop on the sim clock and the wall clock).

Two entry points are called by whoever owns the clock:

* :meth:`ProcedureLoop.frame_cycle` once per delivered camera frame: tip,
  contact and puncture detection, one step of the navigation state machine,
  and (re)planning of the RCM-constrained trajectory (every frame in MPC mode,
  once per waypoint otherwise);
* :meth:`ProcedureLoop.control_tick` at the control rate: encoders in, the
  trajectory tracker's joint velocities out.

The loop only sees the :class:`~rvc.interfaces.Robot` and
:class:`~rvc.interfaces.Microscope` protocols and the detectors; every frame
it appends a record (state, tip estimate, goal, Jacobian, NCC, puncture
probability, joints, RCM error from the kinematics) to :attr:`records`.
Operator requests arrive thread-safely through :meth:`request`; the E-stop
stops the robot at once, inside the caller's thread.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable

import numpy as np

from rvc.control.rcm_trajectory import RcmTrajectoryOptimizer, Trajectory, rcm_error_m, rcm_goal_rotation
from rvc.control.tracker import TrajectoryTracker
from rvc.control.visual_servo import needle_heading_px
from rvc.interfaces import ContactDetector, Microscope, PunctureDetector, Robot, TipDetector
from rvc.perception.decoy_watch import StaticDecoyWatch
from rvc.perception.focus_watch import FocusWatch
from rvc.perception.tip_cover import tip_cover
from rvc.perception.retina_motion import RetinaMotion, image_jump_px
from rvc.perception.tip_odometry import TipOdometry
from rvc.perception.tip_motion import CONTACT_WINDOW_M, GrazeWatch, TipRetreat, UnexplainedTipMotion
from rvc.procedure import navigation as nav
from rvc.procedure.safety import SafetyLimits, SafetyMonitor
from rvc.robot.kinematics import SherKinematics
from rvc.types import TipEstimate

DONE_TOL_M = 3e-6  # the waypoint is reached when the tip is this close and at rest
REST_SPEED_M_S = 30e-6
REST_WINDOW_S = 0.1  # rest and position judged over this much of the encoder history
MIN_MOVE_S = 0.15
MIN_RETINA_INLIERS = 12  # feature matches agreeing with the retina's motion below which it is not trusted
# the whole image moving this far at the tip from one frame to the next is the microscope (bumped, zoomed), not
# the eye: breathing moves it by 0.6 px a frame at most (60 um at 0.25 Hz, 175 px/mm)
CAMERA_JUMP_PX = 4.0
IN_TISSUE = (nav.Phase.CONTACT, nav.Phase.INSERT, nav.Phase.PUNCTURE, nav.Phase.HOLD)  # the tip detector's in_tissue
# where the tip estimate feeds only the overlay (the navigation waits on the robot, not the image): before Start
# and through the withdrawal, a quarter of a campaign's simulated time
OVERLAY_ONLY = (nav.Phase.IDLE, nav.Phase.READY, nav.Phase.RETRACT)
# the tip network there at 10 Hz: at every frame an idle console with the shipped networks used 1.57 CPU cores of
# this 2-core machine, at 10 Hz 1.00 (session 19)
OVERLAY_DETECT_PERIOD_S = 0.1
JOG_MAX_M = 1e-3  # one manual jog step at most
JOG_SPEED_MAX_M_S = 0.5e-3  # the alignment's speed


class ProcedureLoop:
    def __init__(self, robot: Robot, camera: Microscope, tip: TipDetector, contact: ContactDetector,
                 puncture: PunctureDetector, params: nav.ProcedureParams | None = None,
                 kin: SherKinematics | None = None, optimizer: RcmTrajectoryOptimizer | None = None,
                 image_size: tuple[int, int] = (640, 480), limits: SafetyLimits | None = None,
                 overlay_detect_period_s: float = OVERLAY_DETECT_PERIOD_S):
        """``overlay_detect_period_s``: where the tip estimate only feeds the overlay (:data:`OVERLAY_ONLY`:
        idle, ready, the withdrawal) the tip is detected at most this often and the last estimate shown in
        between, and the retina's motion is not tracked (the tip network is most of a frame's computing);
        0 detects on every frame.  A frame that carries an operator request, and every frame from Start
        to the hold, is always detected."""
        if not (np.isfinite(overlay_detect_period_s) and overlay_detect_period_s >= 0):
            raise ValueError(f"overlay_detect_period_s must be finite and >= 0, got {overlay_detect_period_s!r}")
        self.robot, self.camera = robot, camera
        self.tip_detector, self.contact_detector, self.puncture_detector = tip, contact, puncture
        self.params = params or nav.ProcedureParams()
        self.slide_detector = UnexplainedTipMotion(self.params.contact_slide_px, window_m=CONTACT_WINDOW_M,
                                                   across_px=self.params.contact_slide_across_px)
        self.retreat_detector = TipRetreat(self.params.puncture_retreat_px)
        self.decoy_watch = StaticDecoyWatch()
        self.graze_watch = GrazeWatch()
        self.tip_odometry = TipOdometry()  # the tip dead-reckoned beside a look-alike by the goal
        self.focus_watch = FocusWatch()  # the needle in the tissue: against the insertion's first frames
        self.approach_watch = FocusWatch()  # approaching it (lowering to contact): against the lowering's first frames
        self.kin = kin or SherKinematics()
        self.optimizer = optimizer or RcmTrajectoryOptimizer(n_traj=self.params.n_traj)
        self.tracker = TrajectoryTracker(self.kin)
        self.safety = SafetyMonitor(self.kin, limits)
        self.image_size = image_size
        self.state = nav.NavState()
        self.plan: Trajectory | None = None
        self.plan_started: float = 0.0
        self.records: list[dict] = []
        self.events: list[tuple[float, str, str]] = []  # (t, event, message)
        self._lock = threading.RLock()
        self._requests: deque[str] = deque()
        self._estopped = False
        self._history: deque = deque(maxlen=400)  # encoder readings for interpolation at frame times
        self._tip_history: deque = deque(maxlen=400)  # (t, kinematic tip position) of each reading, for _at_rest
        self._at_contact: deque = deque(maxlen=8)  # (tip px, kinematic tip) of the contact pause: the retreat cue's start
        self._last_frame_t: float | None = None
        self.last_frame = None  # the newest processed camera frame (recordings)
        self._qd_sent = np.zeros(5)
        self._last_tip = None
        self.overlay_detect_period_s = float(overlay_detect_period_s)
        self._overlay_tip: TipEstimate | None = None  # the last detection in an overlay-only phase
        self._ncc = None
        self._slide = None
        self._retreat = None
        self._puncture = None
        self._cover: str | None = None  # what hides the tip on the latest frame (tip_cover.py)
        self._focus = None
        self._solve_ms: float | None = None
        self._retina: RetinaMotion | None = None  # reference: the frame at Start
        self._goal_shift = (0.0, 0.0)
        self._retina_M: np.ndarray | None = None  # the last trusted retina transform (2 x 3)
        self._image_jump: float | None = None  # px at the tip between the last two trusted transforms
        self._read()

    # ------------------------------------------------------------ operator API
    def set_goal(self, goal_px) -> None:
        """Click 1: the goal pixel (ValueError if outside the image or not allowed now)."""
        u, v = (float(c) for c in goal_px)
        w, h = self.image_size
        if not (0 <= u < w and 0 <= v < h):
            raise ValueError(f"goal pixel ({u:.1f}, {v:.1f}) is outside the {w}x{h} image")
        with self._lock:
            self.state = nav.set_goal(self.state, (u, v))

    def set_rcm(self, rcm_m=None) -> np.ndarray:
        """Click 2: the RCM point; ``None`` puts it ``rcm_distance_m`` up the tool axis from the tip."""
        with self._lock:
            if rcm_m is None:
                pose = self.kin.tip_pose(self._read().q)
                rcm_m = nav.rcm_from_tip(pose.translation, pose.rotation[:, 2], self.params)
            self.state = nav.set_rcm(self.state, rcm_m)
            return self.state.rcm_m.copy()

    def request(self, name: str) -> None:
        """Queue an operator request (start, stop, retract, reset) for the next frame; E-stop acts now."""
        if name not in nav.REQUESTS:
            raise ValueError(f"unknown request {name!r}; expected one of {', '.join(nav.REQUESTS)}")
        if name == "estop":
            self.estop()
        with self._lock:
            self._requests.append(name)

    def jog(self, delta_m, speed_m_s: float, tool_frame: bool = False) -> None:
        """Manual robot-assisted motion (issue 5 part 7: the operator drives the SHER, as with the
        paper's pedal): the tip moves by ``delta_m`` (m; robot frame, or with ``tool_frame`` the
        needle's, z along the needle) at ``speed_m_s``, the tool
        pivoting about the RCM point (the one set, or the default ``rcm_distance_m`` up the axis),
        planned by the RCM optimiser and tracked through the safety monitor like any move.  Only
        outside a procedure and not E-stopped; Stop or E-stop ends it, and a new jog replaces it."""
        d = np.asarray(delta_m, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or not 0 < np.linalg.norm(d) <= JOG_MAX_M:
            raise ValueError(f"a jog is 3 finite coordinates of at most {JOG_MAX_M * 1e3:.1f} mm, got {delta_m!r}")
        if not (np.isfinite(speed_m_s) and 0 < speed_m_s <= JOG_SPEED_MAX_M_S):
            raise ValueError(f"jog speed must be in (0, {JOG_SPEED_MAX_M_S * 1e3:.1f}] mm/s, got {speed_m_s!r} m/s")
        with self._lock:
            st = self.state
            if self._estopped or st.phase not in (nav.Phase.IDLE, nav.Phase.READY):
                raise ValueError(f"jogging is only possible outside a procedure (now {st.phase.value}"
                                 f"{', E-stopped: reset first' if self._estopped else ''})")
            js = self._history[-1]
            pose = self.kin.tip_pose(js.q)
            rcm = st.rcm_m if st.rcm_m is not None else nav.rcm_from_tip(pose.translation, pose.rotation[:, 2],
                                                                          self.params)
            waypoint = pose.translation + (pose.rotation @ d if tool_frame else d)
            plan = self.optimizer.solve(pose.translation, pose.rotation, self.kin.body_jacobian(js.q) @ self._qd_sent,
                                        waypoint, rcm_goal_rotation(self.kin, js.q, waypoint, rcm), rcm,
                                        max(float(np.linalg.norm(d)) / speed_m_s, MIN_MOVE_S))
            if not plan.success:
                raise RuntimeError(f"the jog could not be planned about the RCM point ({plan.status}): nothing moved")
            self.plan, self.plan_started = plan, js.t

    def estop(self) -> None:
        """Zero commanded velocity at once and latch until a reset."""
        self._estopped = True
        self.robot.stop()
        self._qd_sent = np.zeros(5)
        with self._lock:
            self.plan = None

    # ------------------------------------------------------------------ cycles
    def _read(self):
        js = self.robot.read_state()
        if not self._history or js.t > self._history[-1].t:
            self._history.append(js)
            self._tip_history.append((js.t, self.kin.tip_pose(js.q).translation))
        return js

    def _q_at(self, t: float) -> np.ndarray:
        """Encoder joints interpolated at time ``t`` (the frame's capture time)."""
        hist = self._history
        if t <= hist[0].t:
            return hist[0].q.copy()
        for a, b in zip(reversed(list(hist)[:-1]), reversed(hist)):
            if a.t <= t:
                if b.t - a.t > 0.05:  # a gap in the readings: no interpolation across it
                    return (a if t - a.t < b.t - t else b).q.copy()
                w = 0.0 if b.t == a.t else min((t - a.t) / (b.t - a.t), 1.0)
                return a.q + w * (b.q - a.q)
        return hist[-1].q.copy()

    def _at_rest(self) -> tuple[np.ndarray, float]:
        """Mean tip position and its least-squares speed over the last ``REST_WINDOW_S`` of encoder
        readings.  At rest the PID dithers by an encoder count (1 um, ~0.5 um of tip per roll count):
        differencing two readings 20 ms apart read that as 50 um/s, and no-MPC alignments sat
        still for seconds waiting for a rest they had reached (out/trials_s20: 7-17 s per trial)."""
        now = self._tip_history[-1][0]
        recent = []
        for t, p in reversed(self._tip_history):
            if now - t > REST_WINDOW_S:
                break
            recent.append((t, p))
        P = np.array([p for _, p in recent])
        if len(recent) < 3:
            return P[0], 0.0
        t = np.array([t for t, _ in recent])
        dt = t - t.mean()
        v = dt @ (P - P.mean(axis=0)) / float(dt @ dt)
        return P.mean(axis=0), float(np.linalg.norm(v))

    def control_tick(self) -> np.ndarray:
        """Encoders in, tracker joint velocities out (zero without a plan or after an E-stop)."""
        js = self._read()
        with self._lock:
            plan = self.plan
        if self._estopped or plan is None:
            qd = np.zeros(5)
            if np.any(self._qd_sent):
                self.robot.stop()
            self._qd_sent = qd
            # at rest with the needle in the eye (the hold, or a procedure waiting on frames between
            # moves): a camera or the encoders failing still stops the procedure, saying so
            phase = self.state.phase
            if not self._estopped and (phase is nav.Phase.HOLD or phase in nav.ACTIVE) and (
                    why := self.safety.watch(js.t, js.q, self._last_frame_t)) is not None:
                self._safety_stop(js.t, f"{why} during the hold" if phase is nav.Phase.HOLD else f"{why} (at rest)")
            return qd
        qd, _ = self.tracker.joint_velocities(js.q, plan)
        st = self.state
        verdict = self.safety.check(js.t, js.q, qd, plan=plan, rcm_m=st.rcm_m, last_frame_t=self._last_frame_t,
                                    contact_xyz=st.contact_xyz, lower_start_z=st.lower_start_z)
        if verdict.stop is not None:
            self._safety_stop(js.t, verdict.stop)
            return self._qd_sent
        self._qd_sent = np.asarray(self.robot.command_velocity(verdict.qd), dtype=float)
        return self._qd_sent

    def _safety_stop(self, t: float, why: str) -> None:
        """The safety monitor's stop: no motion, and the procedure aborted with the reason."""
        with self._lock:
            self._stop_motion()
            if self.state.phase not in (nav.Phase.ABORTED, nav.Phase.ESTOPPED):
                self.state, _ = nav.abort(self.state, t, why)
                self.events.append((t, "aborted", why))

    def _motion_done(self) -> bool:
        position, speed = self._at_rest()
        if speed > REST_SPEED_M_S:
            return False
        return self.plan is None or bool(np.linalg.norm(position - self.plan.p[-1]) < DONE_TOL_M)

    def _plan_to(self, waypoint: np.ndarray | None, duration_s: float, t_now: float) -> None:
        """Plan from the measured state to ``waypoint`` (paper eq. opt_ctrl); ``None`` re-plans
        toward the current plan's goal over its remaining time (MPC)."""
        js = self._history[-1]
        pose = self.kin.tip_pose(js.q)
        t0 = time.perf_counter()
        if waypoint is None:
            # from the measured pose with the twist the plan scheduled for now: starting from the commanded
            # twist fed the tracker's look-ahead back into every re-plan, and a slow move (the insertion)
            # sped up until it ran away at the tip-speed limit
            elapsed = t_now - self.plan_started
            plan = self.optimizer.replan(pose.translation, pose.rotation, self.plan.twist_at(elapsed), elapsed_s=elapsed)
        else:
            V0 = self.kin.body_jacobian(js.q) @ self._qd_sent
            R_goal = rcm_goal_rotation(self.kin, js.q, waypoint, self.state.rcm_m)
            args = (pose.translation, pose.rotation, V0, waypoint, R_goal, self.state.rcm_m, max(duration_s, MIN_MOVE_S))
            plan = self.optimizer.solve(*args)
            if not plan.success:
                # warm-started from the last plan to the same goal, the interior-point solver can stall: an
                # insertion paused and resumed re-solved its own problem from its own solution and ran out of
                # iterations (101) where the smoothstep guess converges in 3 (session 24, a paper campaign)
                plan = self.optimizer.solve(*args, warm_start=False)
            if not plan.success:
                raise RuntimeError(f"the RCM trajectory optimiser did not converge ({plan.status})")
        self._solve_ms = (time.perf_counter() - t0) * 1e3
        self.plan, self.plan_started = plan, t_now

    def frame_cycle(self) -> dict | None:
        """Process the newest frame if there is one; returns its record."""
        frame = self.camera.grab()
        if frame is None or (self._last_frame_t is not None and frame.t <= self._last_frame_t):
            return None
        self._last_frame_t = frame.t
        self.last_frame = frame
        js = self._read()
        with self._lock:
            request = self._requests.popleft() if self._requests else None
            if request == "reset":
                self._estopped = False
            if self.state.phase in (nav.Phase.IDLE, nav.Phase.READY) and self.plan is not None and (
                    request == "stop" or self._motion_done()):  # a jog stopped by the operator, or done
                self._stop_motion()
            try:
                return self._process(frame, js, request)
            except Exception as e:  # noqa: BLE001 - any failure in a cycle ends in a safe, explained stop
                self._stop_motion()
                self.state, _ = nav.abort(self.state, frame.t, f"procedure cycle failed: {type(e).__name__}: {e}")
                self.events.append((frame.t, "aborted", self.state.message))
                raise

    def _process(self, frame, js, request: str | None) -> dict:
        p = self.params
        overlay = self.state.phase in OVERLAY_ONLY and request is None
        if overlay and self._overlay_tip is not None and frame.t - self._overlay_tip.t < self.overlay_detect_period_s:
            tip = self._overlay_tip
        else:
            tip = self.tip_detector.detect(frame, self.decoy_watch.excluded(self._retina_M),
                                           in_tissue=self.state.phase in IN_TISSUE)
            self._overlay_tip = tip if overlay else None
        around = (self._last_tip.u, self._last_tip.v) if self._last_tip is not None else (tip.u, tip.v)
        self._cover = tip_cover(frame.image, around)
        if self._cover:  # the tip is unseen under glare or blood whatever the network says, the puncture cues blind
            tip = TipEstimate(tip.u, tip.v, 0.0, tip.t)
        if tip.confidence >= p.min_tip_confidence and not self._reckoning():
            self._last_tip = tip
        crop_px = (self._last_tip.u, self._last_tip.v) if self._last_tip is not None else (tip.u, tip.v)
        phase = self.state.phase
        inserting = phase is nav.Phase.INSERT and not self._cover
        self._ncc = self.contact_detector.update(frame.image, crop_px) if (  # a cover is no contact
            self.state.contact_armed and phase in (nav.Phase.ALIGN, nav.Phase.LOWER) and not self._cover) else None
        self._puncture = self.puncture_detector.update(frame, crop_px) if inserting else None
        self._track_retina(frame, request, crop_px)
        if phase in (nav.Phase.INSERT, nav.Phase.PUNCTURE, nav.Phase.HOLD):  # the needle in the tissue
            self.approach_watch.reset()
            self._focus = self.focus_watch.update(frame.image)
        elif self.state.contact_armed and phase in (nav.Phase.ALIGN, nav.Phase.LOWER, nav.Phase.CONTACT):
            self.focus_watch.reset()  # an eye that moves under the approaching needle: no insertion
            self._focus = self.approach_watch.update(frame.image)
        else:
            self._focus = None
            self.focus_watch.reset()
            self.approach_watch.reset()
        q_frame = self._q_at(frame.t)
        pose_frame = self.kin.tip_pose(q_frame)
        decoy = self._watch_decoys(tip, pose_frame.translation, frame.t)
        tip, decoy = self._dead_reckon(tip, decoy, pose_frame.translation, frame.t)
        graze = self._watch_graze(tip, pose_frame.translation)
        self._slide = self.slide_detector.update(
            tip, pose_frame.translation, self.state.servo.J, self.state.lower_start_z - pose_frame.translation[2],
            needle_heading_px(self.state.servo.J, pose_frame.rotation[:, 2])) if (
            self.state.contact_armed and phase is nav.Phase.LOWER) else None
        self._retreat = self.retreat_detector.update(tip, pose_frame.translation, pose_frame.rotation[:, 2],
                                                     self.state.servo.J) if inserting else None
        if phase is nav.Phase.CONTACT and tip.confidence >= self.retreat_detector.min_confidence:
            self._at_contact.append((np.array([tip.u, tip.v]), pose_frame.translation.copy()))
        elif phase is not nav.Phase.CONTACT:
            self._at_contact.clear()
        obs = nav.Observation(
            t=frame.t, tip_xyz=pose_frame.translation.copy(), tip_axis=pose_frame.rotation[:, 2].copy(), tip=tip,
            contact=bool(self._ncc is not None and self._ncc.contact),
            ncc_drop=None if self._ncc is None else self._ncc.drop, tip_cover=self._cover,
            slide_contact=bool(self._slide is not None and self._slide.fired),
            puncture=bool(self._puncture is not None and self._puncture.punctured
                          and (self.puncture_detector.stops_insertion or self.tip_odometry.active)),
            retreat_puncture=bool(self._retreat is not None and self._retreat.fired and not self.tip_odometry.active),
            retreat_rule=None if self._retreat is None else self._retreat.rule,
            motion_done=self._motion_done(), request=request, goal_shift_px=self._goal_shift,
            focus_change=None if self._focus is None else self._focus.change,
            eye_moved=bool(self._focus is not None and self._focus.fired), decoy_px=decoy,
            tip_reckoned=self._reckoning(), graze=graze)
        self.state, cmd = nav.step(self.state, obs, p)
        self._solve_ms = None
        try:
            self._act(cmd, frame, crop_px, js.t)
        except (RuntimeError, ValueError) as e:
            self.state, _ = nav.abort(self.state, frame.t, str(e))
            self._stop_motion()
        if self.state.event:
            self.events.append((frame.t, self.state.event, self.state.message))
        record = self._record(frame.t, js, tip)
        self.records.append(record)
        return record

    def _watch_decoys(self, tip: TipEstimate, tip_xyz, t: float) -> tuple[float, float] | None:
        """The first alignment, once the Jacobian is learnt (not the probe's prior): a tip estimate
        that stays put while the robot moves the needle is a retinal look-alike, masked from then on.
        Returns the one found on this frame (image px), if any."""
        st = self.state
        if not self._first_alignment_watched():
            self.decoy_watch.pause()
        elif self.decoy_watch.update(tip, tip_xyz, st.servo.J, self._retina_M):
            u, v, _ = self.decoy_watch.excluded(self._retina_M)[-1]
            self.events.append((t, "decoy", f"a static look-alike of the tip at ({u:.0f}, {v:.0f}) px: left out"))
            return u, v
        return None

    def _watch_graze(self, tip: TipEstimate, tip_xyz) -> bool:
        """The first alignment, once the Jacobian is learnt, servoing on the tracked tip: is it dragged
        on the tissue (:class:`rvc.perception.tip_motion.GrazeWatch`)?"""
        if not self._first_alignment_watched() or self._reckoning():
            self.graze_watch.reset()
            return False
        return self.graze_watch.update(tip, tip_xyz, self.state.servo.J)

    def _first_alignment_watched(self) -> bool:
        """The first alignment servoing, its Jacobian learnt (not the probe's prior), the tip not covered:
        where the look-alike and grazing watches judge the tip's motion against the robot's."""
        st = self.state
        return (st.phase is nav.Phase.ALIGN and not st.contact_armed and not st.lifting and st.servo.updates >= 2
                and not self._cover)

    def _reckoning(self) -> bool:
        """The tip is dead-reckoned now (the alignment and the lowering beside a look-alike by the goal)."""
        return self.tip_odometry.active and self.state.phase in (nav.Phase.ALIGN, nav.Phase.LOWER)

    def _dead_reckon(self, tip: TipEstimate, decoy, tip_xyz, t: float) -> tuple[TipEstimate, tuple | None]:
        """A look-alike found within ``decoy_goal_px`` of the goal: from then on the alignment and the
        lowering see the tip dead-reckoned from the last confident estimate away from it
        (:mod:`rvc.perception.tip_odometry`), and the puncture network's fire ends the insertion (the
        tip-retreat cue's reference beside the look-alike is unsure).  Returns the tip to use and the
        look-alike still to be judged by the navigation (None once reckoning: no abort); with no such
        estimate the navigation ends the procedure asking for another goal, as before.  The
        microscope's image jumping meanwhile (a bump, a zoom) breaks the reckoning: a safe stop."""
        st, odo = self.state, self.tip_odometry
        if st.phase is nav.Phase.ALIGN and not st.contact_armed and not odo.active:
            odo.observe(tip, tip_xyz)
        if odo.active:
            decoy = None  # a further look-alike changes nothing once reckoning
        elif decoy is not None and st.goal_px is not None:
            goal = np.asarray(st.goal_px, float) + np.asarray(self._goal_shift, float)
            if np.linalg.norm(np.asarray(decoy) - goal) <= self.params.decoy_goal_px and odo.start(decoy):
                a = odo.anchor[0]
                self.events.append((t, "dead reckoning", f"a look-alike by the goal: the tip is carried from its estimate at "
                                                         f"({a[0]:.0f}, {a[1]:.0f}) px with the robot's motion"))
                decoy = None
        if not self._reckoning():
            return tip, decoy
        if self._image_jump is not None and self._image_jump >= CAMERA_JUMP_PX:
            self._safety_stop(t, f"the microscope image jumped {self._image_jump:.0f} px while the tip was dead-reckoned "
                                 "beside a look-alike: its place is no longer known")
        tip = odo.estimate(tip_xyz, st.servo.J, tip.t)
        self._last_tip = tip
        return tip, decoy

    def _track_retina(self, frame, request: str | None, tip_px) -> None:
        """Goal re-registration: where the retina's image motion since the frame at Start has
        carried the clicked goal, as a shift of it (a transform few features agree with keeps
        the last good shift).  A jump of the whole image at the tip (:data:`CAMERA_JUMP_PX`) is
        the microscope's: the needle's image jumped with it, so the tip-motion cues start their
        references again (fault campaign, session 15: a zoom and a bump struck as the insertion
        began moved the estimate ahead of the retreat cue's reference, which then never saw the
        tip fall back into the vein: two double punctures)."""
        phase = self.state.phase
        self._image_jump = None
        if request == "start" and phase is nav.Phase.READY:
            self._retina, self._goal_shift, self._retina_M = RetinaMotion(frame.image), (0.0, 0.0), None
            self.decoy_watch.reset()
            self.tip_odometry.reset()
        elif phase in (nav.Phase.IDLE, nav.Phase.READY):
            self._retina, self._goal_shift, self._retina_M = None, (0.0, 0.0), None
        elif self._retina is not None and phase not in OVERLAY_ONLY and self.state.goal_px is not None:
            motion = self._retina.transform(frame.image)
            if motion.inliers >= MIN_RETINA_INLIERS:
                u, v = motion.apply(self.state.goal_px)
                self._goal_shift = (u - self.state.goal_px[0], v - self.state.goal_px[1])
                if self._retina_M is not None:
                    self._image_jump = image_jump_px(self._retina_M, motion.M, tip_px)
                    if self._image_jump >= CAMERA_JUMP_PX:
                        self.slide_detector.reset()
                        self.retreat_detector.reset()
                self._retina_M = motion.M

    def _stop_motion(self) -> None:
        self.plan = None
        self.robot.stop()
        self._qd_sent = np.zeros(5)
        self.safety.reset()

    def _act(self, cmd: nav.Command, frame, crop_px, t_now: float) -> None:
        if cmd.start_contact:
            self.contact_detector.start(frame.image, crop_px)
        if cmd.restart_slide:
            # restarted at a re-alignment too (session 29: 10 of the 13 slide fires within 0.1 s of one, in four
            # campaigns, came in free space, up to 80 um above the tissue; the console's e2e run: two caps)
            self.slide_detector.reset()
        if cmd.start_puncture:
            self.puncture_detector.reset(self.params.insert_speed_m_s)
            self.retreat_detector.reset(self._at_contact)
        if cmd.motion == "stop":
            self._stop_motion()
        elif cmd.motion == "move":
            here = self.kin.tip_pose(self._history[-1].q).translation
            self._plan_to(cmd.waypoint, float(np.linalg.norm(cmd.waypoint - here)) / cmd.speed_m_s, t_now)
        elif self.params.mpc and self.plan is not None and self.state.phase in nav.ACTIVE:
            here = self.kin.tip_pose(self._history[-1].q).translation
            if np.linalg.norm(self.plan.p[-1] - here) > DONE_TOL_M:  # MPC: re-plan from the measured state
                self._plan_to(None, 0.0, t_now)

    def _record(self, t: float, js, tip) -> dict:
        st = self.state
        pose = self.kin.tip_pose(js.q)
        rcm = None if st.rcm_m is None else rcm_error_m(pose.translation, pose.rotation, st.rcm_m)
        goal = None if st.goal_px is None else (st.goal_px[0] + self._goal_shift[0], st.goal_px[1] + self._goal_shift[1])
        err = None if goal is None else float(np.hypot(goal[0] - tip.u, goal[1] - tip.v))
        return {
            "t": t,
            "phase": st.phase.value,
            "event": st.event,
            "message": st.message,
            "tip_px": [tip.u, tip.v],
            "tip_confidence": tip.confidence,
            "tip_cover": self._cover,
            "goal_px": None if goal is None else list(goal),  # as clicked, moved with the retina since Start
            "goal_shift_px": list(self._goal_shift),
            "pixel_error": err,
            "jacobian": st.servo.J.ravel().tolist(),
            "broyden_updates": st.servo.updates,
            "ncc_score": None if self._ncc is None else self._ncc.score,
            "ncc_drop": None if self._ncc is None else self._ncc.drop,
            "ncc_roi": None if self._ncc is None else list(self._ncc.roi),
            "tip_slide_px": None if self._slide is None else self._slide.motion_px,
            "puncture_probability": None if self._puncture is None else self._puncture.probability,
            "tip_retreat_px": None if self._retreat is None else self._retreat.retreat_px,
            "focus_change": None if self._focus is None else self._focus.change,
            "image_jump_px": self._image_jump,
            "decoys_px": [list(d) for d in self.decoy_watch.excluded(self._retina_M)],  # left out of the tip search
            "tip_dead_reckoned": self._reckoning(),  # tip_px carried with the robot's motion (tip_odometry.py)
            "q": js.q.tolist(),
            "tip_m": pose.translation.tolist(),
            "rcm_error_um": None if rcm is None else rcm * 1e6,
            "waypoint_m": None if st.waypoint is None else st.waypoint.tolist(),
            "solve_ms": self._solve_ms,
        }

    # --------------------------------------------------------------- headless
    def run(self, advance: Callable[[float], None], now: Callable[[], float], until: Callable[["ProcedureLoop"], bool],
            max_s: float, control_dt: float = 0.004) -> None:
        """Drive the loop on a simulation clock: ``advance(dt)`` steps the world."""
        end = now() + max_s
        while now() < end:
            self.control_tick()
            advance(control_dt)
            if self.frame_cycle() is not None and until(self):
                return
