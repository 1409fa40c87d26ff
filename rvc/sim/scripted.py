"""A scripted needle path through every phase, for ``rvc render`` and datasets.

The script is part of the bench, not the controller: it may read ground truth.
It picks a vein near the view centre that runs roughly along the needle's
heading (as a surgeon would pick a target), then drives the SHER stages
through its velocity interface: approach high above the retina, lower onto
the vein, press, insert along the needle axis until the wall gives, and keep
going until the far wall is punctured.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from rvc.sim.eye import VEIN
from rvc.sim.world import SimWorld

APPROACH_SPEED = 0.6e-3  # m/s
LOWER_SPEED = 0.35e-3
INSERT_SPEED = 0.12e-3
PRESS_M = 30e-6  # press after the true contact before inserting
PAUSE_S = 0.4
STANDARD_FRAMES = 300  # the script's length at its natural speed


def pick_target(world: SimWorld, rng: np.random.Generator, max_dist_m: float = 1.2e-3) -> np.ndarray:
    """A vein centreline point near the view centre, aligned with the needle heading."""
    heading = world.tip_pose.rotation[:2, 2]
    heading = heading / np.linalg.norm(heading)
    view = world.camera_state.center_w[:2]
    best = []
    for v in world.eye.vessels:
        if v.kind != VEIN:
            continue
        tang = np.gradient(v.xy, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        ok = (np.linalg.norm(v.xy - view, axis=1) < max_dist_m) & (np.abs(tang @ heading) > 0.8)
        best.extend(v.xy[ok])
    if not best:  # no aligned vein in reach: take the nearest vein point of any direction
        for v in world.eye.vessels:
            if v.kind == VEIN:
                best.extend(v.xy[np.linalg.norm(v.xy - view, axis=1) < max_dist_m])
    if not best:
        raise RuntimeError(f"world seed {world.scenario.seed}: no vein within reach of the view centre")
    return np.asarray(best[int(rng.integers(len(best)))])


class ScriptedPath:
    """Velocity commands for the stages, phase by phase, reading the world's truth."""

    def __init__(self, world: SimWorld, target_xy: np.ndarray, speedup: float = 1.0):
        self.world = world
        self.target_xy = np.asarray(target_xy, float)
        self.speedup = speedup
        self.phase = "approach"
        self._pause_until = None
        self._press_z = None

    def command(self) -> np.ndarray:
        w, k = self.world, self.speedup
        tip = w.tip_pose.translation
        axis = w.tip_pose.rotation[:, 2]
        truth = w.tissue.state
        v = np.zeros(3)
        if self.phase == "approach":
            err = self.target_xy - tip[:2]
            if np.linalg.norm(err) < 3e-6:
                self.phase = "lower"
            else:
                v[:2] = _toward(err, APPROACH_SPEED * k)
        if self.phase == "lower":
            if truth.contact_time is not None and self._press_z is None:
                self._press_z = tip[2] - PRESS_M
            if self._press_z is not None and tip[2] <= self._press_z + 1e-6:
                self.phase, self._pause_until = "press", w.clock.now() + PAUSE_S / k
            else:
                v[2] = -LOWER_SPEED * k
        if self.phase == "press":
            if w.clock.now() >= self._pause_until:
                self.phase = "insert"
        if self.phase == "insert":
            v = axis * INSERT_SPEED * k
        qd = np.zeros(5)
        qd[:3] = v
        return qd


def _toward(err: np.ndarray, speed: float) -> np.ndarray:
    dist = np.linalg.norm(err)
    return err / dist * min(speed, 4.0 * dist)  # slow down within the last 0.25 s


def render_sequence(world: SimWorld, frames: int, out: Path, seed: int = 0) -> list[dict]:
    """Render ``frames`` frames of the scripted path to ``out`` (PNG + truth.jsonl)."""
    if frames < 1:
        raise ValueError(f"--frames must be at least 1, got {frames}")
    out.mkdir(parents=True, exist_ok=True)
    target = pick_target(world, np.random.default_rng([world.scenario.seed, seed]))
    script = ScriptedPath(world, target, speedup=max(1.0, STANDARD_FRAMES / frames))
    lines, last_t = [], -1.0
    with open(out / "truth.jsonl", "w") as f:
        for i in range(frames):
            frame = world.camera.grab()
            while frame is None or frame.t <= last_t:
                world.robot.command_velocity(script.command())
                world.step(world.frame_period / 4)
                frame = world.camera.grab()
            truth = world.truth_at(frame.t)
            row = {**truth.as_json(), "frame": i, "script_phase": script.phase}
            cv2.imwrite(str(out / f"frame_{i:04d}.png"), cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
            f.write(json.dumps(row) + "\n")
            lines.append(row)
            last_t = frame.t
    return lines
