"""Navigation logic as a pure step function (paper, "Navigation Logic", Table II).

``step(state, observation, params) -> (state, command)`` is called once per
camera frame.  It aligns the needle tip with the clicked goal pixel by XY
visual servoing (to within ``alpha``), lowers it in ``eta`` steps along robot Z
and re-aligns whenever the drift exceeds ``alpha``, stops at the NCC contact,
inserts along the needle axis, stops at the detected puncture and holds for the
injection.  It never touches a robot: the loop turns the returned waypoints
into RCM-constrained trajectories and the E-stop is acted on by the loop at
once, before this function sees it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from rvc.control.visual_servo import (BroydenJacobian, ServoParams, needle_heading_px, observe, probe_jacobian,
                                      restart_reference, servo_step)
from rvc.perception.tip_motion import RETREAT_RULES
from rvc.types import TipEstimate


class Phase(str, Enum):
    IDLE = "idle"
    READY = "ready"
    ALIGN = "align"
    LOWER = "lower"
    CONTACT = "contact"
    INSERT = "insert"
    PUNCTURE = "puncture"
    HOLD = "hold"
    RETRACT = "retract"
    ABORTED = "aborted"
    ESTOPPED = "estopped"


ACTIVE = (Phase.ALIGN, Phase.LOWER, Phase.CONTACT, Phase.INSERT, Phase.PUNCTURE, Phase.RETRACT)
REQUESTS = ("start", "stop", "estop", "retract", "reset")
RETARGET_FRAMES = 3
PROBE_POINTS = 3  # the Jacobian probe: where it starts, after the X move, after the Y move


@dataclass(frozen=True)
class ProcedureParams:
    """Every parameter of the paper's Table II, and the speeds and limits around them."""

    alpha_px: float = 1.0  # goal error tolerance
    # re-align while lowering when the tip has drifted this far from the goal (the paper: alpha).  In three
    # campaigns (out/trials_s13, s16, s20) the true drift was ~6 px per mm of Z (0.7 px over a trial's
    # 0.12 mm of free lowering, medians) while the tracker erred by ~1.5 px, correlated frame to frame (a
    # median of 15 frames no better than of 5); of 139 re-alignments at 1 px, 64 dragged a tip that was
    # already pressing on the tissue, and the rest mostly chased the tracker's error
    drift_px: float = 2.0
    # ... and within it every eta step also takes this share of the drift out in XY (at most lowering_servo_max_px
    # a step): the microscope's tilt against robot Z walks the true tip ~7 px per mm of lowering (3 degrees at the
    # default 136 px/mm, out/trials of session 35: 6.0 / -4.6 px/mm, the same at every site), which a 2 px
    # tolerance left in the placement, 0.6 px over a median lowering of 120 um, always to the same side
    lowering_servo_gain: float = 0.5
    lowering_servo_max_px: float = 0.5
    # an estimate this far from the goal while lowering is a jump of the tracker, not the tip, for up to
    # max_jump_frames frames in a row (then it is taken as the tip: a drift).  In the lowerings of four campaigns
    # (session 35: paper, eight eyes, tilted, small veins) 235 of the 294 frames this far off had the true tip
    # free and within 4 px of the goal, 184 of those runs one frame long, 13 frames at most; one site's tracker
    # flickered every other frame onto a look-alike 13-15 px ahead, the 5-frame median followed it, and the drift
    # rules took a contact in free space there (an insertion cap, and a placement 90 um off after the retry)
    lowering_jump_px: float = 6.0
    max_jump_frames: int = 6
    # ... and, when the drift points forward along the needle, lift this far up Z before re-aligning: such a
    # drift is as often the pressed tip sliding forward (the tip's bend at those drifts: 21 um median, 55 um
    # p90, same campaigns) as a drift, and servoing XY on the tissue drags and cuts it.  A second forward
    # drift less than redrift_depth_m below the first (free-space drift needs ~0.3 mm of lowering to grow by
    # drift_px) is the tissue again: contact.  At the drifts of out/trials_s23 and s25 the tip's offset
    # along the needle was +1.35 px (median) when it touched the tissue and -1.7 px when it was free; the
    # rule without the direction took five free-space drifts for contacts
    drift_lift_m: float = 80e-6
    redrift_depth_m: float = 40e-6
    # ... and only once the needle's look has begun to change: the NCC drop at least this much.  Over the
    # 245 second-drift contacts of out/trials_s43-s59 the 22 declared in free space (the tracker, at
    # 0.1-0.6 confidence, biased 2-6 px forward at one depth) had a drop of 0.013 (median) over their last
    # 8 frames, the 223 on tissue 0.040; at 0.02, 203 of those 223 and 5 of the 22 pass.  Below it the
    # lowering goes on until a cue fires with the tissue behind it
    redrift_min_drop: float = 0.02
    # a backward drift (the estimate fallen back along the needle) is the tenting wall pulling the tip back
    # once the needle's look has changed this much: in the lowerings of six campaigns (session 29) 11 of the 13
    # backward drifts with the tip on the tissue had an NCC drop of 0.025-0.065, the 4 in free space 0.013-0.021;
    # re-aligned in XY there, the pressed tip was dragged to and fro for seconds, 84 um past the contact (mean)
    backward_drift_min_drop: float = 0.025
    beta: float = 0.5  # Broyden step size
    eta_m: float = 40e-6  # lowering step along robot Z
    n_traj: int = 64  # trajectory waypoints
    gamma: float = 0.18  # NCC contact threshold
    # second contact cue: unexplained tip motion over the last 40 um of lowering.  2.5 px until session 27; with
    # tip network run 11 (less scatter) 2.0 px: replayed over the recordings of an eight-eye campaign it fires
    # 42.5 um past the true contact (median) instead of 50; in closed loop (`rvc trials --eyes 8|4 --per-eye 6
    # --jobs 2`, README session 27) eight eyes 41 / 48 against 39 / 48, contact overshoot 53.2 / 128.3 um against
    # 57.3 / 159.7, paper protocol 18 / 24 both, 43.9 / 79.8 against 51.5 / 136.8; retries after an insertion
    # cap in free space 11 against 5 of 72 trials, no contact declared before the true one in either
    contact_slide_px: float = 2.0
    # ... or across the needle this much (tip_motion.py: the tip network scatters half as much across the needle as
    # along it; over 1202 free-space lowering frames of a paper and an eight-eye campaign (session 34) the cue's
    # reading had std 0.29 px across, 0.55 along, at most 1.07 across, while the tip pressed on a vessel skids
    # sideways off its crown: replayed, 1.2 px fires on 34 of those lowerings' contacts, 3.7 um shallower (median),
    # and in free space only where the 2 px test already did)
    contact_slide_across_px: float = 1.2
    puncture_retreat_px: float = 4.0  # second puncture cue: the tip estimate falls this far back along the needle
    mpc: bool = True  # re-plan every cycle (and re-target the XY servo every frame)
    align_speed_m_s: float = 0.5e-3
    # the MPC lowering as slow as the paper protocol's no-MPC one: at 0.2 mm/s its contacts were seen 31 um of Z past
    # the true one (the tip-slide cue needs ~28 um of press, and its 5-frame median lags 2.5 frames more: 17 um at
    # 0.2 mm/s) and its 5-frame drift median spanned 33 um of Z.  At 0.1 mm/s over the MPC trials of the four
    # scenarios (60 trials, session 39): contact overshoot 33.3 / 40.9 / 38.4 / 27.1 um (paper protocol, eight
    # eyes, tilted, small veins; means) against 43.7 / 40.4 / 39.6 / 37.2 at 0.2, placement 9.5 / 8.8 / 7.0 / 9.2
    # against 11.7 / 9.9 / 8.0 / 9.2 um, 55 of 60 held in the lumen against 54; the MPC trial 1.5 s longer (7.6 s
    # against 6.1 on the paper protocol)
    lower_speed_m_s: float = 0.1e-3
    # ... and at most this once the lowering has drifted (the surface is near: 37 of 50 first drifts in four
    # campaigns came with the tip on the tissue, session 35), where a lowering is set faster than it.  A contact
    # seen by a second drift there came 46 um past the true one (mean of 27) at 0.2 mm/s
    relower_speed_m_s: float = 0.1e-3
    # slow: once the tip is in the lumen, 4-12 um more of push against the far wall puncture it; in the five
    # session-10 campaigns at 50 um/s, 12 of the 18 double punctures came 2-4 frames after the puncture,
    # about when the tip-retreat cue fires.  At 25 um/s (the puncture network stepped at 3.5 Hz to match,
    # rvc.perception.puncture_detector) eight eyes gave 31 / 48 and no double puncture against 28 / 48 and 5
    # (out/trials_s43_slow_sched against out/trials_s40_run9)
    insert_speed_m_s: float = 0.025e-3
    retract_speed_m_s: float = 0.15e-3
    max_align_step_m: float = 0.5e-3  # one servo waypoint at most this far
    probe_step_m: float = 300e-6  # the probe moves along robot X and Y when no Jacobian is learnt yet (~40 px)
    # ... and each must move the tip seen at least this far in the image (12 px at the lowest magnification a
    # scenario may set, 40 px/mm); less, and what the detector sees is not the needle: in session 19's console
    # run with the networks the needle, 0.8 mm above the retina and out of focus, was "seen" on a static retinal
    # feature, the probe fell back to the prior and the servo took the needle 9 mm sideways out of view
    probe_min_image_px: float = 5.0
    # no servo waypoint this far in XY from where the procedure started: a goal in view is never that far (the
    # paper's view is 4.7 x 3.5 mm); a wrong Jacobian or a false tip would otherwise walk the needle away
    max_align_travel_m: float = 6e-3
    # a static look-alike of the tip found this near the goal: the tip there is not told apart from it.  In the
    # paper campaign's trial 4 (eye 1) the look-alike, the end of the target vein under the needle's shaft 10 px
    # from the goal, was left out of the map and the estimate sat on its flanks 3-10 px from the tip for the 25 s
    # the first alignment has; the loop dead-reckons the tip from there on (rvc.perception.tip_odometry), and
    # without a confident estimate away from the look-alike to reckon from the procedure ends, asking for
    # another goal
    decoy_goal_px: float = 15.0
    min_servo_gain: float = 0.25  # overshoots halve the servo step down to this share
    settle_frames: int = 5  # frames whose median tip pixel judges the alignment (robust to outliers)
    contact_settle_s: float = 0.1  # pause between contact and insertion
    max_lowering_m: float = 3.0e-3  # no contact within this much lowering -> abort
    # the tip dead-reckoned beside a look-alike (rvc.perception.tip_odometry) shows no slide, so the NCC drop alone
    # sees the contact; at the contact card's gamma it did not, in a tilted campaign (session 32, trial 16): the
    # drop stayed 0.04-0.08 and the lowering went on 2.3 mm past the contact, the tip broke.  While reckoning the
    # contact is this drop (the largest before the true contact in 142 lowerings of four campaigns: 0.056, 4 of
    # them at 0.05 or more; a contact declared in free space ends in an insertion cap and its retry) ...
    reckoned_contact_drop: float = 0.05
    # ... and no contact within this much reckoned lowering is a stop asking for another goal (those lowerings
    # began 151 um above the true contact, median, 339 at most)
    max_reckoned_lowering_m: float = 0.4e-3
    # lowered this far below the lowering's first drift (27 of 30 first forward drifts came with the tip on the
    # tissue, session 31) without a contact seen: a stop, the needle may be in the tissue.  Over 241 lowerings of
    # twelve campaigns (session 32) the deepest went 345 um below it; one went 978: its re-alignment in the
    # tissue had punctured both walls unseen, and eleven more drifts took it 1.2 mm past the contact
    max_past_drift_m: float = 0.4e-3
    # hard cap on insertion past contact: the deepest tenting (60 um of forward cut) along a needle ~30 degrees
    # down is ~70 um; in campaigns the far wall gave 22-60 um past the puncture, 92-156 um past the insertion start
    max_insertion_m: float = 100e-6
    # at that cap without a puncture, with the tip having moved in the image as the robot moved it (the
    # needle not held by a vessel wall: the contact was declared above the tissue, or the tip skated off the
    # vein), out of the tissue along the needle and lower again, this many times.  At the five insertion caps of
    # an eight-eye campaign (out/trials_s17_8) the tip's image motion over the insertion was 0.8-1.2 of what
    # the robot's travel explains through the Broyden Jacobian; every insertion that punctured ended with
    # the estimate fallen back along the needle (negative)
    insertion_retries: int = 1
    free_insertion_ratio: float = 0.5  # that motion over the explained one, along it, at which the tip was free
    # the tip network's peak mass (models/tip_net.md, run 3): frames below 0.3 were off by 5-20 px (median) in a
    # site that never aligned, but at 0.3 most trials that reached the hold at 0.1 stopped on a lost tip; the
    # alignment judges a median of frames, robust to the outliers 0.1 lets through, and gives up after 60 s
    min_tip_confidence: float = 0.1
    broyden_min_confidence: float = 0.5  # Broyden updates only from estimates at least this confident
    tip_lost_s: float = 0.5  # tip unseen this long while servoing -> abort
    time_limit_s: float = 180.0
    # the first alignment has not converged within this -> abort.  In six campaigns (sessions 6-7) the first
    # alignments of successful trials took 3.2 s (median), 9.3 s (p90), 20.9 s at most; the one that took
    # 26 s had dragged the tip over the retina in contact for 25 s (the retina rose toward the goal) and
    # the insertion that followed cut into the retina, 87 um from the goal
    align_limit_s: float = 25.0
    # ... but after align_stall_s a settled error within drift_px (the lowering's own tolerance) lowers
    # anyway: the estimates sharpen as the tip nears the focus on the retina (the tip network: 1.3 px median
    # 0-150 um over the tissue, 2.7 px 150-600 um up, models/tip_net.md), and the lowering re-aligns past
    # drift_px.  In the paper campaign at 1139242 eye 2's first site held the tip 1-3 px from the goal for 17 s,
    # 0.1-0.5 confident, 1.5-2 px biased, until the limit stopped it
    align_stall_s: float = 10.0
    # a re-alignment during the lowering has not converged within this -> abort: in the session-4 and -5
    # campaigns re-alignments took 1.5 s (median), 6.6 s (p90); the longer ones servoed XY with the tip held
    # by tissue and ended in artery cuts, double punctures and 150 s timeouts
    realign_limit_s: float = 15.0
    # the first alignment's tip dragged on the tissue (rvc.perception.tip_motion.GrazeWatch): lift this far and
    # servo on, this many times at most, then stop (the paper protocol's trial 12 of session 32 dragged it on the
    # retina for 8.7 s, 44 um of bend, and the insertion that followed cut into the retina)
    graze_lift_m: float = 100e-6
    max_graze_lifts: int = 3
    retract_m: float = 0.5e-3
    rcm_distance_m: float = 0.02  # virtual RCM this far up the tool axis (paper's experiments)

    def __post_init__(self):
        counts = ("insertion_retries", "max_graze_lifts", "max_jump_frames")
        positive = [f.name for f in dataclasses.fields(self) if f.name != "mpc" and f.name not in counts]
        for name in positive:
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"procedure parameter {name} must be finite and > 0, got {value!r}")
        if self.drift_px < self.alpha_px:
            raise ValueError(f"drift_px ({self.drift_px}) must be at least alpha_px ({self.alpha_px})")
        if not 0 < self.gamma < 1 or not 0 < self.beta <= 1:
            raise ValueError(f"need 0 < gamma < 1 and 0 < beta <= 1, got gamma={self.gamma}, beta={self.beta}")
        for name in ("min_servo_gain", "lowering_servo_gain"):
            if getattr(self, name) > 1:
                raise ValueError(f"{name} must be at most 1, got {getattr(self, name)!r}")
        if int(self.settle_frames) != self.settle_frames or int(self.n_traj) != self.n_traj:
            raise ValueError("settle_frames and n_traj must be integers")
        for name in counts:
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")

    @property
    def servo(self) -> ServoParams:
        return ServoParams(beta=self.beta)


