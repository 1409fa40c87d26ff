"""Contact and puncture sequences rendered by the bench: the needle lowered onto a vein
(paper: "Detecting Contact between the Needle and the Vein") and then inserted along its
axis until the wall gives (paper: "Cannulation and Detecting Vein Puncture").

Each sequence starts with the tip aligned over a vein at a random height and
lowers it along robot Z through the SHER's velocity interface (the paper's
lowering step, back to back).  A contact sequence stops ``past_contact_m``
beyond the true first contact; a puncture sequence stops a little past the
contact and inserts along the needle axis until a while after the true
puncture.  Frames come with the truth recorded when each was exposed, so a
detector's decision on a frame can be scored in micrometres of travel past the
true event.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rvc.config import Scenario
from rvc.procedure.navigation import ProcedureParams
from rvc.sim.datasets import random_scenario
from rvc.sim.scripted import pick_target
from rvc.sim.world import GroundTruth, SimWorld
from rvc.types import Frame

LOWER_SPEED = 0.2e-3  # m/s along robot Z
INSERT_SPEED = ProcedureParams().insert_speed_m_s  # m/s along the needle axis: the procedure's default
INSERT_TRAVEL_M = 250e-6  # no puncture within this much insertion: a RuntimeError


@dataclass
class ContactSequence:
    frames: list[Frame]
    tip_px: np.ndarray  # (T, 2) true tip pixel per frame (for the ROI oracle in evaluations)
    z_m: np.ndarray  # (T,) kinematic tip height per frame
    contact_z_m: float  # kinematic tip height at the true first contact
    contact_index: int  # first frame exposed at or after the true contact
    world_seed: int


@dataclass
class PunctureSequence:
    """Frames from the start of lowering to ``post`` seconds past the true puncture."""

    frames: list[Frame]
    tip_px: np.ndarray  # (T, 2) true tip pixel per frame
    kinematic_z_m: np.ndarray  # (T,) undeflected tip height per frame (robot travel)
    tip_z_m: np.ndarray  # (T,) true tip height per frame
    punctured: np.ndarray  # (T,) the wall had given when the frame was exposed
    insert_index: int  # first frame exposed after insertion along the needle axis began
    puncture_time: float  # true puncture (s, on the frames' clock)
    puncture_tip_z_m: float  # true tip height when the wall gave
    speed: float  # insertion speed, m/s along the needle axis
    direction: np.ndarray  # (3,) unit insertion direction (world)
    release_s: float  # the punctured vein's release time: short = dramatic pop, long = subtle
    world_seed: int

    @property
    def times(self) -> np.ndarray:
        return np.array([f.t for f in self.frames])


class _Recorder:
    """Steps the world at half the frame period under a joint-velocity command and keeps
    every newly exposed frame with the truth recorded at its exposure."""

    def __init__(self, world: SimWorld, keep: bool = True):
        self.world, self.keep = world, keep
        self.frames: list[Frame] = []
        self.truths: list[GroundTruth] = []
        self._last_t = world.clock.now()  # frames exposed before the placement show the old needle

    def step(self, qd: np.ndarray) -> GroundTruth:
        w = self.world
        w.robot.command_velocity(qd)
        w.step(w.frame_period / 2)
        f = w.camera.grab()
        if f is not None and f.t > self._last_t:
            self._last_t = f.t
            if self.keep:
                self.frames.append(f)
                self.truths.append(w.truth_at(f.t))
        return w.truth()


def _over_vein(base: Scenario, seed: int, randomise: bool) -> tuple[np.random.Generator, int, SimWorld]:
    """A (randomised) world with the tip at rest over a vein, 120-400 um above its surface."""
    rng = np.random.default_rng(seed)
    scenario = random_scenario(base, rng) if randomise else base.with_seed(seed)
    world = SimWorld(scenario)
    target = pick_target(world, rng, max_dist_m=1.0e-3)
    q = np.zeros(5)
    tip = world.kin.tip_pose(q).translation
    q[:2] += target - tip[:2]
    q[2] += world.eye.surface_z(target) + rng.uniform(120e-6, 400e-6) - tip[2]
    world.place_needle(q)
    return rng, scenario.seed, world


def _lower(rec: _Recorder, speed: float, past_contact_m: float, seed: int) -> float:
    """Lower along robot Z until ``past_contact_m`` beyond the true first contact; its kinematic height."""
    cmd = np.array([0.0, 0.0, -speed, 0.0, 0.0])
    contact_z = None
    while True:
        g = rec.step(cmd)
        if contact_z is None and g.contact_time is not None:
            contact_z = float(g.kinematic_tip_m[2])
        if contact_z is not None and g.kinematic_tip_m[2] < contact_z - past_contact_m:
            return contact_z
        if rec.world.clock.now() > 30:
            raise RuntimeError(f"seed {seed}: no contact within 30 s of lowering")


def contact_sequence(base: Scenario, seed: int, speed: float = LOWER_SPEED, past_contact_m: float = 120e-6,
                     randomise: bool = True) -> ContactSequence:
    _, world_seed, world = _over_vein(base, seed, randomise)
    rec = _Recorder(world)
    contact_z = _lower(rec, speed, past_contact_m, seed)
    z = np.array([g.kinematic_tip_m[2] for g in rec.truths])
    index = int(np.argmax(z <= contact_z)) if (z <= contact_z).any() else len(z) - 1
    return ContactSequence(rec.frames, np.array([g.tip_px for g in rec.truths]), z, contact_z, index, world_seed)


def puncture_sequence(base: Scenario, seed: int, speed: float = INSERT_SPEED, randomise: bool = True,
                      post_s: tuple[float, float] = (0.3, 1.0)) -> PunctureSequence:
    """Lower onto a vein to its true first contact (+ 0-20 um), then insert along the
    needle axis at ``speed`` (m/s) until a random ``post_s`` seconds past the true
    puncture.  RuntimeError ('no puncture') when the wall does not give (the tip is on
    bare retina or an artery, or travels INSERT_TRAVEL_M without a puncture)."""
    if not 0 < speed <= 2e-3:
        raise ValueError(f"insertion speed must be in (0, 2e-3] m/s, got {speed!r}")
    rng, world_seed, world = _over_vein(base, seed, randomise)
    rec = _Recorder(world)
    _lower(rec, LOWER_SPEED, float(rng.uniform(0, 20e-6)), seed)
    insert_index = len(rec.frames)
    direction = world.tip_pose.rotation[:, 2].copy()
    cmd = np.r_[speed * direction, 0.0, 0.0]
    start, post = world.clock.now(), float(rng.uniform(*post_s))
    while True:
        g = rec.step(cmd)
        if g.punctured and rec.frames[-1].t >= g.puncture_time + post:  # frame (exposure) time
            break
        if not g.punctured and (g.damage or (g.t - start) * speed > INSERT_TRAVEL_M):
            raise RuntimeError(f"seed {seed}: no puncture ({', '.join(g.damage) or 'the wall did not give'})")
    vein = world.eye.vessels[world.tissue.state.vessel]
    return PunctureSequence(
        frames=rec.frames, tip_px=np.array([x.tip_px for x in rec.truths]),
        kinematic_z_m=np.array([x.kinematic_tip_m[2] for x in rec.truths]),
        tip_z_m=np.array([x.tip_m[2] for x in rec.truths]), punctured=np.array([x.punctured for x in rec.truths]),
        insert_index=insert_index, puncture_time=float(g.puncture_time), puncture_tip_z_m=float(g.puncture_tip_m[2]),
        speed=speed, direction=direction, release_s=float(vein.release_s), world_seed=world_seed)


def write_puncture_set(base: Scenario, out: Path, n: int, seeds: range, start: int = 0,
                       speed_range: tuple[float, float] = (0.05e-3, 0.3e-3), jitter_px: float = 3.0,
                       progress=None, log=print) -> Path:
    """Render ``n`` puncture events to ``out/event_<seed>.npz`` (paper: ~200 training and 50 test events).

    Each holds the 30 Hz 224 x 224 crops (uint8) around the true tip pixel plus a
    per-event offset and per-frame jitter of a few px (the run-time crop follows the
    detected tip), their times, the puncture time and the event's facts.  Insertion
    speeds are drawn from ``speed_range``; worlds with no puncture are skipped.  Files are
    named by seed, so writers on disjoint parts of ``seeds`` can share a folder.
    """
    from rvc.perception.puncture_net import crop_around  # the crop the run-time detector takes

    out.mkdir(parents=True, exist_ok=True)
    made, k = 0, start
    while made < n:
        seed = seeds[k]
        k += 1
        rng = np.random.default_rng([seed, 0x9C])
        try:
            seq = puncture_sequence(base, seed, speed=float(rng.uniform(*speed_range)))
        except RuntimeError as e:
            log(f"skipped: {e}")
            continue
        centres = seq.tip_px + rng.uniform(-jitter_px, jitter_px, 2) + rng.normal(0, jitter_px / 3, seq.tip_px.shape)
        np.savez_compressed(
            out / f"event_{seed}.npz", crops=np.stack([crop_around(f.image, c) for f, c in zip(seq.frames, centres)]),
            t=seq.times, puncture_time=seq.puncture_time, insert_index=seq.insert_index, speed=seq.speed,
            direction=seq.direction, release_s=seq.release_s, seed=seed, world_seed=seq.world_seed)
        made += 1
        if progress:
            progress(made, n)
    return out
