"""Procedure recordings written as they happen, readable after a crash (issue 5 part 8,
issue 7 part 6).

A recording is a folder that grows frame by frame from Start:

* ``meta.json`` — written first: format, scenario, eye seed, wall-clock start;
* ``telemetry.jsonl`` — one line per processed frame: the loop's record (DESIGN.md keys);
* ``truth.jsonl`` — the simulator's ground truth of the same frame (sim backend only);
* ``events.jsonl`` — one line per procedure event ``[t, event, message]`` (start, contact,
  puncture, hold, every stop with its reason);
* ``video.mjpeg`` — the feed: every processed frame appended as one JPEG (a motion-JPEG
  stream that ffmpeg/VLC play as it is);
* ``end.json`` — written last, when the recording is closed.

Every line and frame is flushed to the operating system as it is written, so a process
killed with SIGKILL leaves everything up to its last frame on disk; the reader drops a torn
last line or JPEG, and a missing ``end.json`` says the recording was cut short.
"""

from __future__ import annotations

import datetime as dt
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

FORMAT = "rvc-recording/1"
JPEG_QUALITY = 85
SOI, EOI = b"\xff\xd8", b"\xff\xd9"  # JPEG start and end markers (0xFF in the entropy-coded data is stuffed)


class RecordingError(ValueError):
    pass


def new_recording_folder(root: Path, label: str, now: dt.datetime | None = None) -> Path:
    """``root/YYYYmmdd-HHMMSS-<label>`` (a ``-2``, ``-3`` suffix when taken); the label is reduced to
    letters, digits, ``-`` and ``_`` so that it can never name a path elsewhere."""
    stamp = (now or dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
    safe = re.sub(r"[^A-Za-z0-9_-]+", "_", label).strip("_")[:40] or "procedure"
    base = Path(root) / f"{stamp}-{safe}"
    folder, k = base, 1
    while folder.exists():
        k += 1
        folder = base.with_name(f"{base.name}-{k}")
    return folder


class ProcedureRecorder:
    """Writes one recording incrementally (see the module docstring)."""

    def __init__(self, folder: Path, meta: dict):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=False)
        started = dt.datetime.now().astimezone().isoformat(timespec="seconds")
        (self.folder / "meta.json").write_text(json.dumps({"format": FORMAT, "started": started, **meta}, indent=1))
        self._telemetry = open(self.folder / "telemetry.jsonl", "w")
        self._truth = open(self.folder / "truth.jsonl", "w")
        self._events = open(self.folder / "events.jsonl", "w")
        self._video = open(self.folder / "video.mjpeg", "wb")
        self.frames = 0
        self.closed = False

    def frame(self, record: dict, image: np.ndarray, truth: dict | None = None) -> None:
        """One processed frame: its RGB image, the loop's record and (sim) its ground truth."""
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RecordingError(f"{self.folder}: frame {self.frames} could not be encoded")
        self._video.write(jpeg.tobytes())
        self._video.flush()
        if truth is not None:
            self._truth.write(json.dumps(truth) + "\n")
            self._truth.flush()
        self._telemetry.write(json.dumps(record) + "\n")
        self._telemetry.flush()
        self.frames += 1

    def event(self, t: float, name: str, message: str) -> None:
        self._events.write(json.dumps([t, name, message]) + "\n")
        self._events.flush()

    def close(self, phase: str, message: str) -> None:
        """Close the files and write ``end.json`` (how the procedure stood when the recording ended)."""
        if self.closed:
            return
        for f in (self._telemetry, self._truth, self._events, self._video):
            f.close()
        ended = dt.datetime.now().astimezone().isoformat(timespec="seconds")
        (self.folder / "end.json").write_text(json.dumps({"ended": ended, "frames": self.frames, "phase": phase,
                                                          "message": message}, indent=1))
        self.closed = True


@dataclass
class Recording:
    """A recording as read back: ``rows`` (telemetry), ``truth`` and ``frames`` have one entry per
    frame; ``end`` is None when the recording was cut short (the process died)."""

    folder: Path
    meta: dict
    rows: list[dict]
    truth: list[dict]
    events: list[tuple[float, str, str]]
    end: dict | None
    frames: list[np.ndarray] = field(repr=False)
    torn: int = 0  # lines or frames dropped at the end because the process died while writing them


def _jsonl(path: Path) -> tuple[list, int]:
    """The complete lines of a JSON-lines file, and 1 if its last line was torn."""
    if not path.is_file():
        return [], 0
    out, torn = [], 0
    lines = path.read_text().split("\n")
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except ValueError:
            if i == len(lines) - 1:  # the last line, cut mid-write
                torn = 1
                break
            raise RecordingError(f"{path}: line {i + 1} is not JSON") from None
    return out, torn


def split_mjpeg(data: bytes) -> tuple[list[bytes], int]:
    """The JPEGs of a motion-JPEG stream, and 1 if a torn one at its end was dropped."""
    out, pos = [], 0
    while True:
        start = data.find(SOI, pos)
        if start < 0:
            return out, 0
        end = data.find(EOI, start + 2)
        if end < 0:
            return out, 1
        out.append(data[start:end + 2])
        pos = end + 2