@dataclass(frozen=True)
class Observation:
    """What the loop measured for one camera frame (all at the frame's capture time)."""

    t: float
    tip_xyz: np.ndarray  # kinematic tip position from the encoders (m, robot frame)
    tip_axis: np.ndarray  # tool axis r_z (unit, robot frame)
    tip: TipEstimate | None = None
    contact: bool = False  # NCC detector fired on this frame
    ncc_drop: float | None = None  # the NCC detector's drop of the max score since lowering began
    tip_cover: str | None = None  # what hides the tip on this frame (glare, blood or debris: tip_cover.py)
    slide_contact: bool = False  # the tip slid in the image while the robot only descended (tip_motion.py)
    puncture: bool = False  # puncture detector fired on this frame
    retreat_puncture: bool = False  # the tip vanished into the vein: its estimate fell back along the needle
    retreat_rule: str | None = None  # how it did (a key of rvc.perception.tip_motion.RETREAT_RULES), for the message
    motion_done: bool = True  # the tracker has reached the current waypoint and is at rest
    request: str | None = None  # operator: start, stop, estop, retract, reset
    goal_shift_px: tuple[float, float] = (0.0, 0.0)  # image motion of the retina since Start (the goal moves with it)
    focus_change: float | None = None  # the focus watch: the retina's sharpness change since the insertion began
    eye_moved: bool = False  # the focus watch fired: the eye moves under the needle (focus_watch.py)
    decoy_px: tuple[float, float] | None = None  # a static look-alike of the tip found on this frame (decoy_watch.py)
    tip_reckoned: bool = False  # the tip is dead-reckoned beside a look-alike (tip_odometry.py): it shows no slide
    graze: bool = False  # the first alignment's tip skids against the robot's motion: dragged on the tissue (tip_motion.py)


