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
from rvc.sim.microscope import project
from rvc.sim.scripted import pick_target
from rvc.sim.world import GroundTruth, SimWorld
from rvc.types import Frame

# m/s along robot Z: the speed the contact and puncture data of the shipped cards were lowered at (the procedure's
# default until session 39; it now lowers at 0.1 mm/s)
LOWER_SPEED = 0.2e-3
INSERT_SPEED = ProcedureParams().insert_speed_m_s  # m/s along the needle axis: the procedure's default
INSERT_TRAVEL_M = 250e-6  # no puncture within this much insertion: a RuntimeError
KEEP_BEFORE_S = 1.5  # a written event keeps its frames from this long before the insertion on


@dataclass
class ContactSequence:
    frames: list[Frame]
    tip_px: np.ndarray  # (T, 2) true tip pixel per frame (for the ROI oracle in evaluations)
    z_m: np.ndarray  # (T,) kinematic tip height per frame
    contact_z_m: float  # kinematic tip height at the true first contact
    contact_index: int  # first frame exposed at or after the true contact
    world_seed: int
    heading_px: np.ndarray  # (2,) unit image direction the needle points in (the tip-slide cue's across test)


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


def _lower_to(rec: _Recorder, z_stop: float, seed: int) -> None:
    """Lower along robot Z until the kinematic tip is at ``z_stop`` (above the surface: no contact)."""
    cmd = np.array([0.0, 0.0, -LOWER_SPEED, 0.0, 0.0])
    while rec.world.tip_pose.translation[2] > z_stop:
        g = rec.step(cmd)
        if g.contact_time is not None:
            raise RuntimeError(f"seed {seed}: the tip touched tissue above the planned stop")
        if rec.world.clock.now() > 30:
            raise RuntimeError(f"seed {seed}: not lowered to the stop within 30 s")


def contact_sequence(base: Scenario, seed: int, speed: float = LOWER_SPEED, past_contact_m: float = 120e-6,
                     randomise: bool = True) -> ContactSequence:
    _, world_seed, world = _over_vein(base, seed, randomise)
    rec = _Recorder(world)
    contact_z = _lower(rec, speed, past_contact_m, seed)
    z = np.array([g.kinematic_tip_m[2] for g in rec.truths])
    index = int(np.argmax(z <= contact_z)) if (z <= contact_z).any() else len(z) - 1
    pose = world.tip_pose
    ends = project(world.camera_state, np.array([pose.translation, pose.translation + 1e-3 * pose.rotation[:, 2]]))
    heading = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
    return ContactSequence(rec.frames, np.array([g.tip_px for g in rec.truths]), z, contact_z, index, world_seed,
                           heading)


def _off_vein(world: SimWorld, rng: np.random.Generator, target: np.ndarray) -> np.ndarray | None:
    """A point of bare retina 60-160 um beside the vein at ``target``, clear of every vessel by 40 um."""
    heading = world.tip_pose.rotation[:2, 2] / np.linalg.norm(world.tip_pose.rotation[:2, 2])
    side = np.array([-heading[1], heading[0]])
    for _ in range(20):
        xy = target + side * rng.choice([-1.0, 1.0]) * rng.uniform(60e-6, 160e-6) + heading * rng.uniform(-100e-6, 100e-6)
        hit = world.eye.nearest_vessel(xy)
        if hit is None or hit.distance > hit.radius + 40e-6:
            return xy
    return None