def read_recording(folder: Path, images: bool = True) -> Recording:
    """Read a recording folder, complete or cut short; a folder that is not one is a clear error."""
    folder = Path(folder)
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        raise RecordingError(f"{folder}: not a procedure recording (no meta.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as e:
        raise RecordingError(f"{meta_path}: not JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise RecordingError(f"{meta_path}: not a {FORMAT} recording")
    rows, torn_rows = _jsonl(folder / "telemetry.jsonl")
    truth, torn_truth = _jsonl(folder / "truth.jsonl")
    events, torn_events = _jsonl(folder / "events.jsonl")
    video = folder / "video.mjpeg"
    jpegs, torn_video = split_mjpeg(video.read_bytes()) if video.is_file() else ([], 0)
    n = min(len(rows), len(jpegs)) if video.is_file() else len(rows)
    torn = torn_rows + torn_truth + torn_events + torn_video + (len(rows) - n)
    frames = []
    if images:
        for k, j in enumerate(jpegs[:n]):
            img = cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise RecordingError(f"{video}: frame {k} is not a JPEG")
            frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    end_path = folder / "end.json"
    end = json.loads(end_path.read_text()) if end_path.is_file() else None
    return Recording(folder, meta, rows[:n], truth[:n], [tuple(e) for e in events], end, frames, torn)


def read_trial(path: Path, images: bool = True) -> Recording:
    """A campaign trial's recording (``D/recordings/trial_NN.json`` written by ``rvc trials`` at the
    trial's end, its video ``trial_NN.mp4`` beside it) as a :class:`Recording`."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording (expected a folder recorded by the console or "
                             "D/recordings/trial_NN.json from rvc trials)")
    try:
        rec = json.loads(path.read_text())
        rows = rec["telemetry"]
        trial_no = rec["trial"]
    except (ValueError, KeyError, TypeError) as e:
        raise RecordingError(f"{path}: not a trial recording ({type(e).__name__}: {e})") from None
    if not rows:
        raise RecordingError(f"{path}: the recording has no frames")
    if "q" not in rows[0]:
        raise RecordingError(f"{path}: not an autonomous trial (operator-model recordings have no robot telemetry)")
    trials = path.parent.parent / "trials.jsonl"
    trial = next((t for t in (json.loads(x) for x in trials.read_text().splitlines() if x.strip())
                  if t.get("trial") == trial_no), None) if trials.is_file() else None
    if trial is None:
        raise RecordingError(f"{trials}: no line for trial {trial_no} (the campaign folder is incomplete)")
    frames = []
    video = path.with_suffix(".mp4")
    if images and video.is_file():
        cap = cv2.VideoCapture(str(video))
        while True:
            ok, f = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
        cap.release()
    events = [(r["t"], r["event"], r["message"]) for r in rows if r.get("event")]
    meta = {"format": FORMAT, "label": f"trial {trial_no + 1}", "seed": int(trial["eye_seed"]),
            "started": "-", "trial": trial}
    end = {"ended": "-", "frames": len(rows), "phase": trial.get("outcome", rows[-1]["phase"]),
           "message": trial.get("message", "")}
    return Recording(path, meta, rows, rec.get("truth") or [], events, end, frames)


def open_recording(path: Path, images: bool = True) -> Recording:
    """A console recording folder or a campaign trial file."""
    return read_recording(path, images) if Path(path).is_dir() else read_trial(path, images)


def describe(rec: Recording) -> str:
    """What happened, as text (``rvc replay D``): the phases with their times, every event and stop
    with its reason, how it ended, the largest RCM error and the last pixel error."""
    m, rows = rec.meta, rec.rows
    lines = [f"recording {rec.folder}" + (f" ({m['label']})" if m.get("label") else ""),
             f"  eye seed {m.get('seed', '?')}, started {m.get('started', '?')}, {len(rows)} frames"]
    if not rows:
        lines.append("  no frame was recorded")
    else:
        t0 = next((t for t, e, _ in rec.events if e == "start"), rows[0]["t"])
        spans, last = [], None
        for r in rows:
            if r["phase"] != last:
                spans.append([r["phase"], r["t"], r["t"]])
                last = r["phase"]
            spans[-1][2] = r["t"]
        lines.append(f"  recorded {rows[-1]['t'] - rows[0]['t']:.2f} s of simulated time from Start (t = {t0:.2f} s)")
        lines.append("  phases: " + ", ".join(f"{p} {a - t0:+.2f}..{b - t0:+.2f} s" for p, a, b in spans))
        rcm = [r["rcm_error_um"] for r in rows if r.get("rcm_error_um") is not None]
        if rcm:
            lines.append(f"  RCM error max {max(rcm):.2f} um (median {float(np.median(rcm)):.2f} um)")
        err = next((r["pixel_error"] for r in reversed(rows) if r.get("pixel_error") is not None), None)
        if err is not None:
            lines.append(f"  last pixel error to the goal {err:.1f} px")
    lines.append("  events:" if rec.events else "  events: none")
    for t, e, msg in rec.events:
        lines.append(f"    {t:8.2f} s  {e}" + (f": {msg}" if msg else ""))
    if rec.truth:
        g = rec.truth[-1]
        lines.append(f"  ground truth at the last frame: tip {g.get('phase', '?')}"
                     + (", double puncture" if g.get("double_punctured") else ""))
    if rec.end is None:
        lines.append("  CUT SHORT: no end.json (the process stopped while recording); everything up to the "
                     f"last whole frame is above{f' ({rec.torn} torn line(s) or frame(s) dropped)' if rec.torn else ''}")
    else:
        lines.append(f"  ended {rec.end.get('ended', '?')} in {rec.end.get('phase', '?')}"
                     + (f": {rec.end['message']}" if rec.end.get("message") else ""))
    return "\n".join(lines)