@dataclass(frozen=True)
class Command:
    """What the loop must do now: keep tracking (``none``), plan to ``waypoint``, or stop."""

    motion: str = "none"  # none | move | stop
    waypoint: np.ndarray | None = None
    speed_m_s: float = 0.0
    start_contact: bool = False  # take the NCC template now (lowering starts)
    # restart the tip-slide cue's frames (every lowering from an alignment: after a re-alignment, frames from
    # before it would read its correction of the drift, a motion the robot did not make, as the tip sliding)
    restart_slide: bool = False
    start_puncture: bool = False  # arm the puncture detector (insertion starts)


@dataclass(frozen=True)
class NavState:
    phase: Phase = Phase.IDLE
    goal_px: tuple[float, float] | None = None
    rcm_m: np.ndarray | None = None
    servo: BroydenJacobian = field(default_factory=BroydenJacobian.initial)
    recent_px: tuple[tuple[float, float], ...] = ()  # tip estimates since the last XY move
    moving_px: tuple[tuple[float, float], ...] = ()  # the latest estimates while a servo move runs (MPC)
    waypoint: np.ndarray | None = None
    waypoint_t: float | None = None  # when the MPC lowering queued its last eta step
    started_t: float | None = None
    phase_t: float = 0.0
    lower_start_z: float | None = None
    contact_xyz: np.ndarray | None = None
    tip_seen_t: float | None = None
    contact_armed: bool = False
    drift_z: float | None = None  # kinematic tip height where the last drift during the lowering was seen
    first_drift_z: float | None = None  # ... and where its first one was
    lifting: bool = False  # lifting off before a re-alignment
    servo_gain: float = 1.0  # share of the servo step taken (halved after each overshoot of the goal)
    settled_err: tuple[float, float] | None = None  # goal minus the settled tip pixel before the last step
    probe: tuple = ()  # ((robot x, y), settled tip px) where the Jacobian probe started and after each move
    insert_from: tuple | None = None  # (tip px, kinematic tip xyz) at the insertion's first confident frame
    retries: int = 0  # insertions retried after a cap with the tip free
    graze_lifts: int = 0  # lifts of the first alignment's tip off the tissue it was dragged on
    jump_frames: int = 0  # lowering frames in a row whose estimate jumped lowering_jump_px from the goal
    start_xy: tuple[float, float] | None = None  # kinematic tip XY at Start (the servo's travel is bounded from it)
    rearm: bool = False  # the next lowering takes a new NCC template (after a retry)
    message: str = ""
    event: str | None = None  # what happened on the last step, for logs and notifications


