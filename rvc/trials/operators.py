"""Human operator models for the comparison study (paper, "Comparison between autonomous,
robot-assisted, and free-hand trials"; issue 6, part 3).

A surgeon looks at the same microscope image, clicks the same goal and performs the
same three steps (navigate, lower to contact, insert to puncture), with human
perception, reaction and motor control:

* **perception**: the tip and the goal are read off the image with a scatter of
  ``perception_px`` (assumption: about a vessel wall's thickness at 136 px/mm); contact
  is seen ``contact_seen_s`` after it happens (the paper's human labels came just before
  the NCC detector) and a puncture after its own release time (a subtle, slow puncture
  is seen late; paper, puncture section);
* **reaction**: every decision acts ``reaction_s`` = 0.25 s after what prompted it
  (paper, footnote: human reaction time);
* **motor control**: the navigation is a series of minimum-jerk sub-movements (Flash and
  Hogan 1985) toward where the goal is seen, each over- or undershooting by
  ``overshoot`` of the seen error and followed by a ``hesitation_s`` pause (the paper:
  "hesitation and overshoot"), with a hand-eye model of the image that is off by
  ``handeye_gain`` and ``handeye_deg`` (assumption), until the tip is seen within
  ``aligned_px`` of the goal; lowering and insertion at a steady human pace, giving up
  when no puncture is seen within ``give_up_insert_m`` of insertion (assumption);
* **tremor**: physiological tremor, band-limited to 6-12 Hz, ``tremor_um`` RMS of the
  tip's 3D displacement (PHYSICS.md: about 200 um mean amplitude, 182 um RMS).

``assisted``: cooperative control of the SHER (the robot moves where the hand pushes, at
``pedal_gain`` of the hand's speed); its admittance filters the tremor down to
``assisted_tremor_share`` (assumption: steady-hand cooperative control removes most
tremor) and it moves only its XYZ stages (no virtual RCM in cooperative mode).
``freehand``: the needle is in the hand, anchored on a wrist rest; no robot, no RCM.

Every figure is from the simulator's ground truth, as for the autonomous trials.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from rvc.control.rcm_trajectory import rcm_error_m
from rvc.procedure.navigation import ProcedureParams, rcm_from_tip
from rvc.sim.microscope import project
from rvc.sim.world import SimWorld

MODES = ("assisted", "freehand")
CONTROL_DT = 0.004
TRIAL_LIMIT_S = 150.0
SUCCESS_XY_UM = 30.0
ADMITTANCE_S = 0.05  # cooperative control: the stages close the gap to the pushed handle with this time constant


@dataclass(frozen=True)
class OperatorModel:
    mode: str
    reaction_s: float = 0.25
    perception_px: float = 1.5
    contact_seen_s: tuple[float, float] = (0.05, 0.3)
    aligned_px: float = 3.0
    submove_s: tuple[float, float] = (0.5, 1.0)
    overshoot: tuple[float, float] = (-0.1, 0.3)
    hesitation_s: tuple[float, float] = (0.2, 0.8)
    handeye_gain: float = 0.15
    handeye_deg: float = 10.0
    max_submoves: int = 12
    lower_speed_m_s: float = 0.15e-3
    insert_speed_m_s: float = 0.15e-3
    give_up_insert_m: float = 0.3e-3  # no puncture seen after this much insertion: the surgeon stops
    tremor_um: float = 182.0
    assisted_tremor_share: float = 0.05
    pedal_gain: float = 0.5

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"operator mode must be one of {', '.join(MODES)}, got {self.mode!r}")

    @property
    def tremor_rms_m(self) -> float:
        return self.tremor_um * 1e-6 * (self.assisted_tremor_share if self.mode == "assisted" else 1.0)


class Tremor:
    """Band-limited (6-12 Hz) 3D tremor: a sum of sinusoids with random phases, ``rms_m`` RMS in 3D."""

    def __init__(self, rms_m: float, rng: np.random.Generator, n: int = 24):
        self.f = rng.uniform(6.0, 12.0, (n, 3))
        self.phase = rng.uniform(0, 2 * np.pi, (n, 3))
        self.amp = rms_m / np.sqrt(3) * np.sqrt(2.0 / n)  # per axis: rms / sqrt(3); a sinusoid's rms is amp / sqrt(2)

    def __call__(self, t: float) -> np.ndarray:
        return (self.amp * np.sin(2 * np.pi * self.f * t + self.phase)).sum(axis=0)


def min_jerk(s: float) -> float:
    """Minimum-jerk position profile on [0, 1] (Flash and Hogan 1985)."""
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def image_jacobian(world: SimWorld, p: np.ndarray, h: float = 20e-6) -> np.ndarray:
    """Pixels per metre of tip XY motion at ``p`` (what a surgeon's hand-eye coordination has learnt)."""
    base = project(world.camera_state, p[None])[0]
    cols = [(project(world.camera_state, (p + h * e)[None])[0] - base) / h for e in np.eye(3)[:2]]
    return np.column_stack(cols)


class _Hand:
    """Where the operator wants the tip (a path of sub-movements and steady moves) plus tremor."""

    def __init__(self, p0: np.ndarray, tremor: Tremor):
        self.p0, self.p1, self.t0, self.T = p0.copy(), p0.copy(), 0.0, 1.0
        self.v = np.zeros(3)  # steady velocity (lowering, insertion)
        self.tremor = tremor

    def submove(self, t: float, target: np.ndarray, duration: float) -> None:
        self.p0, self.p1, self.t0, self.T, self.v = self.intended(t), target.copy(), t, duration, np.zeros(3)

    def steady(self, t: float, velocity: np.ndarray) -> None:
        self.p0 = self.p1 = self.intended(t)
        self.t0, self.T, self.v = t, 1e-9, np.asarray(velocity, float).copy()

    def halt(self, t: float) -> None:
        self.steady(t, np.zeros(3))

    def intended(self, t: float) -> np.ndarray:
        if np.any(self.v):
            return self.p1 + self.v * (t - self.t0)
        return self.p0 + min_jerk((t - self.t0) / self.T) * (self.p1 - self.p0)

    def moving(self, t: float) -> bool:
        return bool(np.any(self.v)) or t < self.t0 + self.T

    def __call__(self, t: float) -> np.ndarray:
        return self.intended(t) + self.tremor(t)


def _drive(world: SimWorld, model: OperatorModel, target_tip: np.ndarray) -> None:
    """Move the needle's tip toward ``target_tip`` for one control tick."""
    q = world.robot.q_true
    tip = world.kin.tip_pose(q).translation
    if model.mode == "freehand":
        q_new = q.copy()
        q_new[:3] += target_tip - tip  # the hand carries the needle (no stages, no limits)
        world.robot.carry_to(q_new)
    else:  # cooperative control: the stages follow the hand's push, scaled by the pedal gain
        qd = np.zeros(5)
        qd[:3] = model.pedal_gain * (target_tip - tip) / ADMITTANCE_S
        world.robot.command_velocity(qd)
    world.step(CONTROL_DT)


def run_operator_trial(world: SimWorld, model: OperatorModel, goal_px, index: int, rng: np.random.Generator,
                       target_m: np.ndarray | None = None) -> dict:
    """One cannulation by the modelled human, from the goal to the hold after the seen puncture."""
    t_start, wall0 = world.clock.now(), time.perf_counter()
    pose = world.tip_pose
    rcm = rcm_from_tip(pose.translation, pose.rotation[:, 2], ProcedureParams())
    hand = _Hand(pose.translation, Tremor(model.tremor_rms_m, rng))
    axis = pose.rotation[:, 2].copy()
    g0 = world.truth()
    damage_before = len(g0.damage)
    goal = np.asarray(goal_px, float) + rng.normal(0, model.perception_px, 2)  # where the surgeon sees the goal
    rot = np.radians(rng.normal(0, model.handeye_deg))
    skew = (1 + rng.normal(0, model.handeye_gain)) * np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
    phase, next_t, moves, insert_from = "navigate", t_start + model.reaction_s, 0, None
    contact_kin = contact_px = contact_goal = puncture_kin = None
    seen_contact_t = seen_puncture_t = hold_t = None
    rcm_max, rows, truth, last_frame = 0.0, [], [], None
    while world.clock.now() - t_start < TRIAL_LIMIT_S and phase != "hold":
        t = world.clock.now() - t_start
        g = world.truth()
        p = world.tip_pose.translation
        if phase == "navigate" and not hand.moving(t) and world.clock.now() >= next_t:
            seen_tip = g.tip_px + rng.normal(0, model.perception_px, 2)
            err = goal - seen_tip
            if np.linalg.norm(err) <= model.aligned_px or moves >= model.max_submoves:
                phase = "lower"
                hand.steady(t, [0.0, 0.0, -model.lower_speed_m_s])
            else:
                dxy = np.linalg.solve(skew @ image_jacobian(world, p), err) * (1 + rng.uniform(*model.overshoot))
                hand.submove(t, hand.intended(t) + np.array([dxy[0], dxy[1], 0.0]), rng.uniform(*model.submove_s))
                moves += 1
                next_t = world.clock.now() + hand.T + rng.uniform(*model.hesitation_s)
        if contact_kin is None and g.contact:
            contact_kin, contact_px = p.copy(), g.tip_px.copy()
            contact_goal = None if target_m is None else project(world.camera_state, (target_m + world.eye_offset(g.t))[None])[0]
            seen_contact_t = world.clock.now() + rng.uniform(*model.contact_seen_s) + model.reaction_s
        if phase == "lower" and seen_contact_t is not None and world.clock.now() >= seen_contact_t:
            phase, insert_from = "insert", p.copy()
            hand.steady(t, model.insert_speed_m_s * axis)
        if phase == "insert" and seen_puncture_t is None and np.linalg.norm(p - insert_from) > model.give_up_insert_m:
            hand.halt(t)
            phase = "gave up"
            break
        if puncture_kin is None and g.punctured:
            puncture_kin = p.copy()
            release = world.eye.vessels[world.tissue.state.vessel].release_s
            seen_puncture_t = world.clock.now() + release + model.reaction_s
        if phase == "insert" and seen_puncture_t is not None and world.clock.now() >= seen_puncture_t:
            hand.halt(t)
            phase, hold_t = "hold", world.clock.now()
        rcm_max = max(rcm_max, rcm_error_m(p, world.tip_pose.rotation, rcm))
        _drive(world, model, hand(t))
        if last_frame is None or world.clock.now() - last_frame >= 1 / 30 - 1e-9:
            last_frame = world.clock.now()
            rows.append({"t": round(t, 4), "phase": phase, "tip_px": [float(x) for x in g.tip_px],
                         "tip_m": [float(x) for x in p]})
            truth.append(g.as_json())
    for _ in range(int(0.3 / CONTROL_DT)):  # the hand holds still for the injection (tremor goes on)
        _drive(world, model, hand(world.clock.now() - t_start))
    g = world.truth()
    final = world.tip_pose.translation
    aim = np.asarray(goal_px, float) if contact_goal is None else contact_goal
    xy_um = None if contact_px is None else float(np.linalg.norm(contact_px - aim) / g.px_per_mm * 1e3)
    result = {
        "trial": index, "eye_seed": world.scenario.seed, "mode": model.mode, "mpc": False,
        "outcome": {"hold": "hold", "gave up": "aborted"}.get(phase, "timeout"),
        "message": {"hold": "holding for injection",
                    "gave up": f"no puncture seen within {model.give_up_insert_m * 1e6:.0f} um of insertion"}.get(
            phase, f"not finished within {TRIAL_LIMIT_S:.0f} s"),
        "goal_px": [float(x) for x in goal_px], "xy_error_um": xy_um, "rcm_error_max_um": rcm_max * 1e6,
        "duration_s": (hold_t if hold_t is not None else world.clock.now()) - t_start,
        "contact_overshoot_um": None if contact_kin is None or seen_contact_t is None else float(
            np.linalg.norm(_at(rows, seen_contact_t - t_start) - contact_kin) * 1e6),
        "puncture_overshoot_um": None if puncture_kin is None or hold_t is None else [float(x) for x in (final - puncture_kin) * 1e6],
        "in_lumen": g.phase == "lumen", "double_puncture": g.double_punctured_since(damage_before),
        "damage": list(g.damage[damage_before:]), "submovements": moves,
        "sim_s": world.clock.now() - t_start, "wall_s": time.perf_counter() - wall0,
    }
    result["success"] = bool(phase == "hold" and g.phase == "lumen" and not result["double_puncture"] and not result["damage"]
                             and xy_um is not None and xy_um <= SUCCESS_XY_UM)
    result["telemetry"], result["truth"] = rows, truth
    _withdraw(world, model, hand, axis, t_start)
    return result


def _at(rows: list[dict], t: float) -> np.ndarray:
    """The kinematic tip of the frame row nearest ``t`` (s since the trial began)."""
    return np.array(min(rows, key=lambda r: abs(r["t"] - t))["tip_m"])


def _withdraw(world: SimWorld, model: OperatorModel, hand: _Hand, axis: np.ndarray, t_start: float) -> None:
    """Pull the needle 0.5 mm back along its axis for the next site."""
    t = world.clock.now() - t_start
    hand.submove(t, hand.intended(t) - 0.5e-3 * axis, 1.0)
    for _ in range(int(1.2 / CONTROL_DT)):
        _drive(world, model, hand(world.clock.now() - t_start))
    if model.mode == "assisted":
        world.robot.stop()


def for_mode(mode: str, **changes) -> OperatorModel:
    return dataclasses.replace(OperatorModel(mode), **changes)
