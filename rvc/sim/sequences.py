"""Contact sequences rendered by the bench: the needle lowered onto a vein.

Each sequence starts with the tip aligned over a vein at a random height and
lowers it along robot Z at ``speed`` through the SHER's velocity interface
(the paper's lowering step, back to back) until ``past_contact_m`` beyond the
true first contact.  Frames come with the truth recorded when each was
exposed, so a detector's decision on a frame can be scored in micrometres of
travel past the true contact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rvc.config import Scenario
from rvc.sim.datasets import random_scenario
from rvc.sim.scripted import pick_target
from rvc.sim.world import SimWorld
from rvc.types import Frame

LOWER_SPEED = 0.2e-3  # m/s along robot Z


@dataclass
class ContactSequence:
    frames: list[Frame]
    tip_px: np.ndarray  # (T, 2) true tip pixel per frame (for the ROI oracle in evaluations)
    z_m: np.ndarray  # (T,) kinematic tip height per frame
    contact_z_m: float  # kinematic tip height at the true first contact
    contact_index: int  # first frame exposed at or after the true contact
    world_seed: int


def contact_sequence(base: Scenario, seed: int, speed: float = LOWER_SPEED, past_contact_m: float = 120e-6,
                     randomise: bool = True) -> ContactSequence:
    rng = np.random.default_rng(seed)
    scenario = random_scenario(base, rng) if randomise else base.with_seed(seed)
    world = SimWorld(scenario)
    target = pick_target(world, rng, max_dist_m=1.0e-3)
    q = np.zeros(5)
    tip = world.kin.tip_pose(q).translation
    q[:2] += target - tip[:2]
    q[2] += world.eye.surface_z(target) + rng.uniform(120e-6, 400e-6) - tip[2]
    world.place_needle(q)
    frames, px, z, contact_z = [], [], [], None
    last_t = world.clock.now()  # frames exposed before the placement show the old needle
    cmd = np.array([0.0, 0.0, -speed, 0.0, 0.0])
    while True:
        world.robot.command_velocity(cmd)
        world.step(world.frame_period / 2)
        g = world.truth()
        if contact_z is None and g.contact_time is not None:
            contact_z = float(g.kinematic_tip_m[2])
        f = world.camera.grab()
        if f is not None and f.t > last_t:
            last_t = f.t
            gt = world.truth_at(f.t)
            frames.append(f)
            px.append(gt.tip_px)
            z.append(gt.kinematic_tip_m[2])
        if contact_z is not None and g.kinematic_tip_m[2] < contact_z - past_contact_m:
            break
        if world.clock.now() > 30:
            raise RuntimeError(f"seed {seed}: no contact within 30 s of lowering")
    z = np.array(z)
    index = int(np.argmax(z <= contact_z)) if (z <= contact_z).any() else len(z) - 1
    return ContactSequence(frames, np.array(px), z, contact_z, index, scenario.seed)