def set_goal(state: NavState, goal_px) -> NavState:
    """Click 1: the goal pixel on the target vein (only before a procedure)."""
    if state.phase not in (Phase.IDLE, Phase.READY):
        raise ValueError(f"the goal can only be set before Start (now {state.phase.value})")
    u, v = (float(c) for c in goal_px)
    if not (np.isfinite(u) and np.isfinite(v)):
        raise ValueError(f"goal pixel must be finite, got {goal_px!r}")
    return _readiness(dataclasses.replace(state, goal_px=(u, v)))


def set_rcm(state: NavState, rcm_m) -> NavState:
    """Click 2: the RCM (sclera entry) point in the robot frame (only before a procedure)."""
    if state.phase not in (Phase.IDLE, Phase.READY):
        raise ValueError(f"the RCM point can only be set before Start (now {state.phase.value})")
    p = np.array(rcm_m, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"RCM point must be 3 finite coordinates, got {rcm_m!r}")
    return _readiness(dataclasses.replace(state, rcm_m=p))


def rcm_from_tip(tip_xyz, tip_axis, params: ProcedureParams) -> np.ndarray:
    """The default virtual RCM: ``rcm_distance_m`` up the tool axis from the tip."""
    return np.asarray(tip_xyz, float) - params.rcm_distance_m * np.asarray(tip_axis, float)


def _readiness(state: NavState) -> NavState:
    ready = state.goal_px is not None and state.rcm_m is not None
    return dataclasses.replace(state, phase=Phase.READY if ready else Phase.IDLE)


def _enter(state: NavState, phase: Phase, t: float, event: str | None = None, **changes) -> NavState:
    changes = {"jump_frames": 0, **changes}
    if phase is Phase.ALIGN:  # every alignment starts with the whole step
        changes = {"servo_gain": 1.0, "settled_err": None, **changes}
    return dataclasses.replace(state, phase=phase, phase_t=t, event=event or phase.value, **changes)


def abort(state: NavState, t: float, why: str) -> tuple[NavState, Command]:
    """Stop and hold, saying why (a safe, explained stop)."""
    return _enter(state, Phase.ABORTED, t, "aborted", message=why, waypoint=None), Command("stop")


def current_goal(state: NavState, obs: Observation) -> np.ndarray:
    """The clicked goal pixel moved with the retina's image motion since Start (breathing, a bumped microscope)."""
    return np.asarray(state.goal_px, float) + np.asarray(obs.goal_shift_px, float)


def _tip_px(obs: Observation, params: ProcedureParams) -> np.ndarray | None:
    if obs.tip is None or obs.tip.confidence < params.min_tip_confidence:
        return None
    return np.array([obs.tip.u, obs.tip.v])


def _move(state: NavState, waypoint: np.ndarray, speed: float, **flags) -> tuple[NavState, Command]:
    return (dataclasses.replace(state, waypoint=waypoint, recent_px=(), moving_px=()),
            Command("move", waypoint, speed, **flags))


def step(state: NavState, obs: Observation, params: ProcedureParams) -> tuple[NavState, Command]:
    """One camera frame of the navigation logic (pure: no side effects)."""
    state = dataclasses.replace(state, event=None)
    req = obs.request
    if req is not None and req not in REQUESTS:
        raise ValueError(f"unknown operator request {req!r}; expected one of {', '.join(REQUESTS)}")
    if req == "estop":
        return _enter(state, Phase.ESTOPPED, obs.t, "estop", message="E-stop", waypoint=None), Command("stop")
    if req == "reset":
        if state.phase in ACTIVE:
            return dataclasses.replace(state, message="reset refused: stop the procedure first"), Command()
        return _readiness(_enter(state, Phase.IDLE, obs.t, "reset", goal_px=None, message="", waypoint=None,
                                 contact_xyz=None, lower_start_z=None, contact_armed=False)), Command("stop")
    if req == "stop" and state.phase in ACTIVE:
        return abort(state, obs.t, "stopped by the operator")
    if req == "start":
        if state.phase is not Phase.READY:
            why = "a procedure is already running" if state.phase in ACTIVE else "set the goal and the RCM point first"
            return dataclasses.replace(state, message=f"start refused: {why}"), Command()
        state = _enter(state, Phase.ALIGN, obs.t, "start", started_t=obs.t, tip_seen_t=obs.t, message="", retries=0,
                       graze_lifts=0, start_xy=(float(obs.tip_xyz[0]), float(obs.tip_xyz[1])),
                       rearm=False, insert_from=None,
                       servo=restart_reference(state.servo), recent_px=(), contact_armed=False,
                       drift_z=None, first_drift_z=None, lifting=False,
                       probe=())  # a probe cut short by a stop starts over
    if req == "retract":
        if state.phase not in (Phase.HOLD, Phase.ABORTED):
            return dataclasses.replace(state, message="retract is for after a hold or an abort"), Command()
        wp = obs.tip_xyz - params.retract_m * obs.tip_axis
        return _move(_enter(state, Phase.RETRACT, obs.t, "retract", message=""), wp, params.retract_speed_m_s)

    if state.phase in ACTIVE and state.phase is not Phase.RETRACT and state.started_t is not None:
        if obs.t - state.started_t > params.time_limit_s:
            return abort(state, obs.t, f"procedure time limit of {params.time_limit_s:.0f} s reached")
    handler = _HANDLERS.get(state.phase)
    return handler(state, obs, params) if handler else (state, Command())


