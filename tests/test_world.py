"""The assembled bench: determinism, latency, faults, the scripted path and `rvc render`."""

import json

import numpy as np
import pytest

from rvc.cli import main
from rvc.config import FaultConfig, load_scenario
from rvc.sim.microscope import project
from rvc.sim.scripted import ScriptedPath, pick_target
from rvc.sim.world import SimWorld


def _run_script(world, seconds, speedup=4.0):
    script = ScriptedPath(world, pick_target(world, np.random.default_rng(0)), speedup=speedup)
    frames, truths = [], []
    while world.clock.now() < seconds:
        world.robot.command_velocity(script.command())
        world.step(world.frame_period)
        f = world.camera.grab()
        if f is not None and (not frames or f.t > frames[-1].t):
            frames.append(f)
            truths.append(world.truth_at(f.t))
    return frames, truths, script


@pytest.mark.slow
def test_same_scenario_same_frames_and_truth():
    s = load_scenario()
    fa, ta, _ = _run_script(SimWorld(s), 1.0)
    fb, tb, _ = _run_script(SimWorld(s), 1.0)
    assert len(fa) == len(fb) > 20
    assert all(np.array_equal(a.image, b.image) and a.t == b.t for a, b in zip(fa, fb))
    assert [a.as_json() for a in ta] == [b.as_json() for b in tb]
    fc, _, _ = _run_script(SimWorld(s.with_seed(2)), 0.2)
    assert not np.array_equal(fa[2].image, fc[2].image)


def test_frames_arrive_after_the_latency_and_carry_their_capture_time():
    world = SimWorld(load_scenario())
    latency = world.scenario.microscope.latency_ms * 1e-3
    world.step(latency * 0.5)
    assert world.camera.grab() is None  # the first frame, exposed at t=0, is still in flight
    world.step(latency * 0.6)
    assert world.camera.grab().t == 0.0
    world.step(1.0)
    f = world.camera.grab()
    assert world.clock.now() - latency - world.frame_period - 1e-9 <= f.t <= world.clock.now() - latency + 1e-9
    assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8


def test_frames_not_drawn_while_nobody_watches_leave_the_next_frames_unchanged():
    drawn, skipped = SimWorld(load_scenario()), SimWorld(load_scenario())
    for w, render in ((drawn, True), (skipped, False)):
        w.robot.command_velocity([1e-3, 0, 0, 0, 0])  # the needle moves meanwhile
        w.step(0.5, render=render)
    assert skipped.frame_index == drawn.frame_index  # exposed all the same, truth kept
    assert skipped.truth_at(0.4).tip_px.tolist() == drawn.truth_at(0.4).tip_px.tolist()
    assert skipped.camera.grab().t == 0.0  # only the frame exposed as the world was made: none since was sent
    for w in (drawn, skipped):
        w.robot.stop()
        w.step(0.2)
    a, b = drawn.camera.grab(), skipped.camera.grab()
    assert a.t == b.t > 0.5 and np.array_equal(a.image, b.image)


def test_truth_pixel_is_the_projection_of_the_true_tip():
    world = SimWorld(load_scenario())
    world.step(0.2)
    g = world.truth()
    assert np.allclose(g.tip_px, project(world.camera_state, g.tip_m[None])[0])
    assert 0 <= g.tip_px[0] < 640 and 0 <= g.tip_px[1] < 480  # the needle starts in view


def test_magnification_change_and_bump_and_freeze_faults():
    base = load_scenario()
    faults = (
        FaultConfig(kind="magnification_change", at_s=0.3, duration_s=0.0, value=180.0),
        FaultConfig(kind="microscope_bump", at_s=0.6, duration_s=0.0, value=25.0),
        FaultConfig(kind="camera_freeze", at_s=1.0, duration_s=0.5),
    )
    import dataclasses

    world = SimWorld(dataclasses.replace(base, faults=faults))
    world.step(0.2)
    px0 = world.truth().tip_px
    assert world.camera_state.px_per_mm == pytest.approx(base.microscope.px_per_mm)
    world.step(0.2)
    assert world.camera_state.px_per_mm == 180.0
    world.step(0.3)
    assert np.linalg.norm(world.camera_state.shift_px) == pytest.approx(25.0)
    assert np.linalg.norm(world.truth().tip_px - px0) > 5  # the image moved under a still needle
    world.step(0.45)  # t = 1.15: frozen since 1.0
    frozen = world.camera.grab()
    world.step(0.3)
    assert world.camera.grab().t == frozen.t  # nothing fresh during the freeze
    world.step(0.3)
    assert world.camera.grab().t > frozen.t


def test_script_reaches_contact_puncture_and_double_puncture():
    world = SimWorld(load_scenario(), render=False)
    script = ScriptedPath(world, pick_target(world, np.random.default_rng(0)), speedup=2.0)
    while world.clock.now() < 20 and not world.truth().double_punctured:
        world.robot.command_velocity(script.command())
        world.step(1 / 120)
    g = world.truth()
    assert g.contact_time is not None and g.puncture_time is not None
    assert g.contact_time < g.puncture_time
    assert g.double_punctured


@pytest.mark.slow
def test_rvc_render_writes_frames_and_truth(tmp_path):
    out = tmp_path / "render"
    assert main(["render", "--frames", "75", "--out", str(out)]) == 0
    rows = [json.loads(x) for x in (out / "truth.jsonl").read_text().splitlines()]
    assert len(rows) == 75 and len(list(out.glob("frame_*.png"))) == 75
    assert {"t", "tip_px", "tip_um", "contact", "punctured", "double_punctured"} <= set(rows[0])
    assert any(r["contact"] for r in rows) and any(r["punctured"] for r in rows)
    ts = [r["t"] for r in rows]
    assert ts == sorted(ts)


def test_rvc_render_rejects_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[microscope]\ntilt_deg = 99\n")
    assert main(["render", "--scenario", str(bad), "--frames", "3", "--out", str(tmp_path / "o")]) == 2
    assert "microscope.tilt_deg" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit) as stop:
        main(["render", "--frames", "0", "--out", str(tmp_path / "o")])
    assert stop.value.code == 2 and "argument --frames: must be at least 1" in capsys.readouterr().err


def test_a_breathing_fault_starts_from_rest_and_cycles_at_its_amplitude():
    """The eye does not jump when breathing begins: the fault's cycle starts at its onset."""
    world = SimWorld(load_scenario(), render=False)
    world.step(1.3)  # a phase of the default 0.2 Hz where sin(w t) is far from 0
    world.inject("breathing", 0.0, 60.0)
    assert np.linalg.norm(world.eye_offset()) < 1e-9
    world.step(1.25)  # a quarter cycle later: the peak
    assert np.linalg.norm(world.eye_offset()) == pytest.approx(60e-6, rel=1e-3)
