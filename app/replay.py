"""Replay of a recording in the console (issue 6, part 5; issue 7, part 6): ``rvc console
--replay D``, D a procedure recorded by the console (:mod:`rvc.procedure.recording`, also
one cut short by a crash) or a campaign's ``D/recordings/trial_NN.json``.

:class:`ReplayController` stands in for the live :class:`~app.controller.Controller`:
it plays the recording's video (when there is one) at the camera rate with the recorded telemetry (tip, goal, phase, NCC, puncture
probability, RCM error, joints) and the ground truth, in a loop, and shows the eye the
trial was run on in the 3D view.  Nothing can be controlled: every operator action is
refused with a message, and nothing moves.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from app.controller import PROCEDURE, Snapshot, SnapshotThread
from rvc.config import Scenario
from rvc.procedure.navigation import Phase, ProcedureParams, rcm_from_tip
from rvc.procedure.recording import RecordingError, open_recording
from rvc.sim.world import SimWorld

FRAME_S = 1 / 30
PROCEDURE_NAMES = {p.value for p in PROCEDURE}
PAUSE_S = 2.0  # on the last frame before the replay starts again


class ReplayController(SnapshotThread):
    """Plays a recording as the console's snapshots (same reader API as the live controller)."""

    def __init__(self, scenario: Scenario, recording: Path):
        rec = open_recording(recording)
        self.label = rec.meta.get("label") or f"the procedure of {rec.meta.get('started', '?')}"
        if not rec.rows:
            raise RecordingError(f"{recording}: the recording has no frames")
        self.world = SimWorld(scenario.with_seed(int(rec.meta.get("seed", scenario.seed))))
        self.rows, self.truth, self.frames = rec.rows, rec.truth, rec.frames
        self.min_tip_confidence = ProcedureParams().min_tip_confidence
        self.gamma = ProcedureParams().gamma
        self.puncture_stops = None  # not recorded
        self._seq = 0
        self._rcm = self._rcm_point()
        active = [r["phase"] in PROCEDURE_NAMES for r in self.rows]
        self._trail_until = np.cumsum(active)  # how many trail points up to each frame
        self._trail = np.array([r["tip_m"] for r, a in zip(self.rows, active) if a]).reshape(-1, 3)
        rcm = [r.get("rcm_error_um") for r in self.rows]
        self._rcm_max = list(np.maximum.accumulate([-np.inf if x is None else x for x in rcm]))
        self._events = [(r["t"], r["event"], r["message"]) for r in self.rows if r.get("event")]
        self._events_until = np.cumsum([bool(r.get("event")) for r in self.rows])
        self._started = next((r["t"] for r in self.rows if r.get("event") == "start"), None)
        self._init_thread("rvc-replay", self._make(0))

    def _rcm_point(self) -> np.ndarray | None:
        """The RCM point as the loop set it at Start: 2 cm up the tool axis from the tip."""
        row = next((r for r in self.rows if r["phase"] in PROCEDURE_NAMES), None)
        if row is None:
            return None
        pose = self.world.kin.tip_pose(np.asarray(row["q"], float))
        return rcm_from_tip(pose.translation, pose.rotation[:, 2], ProcedureParams())

    def _make(self, i: int) -> Snapshot:
        r = self.rows[i]
        q = np.asarray(r["q"], float)
        pose = self.world.kin.tip_pose(q)
        pts, _ = self.world.kin.needle_centerline(q)
        rcm_max = self._rcm_max[i]
        self._seq += 1
        return Snapshot(
            seq=self._seq, image=self.frames[i] if i < len(self.frames) else None, record=r, phase=Phase(r["phase"]),
            message=f"replay of {self.label}: {r['message']}", goal_px=tuple(r["goal_px"]) if r.get("goal_px") else None,
            rcm_m=self._rcm, tool_axis=pose.rotation[:, 2].copy(), plan_p=None, q=q, needle=pts,
            trail=self._trail[: self._trail_until[i]], sim_t=r["t"],
            elapsed_s=None if self._started is None else r["t"] - self._started, rtf=1.0,
            rcm_max_um=None if not np.isfinite(rcm_max) else float(rcm_max), jacobian_change=None,
            truth_phase=self.truth[i]["phase"] if i < len(self.truth) else "",
            events=tuple(self._events[: self._events_until[i]]))

    def _run(self) -> None:
        while not self._stop.is_set():
            for i in range(len(self.rows)):
                if self._stop.is_set():
                    return
                self._set_snapshot(self._make(i))
                time.sleep(FRAME_S)
            self._stop.wait(PAUSE_S)

    # ------------------------------------------- operator actions: none in a replay
    def _refuse(self, *_args) -> None:
        raise ValueError("this is a replay of a recording: nothing can be controlled")

    set_goal = set_rcm = new_eye = jog = _refuse

    def request(self, name: str) -> None:
        """Stop requests (a controlling tab closing) are fine: nothing moves; the rest are refused."""
        if name not in ("stop", "estop"):
            self._refuse()

    def estop(self) -> None:
        """Nothing moves in a replay: the E-stop has nothing to stop."""