def _under(obs: Observation) -> str:
    """' under glare' etc. when the image shows what hides the tip, for the stop's message."""
    return f" under {obs.tip_cover}" if obs.tip_cover else ""


def _servoing_tip(state: NavState, obs: Observation, params: ProcedureParams):
    """The tip pixel for servoing, or an abort/stop when it is lost.  The stop ends the move in
    flight (no waypoint): the MPC lowering queues its next step from where the robot stopped, not
    from a waypoint it is no longer going to (it waited there 16 s, pressed on the tissue, in a
    session-16 campaign trial until the vessel gave way under it)."""
    px = _tip_px(obs, params)
    if px is None:
        if obs.t - (state.tip_seen_t if state.tip_seen_t is not None else obs.t) > params.tip_lost_s:
            return None, abort(state, obs.t, f"needle tip lost for more than {params.tip_lost_s:.1f} s{_under(obs)}")
        return None, (dataclasses.replace(state, waypoint=None, message=f"tip not seen{_under(obs)}: holding"),
                      Command("stop"))
    return px, None


def _settled_px(state: NavState, obs: Observation, px: np.ndarray, params: ProcedureParams):
    """Add this frame's tip pixel while at rest; their median once ``settle_frames`` are in."""
    if not obs.motion_done:
        return state, None
    recent = state.recent_px + ((float(px[0]), float(px[1])),)
    state = dataclasses.replace(state, recent_px=recent)
    if len(recent) < params.settle_frames:
        return state, None
    return state, np.median(recent[-params.settle_frames:], axis=0)


def _contact_found(state: NavState, obs: Observation, cue: str) -> tuple[NavState, Command]:
    """Stop where contact was seen, saying which cue saw it."""
    return _enter(state, Phase.CONTACT, obs.t, "contact", contact_xyz=obs.tip_xyz.copy(), waypoint=None,
                  insert_from=None, message=f"contact ({cue})"), Command("stop")


def _align(state: NavState, obs: Observation, params: ProcedureParams):
    if state.contact_armed and obs.eye_moved:  # a re-alignment during the lowering
        return _withdraw(state, obs, params, "lowering")
    if obs.decoy_px is not None:
        off = float(np.linalg.norm(np.asarray(obs.decoy_px) - current_goal(state, obs)))
        if off <= params.decoy_goal_px:
            return abort(state, obs.t, f"the tip network takes a retinal feature {off:.0f} px from the goal, at "
                                       f"({obs.decoy_px[0]:.0f}, {obs.decoy_px[1]:.0f}) px, for the tip: the tip is not "
                                       "told apart from it there; click a goal farther from it")
    if not state.contact_armed and obs.t - state.started_t > params.align_limit_s:
        return abort(state, obs.t, f"could not align the tip with the goal within {params.align_limit_s:.0f} s "
                                   "(the tip may be held by tissue)")
    if state.contact_armed and obs.t - state.phase_t > params.realign_limit_s:
        return abort(state, obs.t, f"could not re-align within {params.realign_limit_s:.0f} s while lowering "
                                   "(the tip may be held by tissue)")
    if state.lifting:  # off the tissue before servoing (a lift-off is not a contact)
        if not obs.motion_done:
            return state, Command()
        state = dataclasses.replace(state, lifting=False, recent_px=())
    elif state.contact_armed and obs.contact and not state.rearm:  # contact while re-aligning during the lowering
        return _contact_found(state, obs, "NCC drop")
    elif obs.graze and not state.contact_armed:
        return _graze_lift(state, obs, params)
    px, stop = _servoing_tip(state, obs, params)
    if stop:
        return stop
    if state.servo.updates == 0 and len(state.probe) < PROBE_POINTS and not state.contact_armed:
        state, cmd = _probe(dataclasses.replace(state, tip_seen_t=obs.t), obs, px, params)
        if cmd is not None:
            return state, cmd
    servo = state.servo
    if obs.tip.confidence >= params.broyden_min_confidence:  # a doubtful estimate never teaches the Jacobian
        servo = observe(servo, obs.tip_xyz, px, params.servo)
    state = dataclasses.replace(state, tip_seen_t=obs.t, message="", servo=servo)
    goal = current_goal(state, obs)
    if params.mpc and not obs.motion_done:
        # re-target a running move on the median of the last RETARGET_FRAMES estimates: on single
        # frames (the tracker scatters by 2-4 px at 0.3-0.5 confidence) MPC alignments re-targeted
        # 7-22 times a second and some oscillated about the goal until the limit (out/trials_s21)
        moving = (state.moving_px + ((float(px[0]), float(px[1])),))[-RETARGET_FRAMES:]
        state = dataclasses.replace(state, moving_px=moving)
        if len(moving) == RETARGET_FRAMES:
            median = np.median(moving, axis=0)
            if np.linalg.norm(goal - median) > 3 * params.alpha_px:
                return _servo_move(state, obs, median, params)
        return state, Command()
    state, median = _settled_px(state, obs, px, params)
    if median is None:
        return state, Command()
    err = float(np.linalg.norm(goal - median))
    if err <= params.alpha_px or (not state.contact_armed and obs.t - state.started_t > params.align_stall_s
                                  and err <= params.drift_px):
        start_contact = not state.contact_armed or state.rearm
        z0 = state.lower_start_z if state.lower_start_z is not None else float(obs.tip_xyz[2])
        state = _enter(state, Phase.LOWER, obs.t, "aligned" if start_contact else "realigned",
                       contact_armed=True, lower_start_z=z0, servo=restart_reference(state.servo), rearm=False)
        return _move(state, obs.tip_xyz - np.array([0, 0, params.eta_m]), _lowering_speed(state, params),
                     start_contact=start_contact, restart_slide=True)
    return _servo_move(_damped(state, goal - median, params), obs, median, params)


