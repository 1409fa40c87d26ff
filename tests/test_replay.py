"""Replay of a recorded trial in the console (app/replay.py): snapshots from the recording's
video and telemetry, the eye it ran on, nothing controllable, clear errors for bad files."""

import json

import cv2
import numpy as np
import pytest

from app.replay import ReplayController
from rvc.procedure.recording import RecordingError as ReplayError
from rvc.config import load_scenario
from rvc.robot.kinematics import SherKinematics


def _recording(tmp_path, n=4, video=True):
    kin = SherKinematics()
    q = np.zeros(5)
    rows = []
    for i in range(n):
        phase = "ready" if i == 0 else "align"
        q = q + np.array([1e-5, 0, 0, 0, 0])
        rows.append({"t": i / 30, "phase": phase, "event": "start" if i == 1 else None, "message": "",
                     "q": q.tolist(), "tip_m": kin.tip_pose(q).translation.tolist(), "tip_px": [300.0 + i, 240.0],
                     "tip_confidence": 0.9, "goal_px": [320.0, 240.0], "rcm_error_um": None if i == 0 else 0.5 * i})
    folder = tmp_path / "campaign"
    (folder / "recordings").mkdir(parents=True)
    (folder / "trials.jsonl").write_text(json.dumps({"trial": 0, "eye_seed": 7}) + "\n")
    path = folder / "recordings" / "trial_00.json"
    path.write_text(json.dumps({"trial": 0, "telemetry": rows, "truth": [{"phase": "free"}] * n}))
    if video:
        w = cv2.VideoWriter(str(path.with_suffix(".mp4")), cv2.VideoWriter_fourcc(*"mp4v"), 30, (640, 480))
        for i in range(n):
            w.write(np.full((480, 640, 3), 40 * i, np.uint8))
        w.release()
    return path


def test_replay_plays_the_video_with_its_telemetry_and_eye(tmp_path):
    r = ReplayController(load_scenario(None), _recording(tmp_path))
    assert r.world.scenario.seed == 7 and len(r.frames) == 4
    snaps = [r._make(i) for i in range(4)]
    assert snaps[0].image.shape == (480, 640, 3) and snaps[3].image.mean() > snaps[1].image.mean()
    assert snaps[3].phase.value == "align" and snaps[3].rcm_max_um == pytest.approx(1.5)
    assert len(snaps[3].trail) == 3 and [e[1] for e in snaps[3].events] == ["start"]
    assert snaps[3].rcm_m is not None
    with pytest.raises(ValueError, match="replay"):
        r.set_goal(1.0, 2.0)
    with pytest.raises(ValueError, match="replay"):
        r.request("start")
    r.request("stop")  # a controlling tab closing: fine, nothing moves
    r.estop()


def test_replay_without_video_and_bad_files(tmp_path):
    r = ReplayController(load_scenario(None), _recording(tmp_path, video=False))
    assert r._make(0).image is None
    with pytest.raises(ReplayError, match="no such recording"):
        ReplayController(load_scenario(None), tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ReplayError, match="not a trial recording"):
        ReplayController(load_scenario(None), bad)


def test_console_with_a_missing_recording_stops_with_a_message(tmp_path, capsys):
    from rvc.cli import main

    assert main(["console", "--replay", str(tmp_path / "trial_00.json"), "--port", "8097"]) == 2
    assert "no such recording" in capsys.readouterr().err
