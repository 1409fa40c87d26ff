"""Procedure recordings (rvc/procedure/recording.py): written as they happen, read back whole or cut
short, a SIGKILL mid-procedure leaves a readable recording, and ``rvc replay`` says what happened."""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from rvc.procedure.recording import (ProcedureRecorder, RecordingError, describe, new_recording_folder,
                                     read_recording, split_mjpeg)


def _row(i: int, phase: str = "align", event: str | None = None) -> dict:
    return {"t": 1.0 + i / 30, "phase": phase, "event": event, "message": "", "pixel_error": 10.0 - i,
            "rcm_error_um": 0.1 * i, "q": [0.0] * 5, "tip_m": [0.0, 0.0, 0.01], "goal_px": [320.0, 240.0]}


def _image(i: int) -> np.ndarray:
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, : 40 * (i + 1)] = (200, 100, 50)
    return img


def test_a_recording_reads_back_frame_for_frame(tmp_path):
    rec = ProcedureRecorder(tmp_path / "r", {"seed": 7})
    rec.event(1.0, "start", "")
    for i in range(5):
        rec.frame(_row(i), _image(i), {"phase": "free", "t": 1.0 + i / 30})
    rec.event(1.1, "aborted", "tip lost: the tracker's confidence stayed below 0.25")
    rec.close("aborted", "tip lost")
    r = read_recording(tmp_path / "r")
    assert len(r.rows) == len(r.frames) == len(r.truth) == 5 and r.torn == 0
    assert r.meta["seed"] == 7 and r.meta["format"] == "rvc-recording/1" and r.end["phase"] == "aborted"
    assert [e[1] for e in r.events] == ["start", "aborted"]
    # the feed as shown: JPEG, so close to the frame, not bit-exact
    assert np.abs(r.frames[3].astype(int) - _image(3)).mean() < 3.0
    text = describe(r)
    assert "aborted: tip lost: the tracker's confidence" in text and "RCM error max 0.40 um" in text
    assert "CUT SHORT" not in text and "ended" in text