def _graze_lift(state: NavState, obs: Observation, params: ProcedureParams):
    """The first alignment's tip is dragged on the tissue: up ``graze_lift_m`` and servo on from there;
    after ``max_graze_lifts`` a stop (the tissue rises toward the goal faster than lifts clear it)."""
    if state.graze_lifts >= params.max_graze_lifts:
        return abort(state, obs.t, f"the tip still drags on the tissue after {state.graze_lifts} lifts of "
                                   f"{params.graze_lift_m * 1e6:.0f} um: bring the needle higher above the retina "
                                   "and start again")
    why = (f"the tip skids against the robot's motion: dragged on the tissue, lifted "
           f"{params.graze_lift_m * 1e6:.0f} um")
    state = dataclasses.replace(state, event="graze", message=why, lifting=True, graze_lifts=state.graze_lifts + 1)
    return _move(state, obs.tip_xyz + np.array([0, 0, params.graze_lift_m]), params.lower_speed_m_s)


def _probe(state: NavState, obs: Observation, px: np.ndarray, params: ProcedureParams):
    """Before the first alignment on a setup with no Jacobian learnt: settle, move ``probe_step_m``
    along robot X, settle, along robot Y, settle, and take the Jacobian from the three settled tip
    pixels (:func:`probe_jacobian`).  Returns the command, or ``None`` once the probe is done and
    the alignment goes on from here; a stop when the tip seen did not move with the probe
    (``probe_min_image_px``): then it is not the needle, and servoing on it walks the needle away."""
    state, median = _settled_px(state, obs, px, params)
    if median is None:
        return state, Command()
    if state.probe:  # settled after a probe move: made, or cut short (a stop while the tip was unseen)?
        target = np.r_[state.probe[-1][0], obs.tip_xyz[2]] + _probe_step(len(state.probe), params)
        if np.linalg.norm(target[:2] - obs.tip_xyz[:2]) > params.probe_step_m / 2:
            return _move(dataclasses.replace(state, message="probe moves: learning the image Jacobian"), target,
                         params.align_speed_m_s)
    probe = state.probe + (((float(obs.tip_xyz[0]), float(obs.tip_xyz[1])), (float(median[0]), float(median[1]))),)
    state = dataclasses.replace(state, probe=probe)
    if len(probe) < PROBE_POINTS:
        return _move(dataclasses.replace(state, message="probe moves: learning the image Jacobian"),
                     obs.tip_xyz + _probe_step(len(probe), params), params.align_speed_m_s)
    moved = np.linalg.norm(np.diff([p[1] for p in probe], axis=0), axis=1)
    if moved.min() < params.probe_min_image_px:
        return abort(state, obs.t, f"the tip seen did not follow the probe moves ({moved[0]:.0f} and {moved[1]:.0f} px "
                                   f"for {params.probe_step_m * 1e6:.0f} um each): the detector is not seeing the "
                                   "needle (out of focus far above the retina?); bring it down near the retina and "
                                   "start again")
    return dataclasses.replace(state, message="", servo=probe_jacobian(state.servo, probe, params.servo)), None


def _probe_step(points: int, params: ProcedureParams) -> np.ndarray:
    """The probe move after ``points`` settled probe points: along robot X after the first, Y after the second."""
    return params.probe_step_m * (np.array([1.0, 0, 0]) if points == 1 else np.array([0, 1.0, 0]))


def _damped(state: NavState, err: np.ndarray, params: ProcedureParams) -> NavState:
    """Halve the servo step (down to ``min_servo_gain``) when the settled error points back past the
    goal: the last step overshot.  A Jacobian that is wrong across the motion (Broyden learns only along
    the moves made, and the small moves near the goal teach it nothing) makes steps overshoot by the
    same share every time, and the alignment then circles the goal until its time limit.  On 96
    campaign trials (eight eyes of each of two scenario seeds) 66 successes and 5 double punctures
    against 62 and 6 without it (out/trials_s45_damp, s46 against s43, s47)."""
    gain = state.servo_gain
    if state.settled_err is not None and float(err @ np.asarray(state.settled_err)) < 0:
        gain = max(gain * 0.5, params.min_servo_gain)
    return dataclasses.replace(state, servo_gain=gain, settled_err=(float(err[0]), float(err[1])))


def _servo_move(state: NavState, obs: Observation, tip_px: np.ndarray, params: ProcedureParams):
    """XY waypoint p + [J^-1 (i_goal - i_tt), 0] (paper eq. visual_servoing)."""
    dp = state.servo_gain * servo_step(state.servo, current_goal(state, obs), tip_px, params.servo,
                                       params.max_align_step_m)
    waypoint = obs.tip_xyz + np.array([dp[0], dp[1], 0.0])
    far = 0.0 if state.start_xy is None else float(np.linalg.norm(waypoint[:2] - state.start_xy))
    if far > params.max_align_travel_m:
        return abort(state, obs.t, f"the servo would take the tip {far * 1e3:.1f} mm from where it started (at most "
                                   f"{params.max_align_travel_m * 1e3:.0f} mm): the tip estimate or the image Jacobian "
                                   "is wrong")
    return _move(state, waypoint, params.align_speed_m_s)