def puncture_sequence(base: Scenario, seed: int, speed: float = INSERT_SPEED, randomise: bool = True,
                      post_s: tuple[float, float] = (0.3, 1.0), approach_m: tuple[float, float] = (0.0, 20e-6),
                      off_vein: bool = False, travel_m: tuple[float, float] = (80e-6, 160e-6)) -> PunctureSequence:
    """Lower onto a vein to ``approach_m`` (drawn from the range) past its true first contact,
    then insert along the needle axis at ``speed`` (m/s) until a random ``post_s`` seconds past
    the true puncture.  A negative approach stops the lowering that far *above* the surface, so
    the insertion starts in free space, as after a contact declared early at run time; a
    positive one past 20 um is a lowering that pressed on before the contact was seen.
    ``off_vein``: the same on bare retina beside the vein, inserted ``travel_m`` (drawn) without
    a puncture: a negative sequence (``puncture_time`` inf), the kind of insertion a detector must
    not fire on however long it lasts.  RuntimeError ('no puncture') when a vein's wall does not
    give (the tip met bare retina or an artery, or travelled INSERT_TRAVEL_M)."""
    if not 0 < speed <= 2e-3:
        raise ValueError(f"insertion speed must be in (0, 2e-3] m/s, got {speed!r}")
    rng, world_seed, world = _over_vein(base, seed, randomise)
    if off_vein:
        xy = _off_vein(world, rng, world.tip_pose.translation[:2])
        if xy is None:
            raise RuntimeError(f"seed {seed}: no bare retina beside the vein")
        q = world.robot.q_true.copy()
        q[:2] += xy - world.tip_pose.translation[:2]
        world.place_needle(q)
    rec = _Recorder(world)
    approach = float(rng.uniform(*approach_m))
    if approach >= 0:
        _lower(rec, LOWER_SPEED, approach, seed)
    else:
        _lower_to(rec, world.eye.surface_z(world.tip_pose.translation[:2]) - approach, seed)
    insert_index = len(rec.frames)
    direction = world.tip_pose.rotation[:, 2].copy()
    cmd = np.r_[speed * direction, 0.0, 0.0]
    start, post = world.clock.now(), float(rng.uniform(*post_s))
    travel = float(rng.uniform(*travel_m))
    while True:
        g = rec.step(cmd)
        if off_vein:
            if g.punctured:
                raise RuntimeError(f"seed {seed}: the off-vein insertion met a vein")
            if (g.t - start) * speed >= travel:
                break
            continue
        if g.punctured and rec.frames[-1].t >= g.puncture_time + post:  # frame (exposure) time
            break
        if not g.punctured and (g.damage or (g.t - start) * speed > INSERT_TRAVEL_M):
            raise RuntimeError(f"seed {seed}: no puncture ({', '.join(g.damage) or 'the wall did not give'})")
    vessel = world.tissue.state.vessel
    return PunctureSequence(
        frames=rec.frames, tip_px=np.array([x.tip_px for x in rec.truths]),
        kinematic_z_m=np.array([x.kinematic_tip_m[2] for x in rec.truths]),
        tip_z_m=np.array([x.tip_m[2] for x in rec.truths]), punctured=np.array([x.punctured for x in rec.truths]),
        insert_index=insert_index, puncture_time=np.inf if off_vein else float(g.puncture_time),
        puncture_tip_z_m=np.nan if off_vein else float(g.puncture_tip_m[2]),
        speed=speed, direction=direction,
        release_s=float(world.eye.vessels[vessel].release_s) if vessel >= 0 and not off_vein else np.nan,
        world_seed=world_seed)


def write_puncture_set(base: Scenario, out: Path, n: int, seeds: range, start: int = 0,
                       speed_range: tuple[float, float] = (0.05e-3, 0.3e-3), jitter_px: float = 3.0,
                       approach_m: tuple[float, float] = (0.0, 20e-6), off_vein_share: float = 0.0,
                       progress=None, log=print) -> Path:
    """Render ``n`` puncture events to ``out/event_<seed>.npz`` (paper: ~200 training and 50 test events).

    Each holds the 30 Hz 224 x 224 crops (uint8) around the true tip pixel plus a
    per-event offset and per-frame jitter of a few px (the run-time crop follows the
    detected tip), their times, the puncture time (inf for an off-vein negative) and the
    event's facts, from KEEP_BEFORE_S before the insertion on (training clips start at most
    a second before it).  Insertion speeds are drawn from ``speed_range``, the lowering's stop
    from ``approach_m`` (:func:`puncture_sequence`); a share ``off_vein_share`` of the events
    are negatives on bare retina; worlds with no puncture are skipped.  Files are named by
    seed, so writers on disjoint parts of ``seeds`` can share a folder.
    """
    from rvc.perception.puncture_net import crop_around  # the crop the run-time detector takes

    if not 0.0 <= off_vein_share <= 1.0:
        raise ValueError(f"off_vein_share must be in [0, 1], got {off_vein_share!r}")
    out.mkdir(parents=True, exist_ok=True)
    made, k = 0, start
    while made < n:
        seed = seeds[k]
        k += 1
        rng = np.random.default_rng([seed, 0x9C])
        try:
            seq = puncture_sequence(base, seed, speed=float(rng.uniform(*speed_range)), approach_m=approach_m,
                                    off_vein=bool(rng.uniform() < off_vein_share))
        except RuntimeError as e:
            log(f"skipped: {e}")
            continue
        first = int(np.searchsorted(seq.times, seq.times[seq.insert_index] - KEEP_BEFORE_S - 1e-9))
        centres = seq.tip_px + rng.uniform(-jitter_px, jitter_px, 2) + rng.normal(0, jitter_px / 3, seq.tip_px.shape)
        np.savez_compressed(
            out / f"event_{seed}.npz",
            crops=np.stack([crop_around(f.image, c) for f, c in zip(seq.frames[first:], centres[first:])]),
            t=seq.times[first:], puncture_time=seq.puncture_time, insert_index=seq.insert_index - first,
            speed=seq.speed, direction=seq.direction, release_s=seq.release_s, seed=seed, world_seed=seq.world_seed)
        made += 1
        if progress:
            progress(made, n)
    return out