def test_a_torn_end_is_dropped_and_the_cut_is_said(tmp_path):
    rec = ProcedureRecorder(tmp_path / "r", {"seed": 1})
    for i in range(3):
        rec.frame(_row(i), _image(i))
    # what a process killed mid-write leaves: half a telemetry line and half a JPEG, no end.json
    with open(tmp_path / "r" / "telemetry.jsonl", "a") as f:
        f.write('{"t": 2.0, "pha')
    data = (tmp_path / "r" / "video.mjpeg").read_bytes()
    with open(tmp_path / "r" / "video.mjpeg", "ab") as f:
        f.write(data[: len(data) // 6])
    r = read_recording(tmp_path / "r")
    assert len(r.rows) == len(r.frames) == 3 and r.end is None and r.torn == 2
    assert "CUT SHORT" in describe(r)


def test_not_a_recording_is_a_clear_error(tmp_path):
    with pytest.raises(RecordingError, match="no meta.json"):
        read_recording(tmp_path)
    (tmp_path / "meta.json").write_text("{oops")
    with pytest.raises(RecordingError, match="not JSON"):
        read_recording(tmp_path)
    (tmp_path / "meta.json").write_text('{"format": "something else"}')
    with pytest.raises(RecordingError, match="not a rvc-recording/1"):
        read_recording(tmp_path)
    ProcedureRecorder(tmp_path / "r", {})
    (tmp_path / "r" / "telemetry.jsonl").write_text('{"t": 1}\nnot json\n{"t": 2}\n')
    with pytest.raises(RecordingError, match="line 2 is not JSON"):
        read_recording(tmp_path / "r")


def test_folder_names_are_made_here_never_taken_as_paths(tmp_path):
    now = dt.datetime(2026, 12, 21, 10, 30, 5)
    a = new_recording_folder(tmp_path, "../../etc/passwd", now)
    assert a.parent == tmp_path and a.name == "20261221-103005-etc_passwd"
    a.mkdir()
    assert new_recording_folder(tmp_path, "../../etc/passwd", now).name == "20261221-103005-etc_passwd-2"
    assert new_recording_folder(tmp_path, "///", now).name == "20261221-103005-procedure"


def test_split_mjpeg_keeps_whole_frames():
    jpeg = b"\xff\xd8abc\xff\xd9"
    assert split_mjpeg(jpeg * 2) == ([jpeg, jpeg], 0)
    assert split_mjpeg(jpeg + jpeg[:4]) == ([jpeg], 1)
    assert split_mjpeg(b"") == ([], 0)


def test_rvc_replay_prints_a_recording_and_a_folder_of_them(tmp_path, capsys):
    from rvc.cli import main

    for k in range(2):
        rec = ProcedureRecorder(tmp_path / f"r{k}", {"seed": k})
        rec.event(1.0, "start", "")
        rec.frame(_row(0), _image(0))
        rec.close("align", "the console was closed")
    assert main(["replay", str(tmp_path / "r0")]) == 0
    out = capsys.readouterr().out
    assert "eye seed 0" in out and "1 frames" in out and "the console was closed" in out
    assert main(["replay", str(tmp_path)]) == 0
    assert capsys.readouterr().out.count("recording ") == 2
    assert main(["replay", str(tmp_path / "nope")]) == 2
    assert "no such recording" in capsys.readouterr().err


KILLED_CONSOLE = textwrap.dedent("""
    import sys, time
    import numpy as np
    from app.controller import Controller
    from rvc.config import load_scenario
    from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector
    from rvc.trials.campaign import simulated_click

    ctrl = Controller(load_scenario(None), record_dir=sys.argv[1],
                      detectors=lambda w: (OracleTipDetector(w), OracleContactDetector(w), OraclePunctureDetector(w)))
    ctrl.start()
    _, goal = ctrl.call(lambda lp: simulated_click(ctrl.world, np.random.default_rng(3)))
    ctrl.set_goal(*goal)
    ctrl.set_rcm()
    ctrl.request("start")
    print("started", flush=True)
    time.sleep(600)
""")


@pytest.mark.slow
def test_a_recording_survives_sigkill_mid_procedure(tmp_path):
    """Issue 7 part 6: the console process is killed with SIGKILL while the robot moves; everything it
    recorded up to then reads back, and ``rvc replay`` says it was cut short."""
    proc = subprocess.Popen([sys.executable, "-c", KILLED_CONSOLE, str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    try:
        deadline = time.monotonic() + 120
        telemetry = None
        while time.monotonic() < deadline and proc.poll() is None:
            found = list(tmp_path.glob("*/telemetry.jsonl"))
            if found and found[0].read_text().count("\n") >= 40:
                telemetry = found[0]
                break
            time.sleep(0.2)
        assert telemetry is not None, f"no recording grew to 40 frames: {proc.poll()} {proc.stderr.read() if proc.poll() is not None else ''}"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    r = read_recording(telemetry.parent)
    assert r.end is None and len(r.rows) >= 40 and len(r.frames) == len(r.rows) == len(r.truth)
    assert r.events[0][1] == "start" and r.rows[0]["event"] == "start"
    assert {row["phase"] for row in r.rows} <= {"align", "lower", "contact", "insert", "puncture", "hold"}
    assert r.frames[-1].shape == (480, 640, 3)
    out = subprocess.run([sys.executable, "-m", "rvc.cli", "replay", str(telemetry.parent)], capture_output=True,
                         text=True, cwd=os.path.dirname(os.path.dirname(__file__)), timeout=60)
    assert out.returncode == 0 and "CUT SHORT" in out.stdout and "start" in out.stdout
    from app.replay import ReplayController
    from rvc.config import load_scenario

    replay = ReplayController(load_scenario(None), telemetry.parent)  # the console replays it too
    assert replay._make(len(r.rows) - 1).image is not None