def _lower(state: NavState, obs: Observation, params: ProcedureParams):
    """eta steps along robot Z (paper eq. needle_lowering), each also servoing a share of a drift within
    ``drift_px`` out in XY; lift off and back to ALIGN when the drift exceeds ``drift_px``; contact when it
    does so again at the same depth with the NCC drop begun (``redrift_min_drop``).  An estimate
    ``lowering_jump_px`` from the goal is a jump of the tracker, left out, for ``max_jump_frames`` in a row.

    Without MPC each step starts from rest after the drift was judged on
    ``settle_frames`` frames; with MPC the next step is queued before the last
    one ends and the drift is judged on a rolling median, so the needle descends
    smoothly (the tip barely moves in the image during Z motion).
    """
    if obs.eye_moved:
        return _withdraw(state, obs, params, "lowering")
    if obs.contact or obs.slide_contact:
        return _contact_found(state, obs, "NCC drop" if obs.contact else "tip slide")
    if state.lower_start_z - obs.tip_xyz[2] > params.max_lowering_m:
        return abort(state, obs.t, f"no contact within {params.max_lowering_m * 1e3:.1f} mm of lowering")
    if state.first_drift_z is not None and state.first_drift_z - obs.tip_xyz[2] > params.max_past_drift_m:
        return abort(state, obs.t, f"no contact seen {params.max_past_drift_m * 1e3:.1f} mm below where the tip first "
                                   "drifted while lowering: the needle may be in the tissue")
    if obs.tip_reckoned:
        if (obs.ncc_drop or 0.0) >= params.reckoned_contact_drop:
            return _contact_found(state, obs, "NCC drop, the tip dead-reckoned")
        if state.lower_start_z - obs.tip_xyz[2] > params.max_reckoned_lowering_m:
            return abort(state, obs.t, f"no contact seen within {params.max_reckoned_lowering_m * 1e3:.1f} mm of "
                                       "lowering with the tip dead-reckoned beside a look-alike: click a goal farther "
                                       "from it")
    px, stop = _servoing_tip(state, obs, params)
    if stop:
        return stop
    jumped = np.linalg.norm(px - current_goal(state, obs)) > params.lowering_jump_px
    if jumped and state.jump_frames < params.max_jump_frames:
        return dataclasses.replace(state, tip_seen_t=obs.t, jump_frames=state.jump_frames + 1), Command()
    state = dataclasses.replace(state, tip_seen_t=obs.t, message="", jump_frames=state.jump_frames if jumped else 0)
    if params.mpc:
        recent = (state.recent_px + ((float(px[0]), float(px[1])),))[-params.settle_frames:]
        state = dataclasses.replace(state, recent_px=recent)
        median = np.median(recent, axis=0) if len(recent) == params.settle_frames else None
    else:
        state, median = _settled_px(state, obs, px, params)
    if median is None:
        return state, Command()
    off = median - current_goal(state, obs)
    if np.linalg.norm(off) > params.drift_px:
        z = float(obs.tip_xyz[2])
        state = dataclasses.replace(state, first_drift_z=z if state.first_drift_z is None else state.first_drift_z)
        if float(off @ needle_heading_px(state.servo.J, obs.tip_axis)) < 0:  # backward: not the pressed tip's slide ...
            if (obs.ncc_drop or 0.0) >= params.backward_drift_min_drop:  # ... but the tenting wall's pull
                return _contact_found(state, obs, "the tip fell back along the needle as its look changed")
            # below the lowering's first drift (27 of 30 first forward drifts came with the tip on the tissue) a
            # backward one is lifted off too: re-aligned in place there, 33 um below it, a paper campaign's tip
            # (session 32, trial 19) was dragged through both walls of the vein
            if z < state.first_drift_z:
                return _lift_off(state, obs, z, params)
            state = _enter(state, Phase.ALIGN, obs.t, "drift", servo=restart_reference(state.servo))
            return _servo_move(state, obs, median, params)
        if state.drift_z is None or z <= state.drift_z - params.redrift_depth_m:
            return _lift_off(state, obs, z, params)
        if (obs.ncc_drop or 0.0) >= params.redrift_min_drop:
            return _contact_found(state, obs, "the tip deflected again where it drifted before")
        return _lower_on(state, obs, params, np.zeros(2))  # the pressed tip's slide, perhaps: not servoed on
    return _lower_on(state, obs, params, off)


def _lift_off(state: NavState, obs: Observation, z: float, params: ProcedureParams):
    """A forward drift: lift ``drift_lift_m`` before re-aligning (servoing XY on tissue drags it)."""
    state = _enter(state, Phase.ALIGN, obs.t, "drift", servo=restart_reference(state.servo), drift_z=z,
                   lifting=True)
    return _move(state, obs.tip_xyz + np.array([0, 0, params.drift_lift_m]), params.lower_speed_m_s)


def _lowering_speed(state: NavState, params: ProcedureParams) -> float:
    """``lower_speed_m_s``, or ``relower_speed_m_s`` if slower once this lowering has drifted."""
    return params.lower_speed_m_s if state.first_drift_z is None else min(params.lower_speed_m_s,
                                                                         params.relower_speed_m_s)


def _lower_on(state: NavState, obs: Observation, params: ProcedureParams, off: np.ndarray):
    """The next eta step down, with ``lowering_servo_gain`` of the drift ``off`` (px) taken out in XY, at
    :func:`_lowering_speed`: from rest without MPC, queued before the last one ends with it, one per eta at that
    speed.  (Queued by position alone, each rest-to-rest plan started from the last one's speed and ran ahead:
    the MPC lowerings of a paper campaign went at 0.26 mm/s median against 0.2 asked, and their contacts were
    seen 8 um deeper on average, session 34.)"""
    speed = _lowering_speed(state, params)
    if params.mpc and state.waypoint is not None and (obs.tip_xyz[2] - state.waypoint[2] > params.eta_m / 2 or (
            state.waypoint_t is not None and obs.t - state.waypoint_t < params.eta_m / speed)):
        return state, Command()
    n = float(np.linalg.norm(off))
    share = 0.0 if n == 0 else min(params.lowering_servo_gain, params.lowering_servo_max_px / n)
    goal = current_goal(state, obs)
    dxy = servo_step(state.servo, goal, goal + share * off, params.servo, params.max_align_step_m)
    step = np.array([dxy[0], dxy[1], -params.eta_m])
    if not params.mpc:
        return _move(state, obs.tip_xyz + step, speed)
    wp = (obs.tip_xyz if state.waypoint is None else state.waypoint) + step
    return dataclasses.replace(state, waypoint=wp, waypoint_t=obs.t), Command("move", wp, speed)


def _contact(state: NavState, obs: Observation, params: ProcedureParams):
    if obs.eye_moved:
        return _withdraw(state, obs, params, "contact")
    if obs.t - state.phase_t < params.contact_settle_s:
        return state, Command()
    return _move(_enter(state, Phase.INSERT, obs.t, "insert", message="", tip_seen_t=obs.t),
                 _insertion_end(state, obs, params), params.insert_speed_m_s, start_puncture=True)


def _insertion_end(state: NavState, obs: Observation, params: ProcedureParams) -> np.ndarray:
    """The insertion's waypoint: ``max_insertion_m`` past contact along the needle axis."""
    return state.contact_xyz + params.max_insertion_m * obs.tip_axis


