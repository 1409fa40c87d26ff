"""Tip images from the procedure itself (hard examples for the tip network, models/tip_net.md).

The tip sets of :mod:`rvc.sim.datasets` place the needle at random; the tracker fails where a
procedure takes it (over the target vein, at its junctions, blurred as it descends, pressing).
This runs the autonomous procedure, shipped networks and all, back to back on eyes that no
campaign uses (numbers from :data:`PROCEDURE_EYES`, seeds the default scenario's plus those) and
keeps every ``every``-th processed frame and every frame on which the tracker missed the true tip
by more than ``miss_px``, labelled with the true tip pixel.  Written in the format of
:func:`rvc.sim.datasets.write_tip_set`, so ``rvc train tip`` reads it.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from rvc.config import Scenario
from rvc.sim.datasets import EDGE_PX
from rvc.trials.campaign import real_detectors, run_eye

PROCEDURE_EYES = range(20_000, 30_000)  # campaigns use eyes 0-7 (+ spares 100x), fault campaigns 100-103 (+ 110x)


def write_procedure_tip_set(scenario: Scenario, out: Path, eyes: int, per_eye: int = 6, start: int = 0,
                            every: int = 4, miss_px: float = 4.0, progress=None, detectors=real_detectors,
                            phases: frozenset[str] | None = None) -> Path:
    """Run ``per_eye`` procedures on each of ``eyes`` eyes from ``PROCEDURE_EYES[start]`` (the first half
    of each eye's without MPC, as in the paper) and write the kept frames to ``out``; with ``phases``, only
    frames of those navigation phases (the free-space network is trained without the insertion's frames:
    the tip-retreat puncture cue needs a tracker that loses the tip in the blood, models/tip_net.md)."""
    out.mkdir(parents=True, exist_ok=True)
    kept = [0, 0]  # frames, of which tracker misses

    with open(out / "labels.jsonl", "w") as f:
        def keep(world, lp) -> None:
            frame, rec = lp.last_frame, lp.records[-1] if lp.records else None
            if frame is None or rec is None or rec["t"] != frame.t or (phases is not None and rec["phase"] not in phases):
                return
            truth = world.truth_at(frame.t)
            u, v = truth.tip_px
            if not (EDGE_PX <= u < 640 - EDGE_PX and EDGE_PX <= v < 480 - EDGE_PX):
                return
            est = rec["tip_px"]
            miss = float(np.hypot(est[0] - u, est[1] - v)) if est is not None else float("inf")
            n = len(lp.records)
            if n % every and miss <= miss_px:
                return
            name = f"img_{kept[0]:05d}.png"
            cv2.imwrite(str(out / name), cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
            tip = truth.tip_m
            f.write(json.dumps({"file": name, "u": float(u), "v": float(v), "world_seed": world.scenario.seed,
                                "phase": rec["phase"], "tracker_miss_px": None if np.isinf(miss) else miss,
                                "height_um": float(tip[2] - world.eye.surface_z(tip[:2])) * 1e6}) + "\n")
            kept[0] += 1
            kept[1] += miss > miss_px

        for k in range(eyes):
            run_eye(scenario, PROCEDURE_EYES[start + k], per_eye, mpc_from=PROCEDURE_EYES[start + k] * per_eye
                    + per_eye // 2, detectors=detectors, on_frame=keep)
            f.flush()
            if progress:
                progress(k + 1, eyes, kept[0], kept[1])
    return out
