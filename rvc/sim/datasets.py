"""Training and held-out data rendered by the simulator, labelled from its ground truth.

The bench makes the data; the networks that learn from it never import the
simulator (only this module, and the training commands, do).  Scenarios are
randomised over what the paper's bench varied (tilt, rotation, magnification,
illumination, vessel layouts and sizes) and the needle is placed at heights
from far out of focus to pressing on the tissue.  Training and held-out sets
use disjoint seed ranges (:data:`TRAIN_SEEDS`, :data:`HELDOUT_SEEDS`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np

from rvc.config import Scenario
from rvc.sim.eye import VEIN
from rvc.sim.microscope import project
from rvc.sim.world import SimWorld

TRAIN_SEEDS = range(10_000, 20_000)
HELDOUT_SEEDS = range(900_000, 910_000)
EDGE_PX = 6  # labelled tips keep this far from the image border


def random_scenario(base: Scenario, rng: np.random.Generator) -> Scenario:
    """``base`` with the world seed, anatomy, optics and light drawn at random."""
    lo = rng.uniform(60, 95)
    eye = dataclasses.replace(base.eye, vein_diameter_um=(lo, lo + rng.uniform(10, 40)), n_veins=int(rng.integers(2, 5)),
                              n_arteries=int(rng.integers(1, 4)))
    mic = dataclasses.replace(
        base.microscope,
        px_per_mm=rng.uniform(100, 190), tilt_deg=rng.uniform(0, 8), tilt_azimuth_deg=rng.uniform(-180, 180),
        rotation_deg=rng.uniform(-180, 180), vignette=rng.uniform(0.2, 0.8), light_motion_um=rng.uniform(100, 800),
        light_elevation_deg=rng.uniform(35, 80), light_azimuth_deg=rng.uniform(-180, 180),
        noise_sigma=rng.uniform(1, 5), jpeg_quality=int(rng.integers(60, 96)), blur_um_per_px=rng.uniform(150, 300),
        focus_offset_um=rng.uniform(-80, 80),
    )
    return dataclasses.replace(base, seed=int(rng.integers(0, 2**31 - 1)), eye=eye, microscope=mic, faults=())


def random_needle_joints(world: SimWorld, rng: np.random.Generator, vein_share: float = 0.0,
                         junction_share: float = 0.0, heights_um: tuple[float, float] | None = None) -> np.ndarray:
    """Joints that put the tip somewhere over the field, from high above to pressing.

    With probability ``vein_share`` the tip is put where a procedure puts it instead: within
    two radii across and 0.2 mm along the needle's heading from a vein that runs along it (the sites
    :func:`rvc.trials.campaign.simulated_click` picks), where a thin needle over a dark vein
    is hardest to see; of those, a ``junction_share`` near where that vein meets another vessel
    (:meth:`rvc.sim.eye.Eye.vein_junctions_along`).  The tip's height over the tissue is drawn from four bands
    (pressing up to 60 um in, 0-150 um, 150-600 um, 0.6-1.6 mm up), or uniformly from ``heights_um`` (LO, HI)."""
    q = np.zeros(5)
    q[3:] = np.deg2rad(rng.uniform(-12, 12, 2))
    pose = world.kin.tip_pose(q)  # with the stages at zero
    xy = world.camera_state.center_w[:2] + rng.uniform(-2.2e-3, 2.2e-3, 2)
    if vein_share > 0 and rng.uniform() < vein_share:
        heading = pose.rotation[:2, 2] / np.linalg.norm(pose.rotation[:2, 2])
        points, radii = world.eye.vein_points_along(heading)
        if junction_share > 0 and rng.uniform() < junction_share:
            near, near_r = world.eye.vein_junctions_along(heading)
            if len(near):
                points, radii = near, near_r
        if len(points):
            k = int(rng.integers(len(points)))
            across = np.array([-heading[1], heading[0]])
            xy = points[k] + rng.uniform(-2, 2) * radii[k] * across + rng.uniform(-0.2e-3, 0.2e-3) * heading
    q[:2] = xy - pose.translation[:2]
    if heights_um is None:
        band = rng.choice(4, p=[0.1, 0.4, 0.3, 0.2])
        height = [rng.uniform(-60e-6, 0), rng.uniform(0, 150e-6), rng.uniform(150e-6, 600e-6), rng.uniform(600e-6, 1.6e-3)][band]
    else:
        height = 1e-6 * rng.uniform(*heights_um)
    tip = world.kin.tip_pose(q).translation
    q[2] += world.eye.surface_z(tip[:2]) + height - tip[2]
    return q


def shadow_direction_px(world: SimWorld, point: np.ndarray) -> list[float]:
    """Unit image direction from ``point`` toward its shadow: away from the light, along which the
    renderer casts it (:mod:`rvc.sim.microscope`), as the microscope sees it."""
    p = np.asarray(point, float)
    d = np.diff(project(world.camera_state, np.stack([p, p - 1e-4 * world.renderer.light_dir])), axis=0)[0]
    return [float(x) for x in d / np.linalg.norm(d)]


def tip_samples(base: Scenario, n: int, seeds: range, start: int = 0, per_world: int = 30, vein_share: float = 0.0,
                junction_share: float = 0.0, heights_um: tuple[float, float] | None = None):
    """Yield ``n`` (image RGB uint8, tip (u, v), meta) samples; worlds from ``seeds[start:]``;
    ``vein_share``, ``junction_share``, ``heights_um``: see :func:`random_needle_joints`."""
    made, k = 0, start
    while made < n:
        rng = np.random.default_rng(seeds[k])
        k += 1
        world = SimWorld(random_scenario(base, rng))
        for _ in range(per_world):
            if made >= n:
                break
            world.place_needle(random_needle_joints(world, rng, vein_share, junction_share, heights_um))
            t = float(rng.uniform(0, 60))
            scene = world.render_scene(t)
            tip = world.tissue.state.tip
            u, v = project(world.camera_state, tip[None])[0]
            if not (EDGE_PX <= u < 640 - EDGE_PX and EDGE_PX <= v < 480 - EDGE_PX):
                continue
            image = world.renderer.render(scene, world.camera_state)
            height = float(tip[2] - world.eye.surface_z(tip[:2]))
            hit = world.eye.nearest_vessel(tip[:2])
            yield image, (float(u), float(v)), {"world_seed": seeds[k - 1], "height_um": height * 1e6,
                                                  "contact": world.tissue.state.phase != "free",
                                                  "over_vein": bool(hit is not None and hit.distance < hit.radius
                                                                    and world.eye.vessels[hit.index].kind == VEIN),
                                                  "shadow_dir_px": shadow_direction_px(world, tip)}
            made += 1


def write_tip_set(base: Scenario, out: Path, n: int, seeds: range, start: int = 0, progress=None,
                  vein_share: float = 0.0, junction_share: float = 0.0,
                  heights_um: tuple[float, float] | None = None) -> Path:
    """Render a tip set to ``out``: ``img_NNNNN.png`` and ``labels.jsonl``."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "labels.jsonl", "w") as f:
        for i, (image, (u, v), meta) in enumerate(tip_samples(base, n, seeds, start, vein_share=vein_share,
                                                              junction_share=junction_share, heights_um=heights_um)):
            name = f"img_{i:05d}.png"
            cv2.imwrite(str(out / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            f.write(json.dumps({"file": name, "u": u, "v": v, **meta}) + "\n")
            if progress:
                progress(i + 1, n)
    return out