def _insert(state: NavState, obs: Observation, params: ProcedureParams):
    """Along the needle axis until a puncture cue fires.  Both cues watch the tip: while it is
    unseen (glare, debris, blood over it) the insertion pauses where it is, resumes when the tip
    is seen again, and stops for good after ``tip_lost_s`` (in the campaigns' insertions the
    confidence never fell below the gate: an unseen tip there is a fault, not the puncture)."""
    if obs.eye_moved:
        return _withdraw(state, obs, params, "insertion")
    if obs.puncture or obs.retreat_puncture:
        cue = "puncture network" if obs.puncture else "tip vanished into the vein" + (
            f": {RETREAT_RULES[obs.retreat_rule]}" if obs.retreat_rule in RETREAT_RULES else "")
        return _enter(state, Phase.PUNCTURE, obs.t, "puncture", waypoint=None, message=f"puncture ({cue})"), Command("stop")
    if _tip_px(obs, params) is None:
        if obs.t - state.tip_seen_t > params.tip_lost_s:
            past = float((obs.tip_xyz - state.contact_xyz) @ obs.tip_axis) * 1e6
            return abort(state, obs.t, f"needle tip lost for more than {params.tip_lost_s:.1f} s{_under(obs)} while "
                                        f"inserting (stopped {past:.0f} um past contact)")
        if state.waypoint is None:
            return state, Command()
        return dataclasses.replace(state, waypoint=None, message=f"tip not seen{_under(obs)}: insertion paused"), Command("stop")
    state = dataclasses.replace(state, tip_seen_t=obs.t)
    if state.insert_from is None:
        state = dataclasses.replace(state, insert_from=(_tip_px(obs, params), obs.tip_xyz.copy()))
    if state.waypoint is None:  # the tip is back: resume
        return _move(dataclasses.replace(state, message=""), _insertion_end(state, obs, params), params.insert_speed_m_s)
    if obs.motion_done and obs.t - state.phase_t > 0.5:
        ratio = _free_tip_ratio(state, obs, params)
        if state.retries < params.insertion_retries and ratio is not None and ratio >= params.free_insertion_ratio:
            return _retry(state, obs, params, ratio)
        return abort(state, obs.t, f"insertion cap of {params.max_insertion_m * 1e6:.0f} um reached "
                                    "without a detected puncture")
    return state, Command()


def _free_tip_ratio(state: NavState, obs: Observation, params: ProcedureParams) -> float | None:
    """How far the tip moved in the image over the insertion, along and over what the robot's travel
    explains through the Broyden Jacobian (about 1: the tip went where the robot took it, not held by
    a vessel wall; the puncture leaves the estimate fallen back along the needle); None when the
    robot's travel explains less than 3 px."""
    px = _tip_px(obs, params)
    if state.insert_from is None or px is None:
        return None
    px0, xyz0 = state.insert_from
    explained = state.servo.J @ (obs.tip_xyz[:2] - xyz0[:2])
    n2 = float(explained @ explained)
    return None if n2 < 9.0 else float((px - px0) @ explained) / n2


def _retry(state: NavState, obs: Observation, params: ProcedureParams, ratio: float):
    """The insertion cap with the tip free (``_free_tip_ratio``): out of the tissue along the needle, as
    Retract does (``retract_m``), re-align from there and lower again with a new NCC template, once per
    ``insertion_retries``.  Off the tissue before re-aligning: contact is seen with the tip already
    pressing (tens of um past the first touch), and servoing XY there dragged the tip over the tissue
    in stick-slip until the re-alignment's limit (out/trials_s17_8_retry trials 30 and 31).  Along the
    needle, and out: the ratio can take a tip that entered the lumen unseen for a free one; session 18's
    straight line from the cap to 80 um above the contact point crossed the needle's axis and cut the
    vessel's far wall (out/trials_s19_console trial 10), and so did the re-alignment after a withdrawal
    to the contact point and a lift, the tip still inside the vein re-expanded around it
    (out/trials_s19_console_axial trial 10)."""
    why = (f"insertion cap without a puncture, the tip moving with the robot ({ratio:.2f} of its travel): "
           "not on the vein; out along the needle to lower again")
    state = _enter(state, Phase.ALIGN, obs.t, "retry", message=why, retries=state.retries + 1, contact_xyz=None,
                   drift_z=None, first_drift_z=None, lifting=True, rearm=True, insert_from=None,
                   servo=restart_reference(state.servo))
    return _move(state, obs.tip_xyz - params.retract_m * obs.tip_axis, params.retract_speed_m_s)


def _puncture(state: NavState, obs: Observation, params: ProcedureParams):
    return _enter(state, Phase.HOLD, obs.t, "hold", message="holding for injection"), Command("stop")


def _hold(state: NavState, obs: Observation, params: ProcedureParams):
    """The injection hold: nothing moves, unless the focus watch sees the eye move under the needle."""
    return _withdraw(state, obs, params, "hold") if obs.eye_moved else (state, Command())


def _withdraw(state: NavState, obs: Observation, params: ProcedureParams, during: str):
    """The focus watch saw the eye move under the needle in the tissue, or under the needle lowered
    onto it (breathing): the needle comes out along its axis before the moving vessel's far wall is
    cut (fault runs held through 60 um of breathing cut it within 3 s of the hold, and while inserting;
    a session-17 run whose insertion began with the eye moving had it cut 0.3 s before the
    insertion's own watch fired, so the approach is watched too, against the lowering's first frames:
    over 11 lowerings without breathing its change stayed under 0.035 of the 0.12 that fires)."""
    why = (f"the eye moved under the needle during the {during} (the retina's focus changed "
           f"{abs(obs.focus_change or 0.0) * 100:.0f} %): needle withdrawn")
    wp = obs.tip_xyz - params.retract_m * obs.tip_axis
    return _move(_enter(state, Phase.RETRACT, obs.t, "withdrawn", message=why), wp, params.retract_speed_m_s)


def _retract(state: NavState, obs: Observation, params: ProcedureParams):
    if obs.motion_done and obs.t - state.phase_t > 0.2:
        return _readiness(_enter(state, Phase.IDLE, obs.t, "retracted", goal_px=None, waypoint=None,
                                 contact_xyz=None, lower_start_z=None, contact_armed=False)), Command("stop")
    return state, Command()


_HANDLERS = {Phase.ALIGN: _align, Phase.LOWER: _lower, Phase.CONTACT: _contact, Phase.INSERT: _insert,
             Phase.PUNCTURE: _puncture, Phase.HOLD: _hold, Phase.RETRACT: _retract}
