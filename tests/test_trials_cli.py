"""`rvc trials` input checks and the campaign summary keys (DESIGN.md contract)."""

import numpy as np
import pytest

from rvc.cli import main
from rvc.config import load_scenario
from rvc.trials.campaign import summarize

DESIGN_KEYS = {"n_trials", "n_success", "double_punctures", "aborted", "xy_error_um", "rcm_error_um", "duration_s",
               "contact_overshoot_um", "puncture_overshoot_dz_um", "realtime_factor"}


@pytest.mark.parametrize("argv, message", [
    (["trials", "--eyes", "0"], "argument --eyes: must be at least 1, got 0"),
    (["trials", "--per-eye", "-1"], "argument --per-eye: must be at least 1, got -1"),
    (["trials", "--mode", "assisted", "--per-eye", "0"], "argument --per-eye: must be at least 1"),
    (["trials", "--jobs", "two"], "argument --jobs: expected an integer, got 'two'"),
    (["faults", "--seeds", "0"], "argument --seeds: must be at least 1"),
    (["eval", "tip", "--n", "-1"], "argument --n: must be at least 1, got -1"),
    (["eval", "tip", "--start", "-5"], "argument --start: must be at least 0, got -5"),
    (["bench", "--frames", "0"], "argument --frames: must be at least 1"),
    (["bench", "--campaign-eyes", "-1"], "argument --campaign-eyes: must be at least 0, got -1"),
    (["bench", "--campaign-per-eye", "0"], "argument --campaign-per-eye: must be at least 1"),
    (["train", "tip", "--crop", "8"], "argument --crop: must be at least 32, got 8"),
])
def test_bad_counts_are_refused_naming_the_option_before_anything_runs(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--out", str(tmp_path / "c")])
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("argv", [["trials", "--eyes", "1", "--per-eye", "1"], ["eval", "tip", "--n", "1"],
                                  ["render", "--frames", "1"]])
def test_an_out_that_cannot_be_written_is_refused_before_anything_runs(argv, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert main([*argv, "--out", str(blocker / "out")]) == 2
    assert f"{blocker} is a file, not a folder" in capsys.readouterr().err
    assert blocker.read_text() == "not a folder"


def test_summary_has_the_design_keys_and_counts_from_truth():
    trial = dict(success=True, double_puncture=False, outcome="hold", damage=[], xy_error_um=5.0, rcm_error_max_um=2.0,
                 duration_s=20.0, mpc=True, contact_overshoot_um=30.0, contact_delay_s=0.1, contact_detected_early=False,
                 puncture_overshoot_um=[1.0, 2.0, -8.0], sim_s=25.0, message="holding for injection", in_lumen=True)
    failed = dict(trial, success=False, outcome="aborted", xy_error_um=None, puncture_overshoot_um=None, mpc=False,
                  message="needle tip lost for more than 0.5 s", in_lumen=False)
    s = summarize([trial, failed], wall_s=10.0)
    assert DESIGN_KEYS <= set(s)
    assert s["n_trials"] == 2 and s["n_success"] == 1 and s["aborted"] == 1
    assert s["puncture_overshoot_dz_um"]["max"] == 8.0 and s["xy_error_um"]["n"] == 1
    assert s["realtime_factor"] == pytest.approx(5.0)
    assert s["failures"] == {"aborted: needle tip lost for more than 0.5 s": 1}
    assert s["wall_use_s"] is None


def test_the_summary_says_where_the_workers_wall_went():
    from rvc.trials.report import wall_use_text

    trials = [dict(success=True, double_puncture=False, outcome="hold", damage=[], xy_error_um=5.0, rcm_error_max_um=2.0,
                   duration_s=9.0, mpc=True, contact_overshoot_um=30.0, puncture_overshoot_um=[0.0, 0.0, 1.0],
                   sim_s=12.0, wall_s=w, message="holding for injection", in_lumen=True) for w in (10.0, 20.0)]
    # two eyes of 15 and 25 s on two workers for 30 s: 30 s in the trials, 10 around them, 20 outside the eyes
    s = summarize(trials, wall_s=30.0, eye_wall_s=[15.0, 25.0], workers=2)
    assert s["wall_use_s"] == {"workers": 2, "trials": 30.0, "eyes_outside_trials": 10.0, "outside_eyes": 20.0}
    assert s["realtime_factor"] == pytest.approx(24.0 / 30.0)
    assert wall_use_text(s) == ("of 2 x 30 s of workers, 30 s in the trials, 10 s in the eyes around them, "
                                "20 s starting or waiting for the last eye")


def test_failures_are_counted_by_cause_from_the_truth():
    from rvc.trials.report import failure_cause

    ok = dict(success=True, outcome="hold", message="holding for injection", in_lumen=True, double_puncture=False,
              damage=[], events=[[7.8, "puncture", "puncture (tip vanished into the vein)"], [7.9, "hold", ""]])
    outside = dict(ok, success=False, in_lumen=False)
    assert failure_cause(ok) is None
    assert failure_cause(outside) == "hold outside the lumen (puncture cue: tip vanished into the vein)"
    assert failure_cause(dict(outside, in_lumen=True, double_puncture=True)) == "hold in the lumen (double puncture)"
    assert failure_cause(dict(outside, in_lumen=True)) == "hold in the lumen, placement over 30 um"
    assert failure_cause(dict(outside, in_lumen=True, damage=["cut into an artery"])) == \
        "hold in the lumen with damage (cut into an artery)"
    cap = dict(outside, outcome="aborted", message="insertion cap of 100 um reached", damage=["cut into an artery"])
    assert failure_cause(cap) == "aborted: insertion cap of 100 um reached (cut into an artery)"
    assert failure_cause(dict(cap, double_puncture=True)) == \
        "aborted: insertion cap of 100 um reached (double puncture)"


def test_compare_refuses_a_folder_that_is_no_campaign(tmp_path, capsys):
    assert main(["compare", str(tmp_path / "nothing"), "--out", str(tmp_path / "cmp")]) == 2
    assert "not a campaign folder" in capsys.readouterr().err


@pytest.mark.parametrize("argv, says", [(["eval", "puncture", "--tracker-jitter", "0"], "give --set D too"),
                                        (["eval", "tip", "--set", "data/x"], "not the tip detector"),
                                        (["eval", "contact", "--tracker-jitter", "1"], "not the contact detector"),
                                        (["eval", "tip", "--lower-speed", "0.1"], "not the tip data's"),
                                        (["eval", "contact", "--lower-speed", "0"], "--lower-speed must be in (0, 2]")])
def test_eval_options_of_one_kind_are_refused_elsewhere_or_out_of_range(argv, says, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "e.json")]) == 2
    assert says in capsys.readouterr().err and not (tmp_path / "e.json").exists()


@pytest.mark.parametrize("argv", [["dataset", "tip", "--vein-share", "1.5"], ["eval", "tip", "--vein-share", "-0.1"],
                                  ["dataset", "tip", "--junction-share", "2"], ["eval", "tip", "--junction-share", "-1"]])
def test_a_site_share_outside_0_1_is_refused_before_anything_is_rendered(argv, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "d")]) == 2
    assert f"{argv[2]} must be in [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("argv", [["dataset", "tip", "--heights", "50", "0"], ["eval", "tip", "--heights", "-100", "10"],
                                  ["dataset", "tip", "--heights", "0", "2000"]])
def test_a_height_range_outside_the_bands_is_refused_before_anything_is_rendered(argv, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "d")]) == 2
    assert "--heights must be LO < HI within -60..1600 um" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_more_tip_sets_are_for_the_tip_network_only(tmp_path, capsys):
    assert main(["train", "puncture", "--data", str(tmp_path / "p"), "--also", str(tmp_path / "q"),
                 "--out", str(tmp_path / "w.pt")]) == 2
    assert "--also is for the tip network" in capsys.readouterr().err and not (tmp_path / "w.pt").exists()


def test_the_simulated_click_takes_a_vein_within_60_degrees_when_none_runs_within_45(monkeypatch):
    from rvc.config import load_scenario
    from rvc.sim.world import SimWorld
    from rvc.trials.campaign import simulated_click

    world = SimWorld(load_scenario(), render=False)
    real = world.eye.vein_points_along
    monkeypatch.setattr(world.eye, "vein_points_along",
                        lambda heading, min_cos=0.7: real(heading, 0.0) if min_cos <= 0.5 else real(heading, 1.1))
    target, goal = simulated_click(world, np.random.default_rng(0))
    assert target.shape == (3,) and goal.shape == (2,)
    with pytest.raises(RuntimeError, match="no vein in view runs along the needle"):
        simulated_click(world, np.random.default_rng(0), (0.7,))


@pytest.mark.slow
def test_procedure_frames_are_labelled_with_the_true_tip(tmp_path):
    import json

    import cv2

    from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector
    from rvc.trials.procedure_frames import write_procedure_tip_set

    def oracles(w):
        return OracleTipDetector(w), OracleContactDetector(w), OraclePunctureDetector(w)

    out = write_procedure_tip_set(load_scenario(None), tmp_path / "p", eyes=1, per_eye=1, every=4, detectors=oracles)
    rows = [json.loads(x) for x in (out / "labels.jsonl").read_text().splitlines()]
    assert len(rows) > 20  # every 4th frame of a whole procedure (the oracle tracker never misses)
    assert all(r["tracker_miss_px"] is not None and r["tracker_miss_px"] < 1.0 for r in rows)
    assert {r["phase"] for r in rows} >= {"align", "lower", "insert"}
    image = cv2.imread(str(out / rows[0]["file"]))
    assert image.shape == (480, 640, 3)
    free = write_procedure_tip_set(load_scenario(None), tmp_path / "f", eyes=1, per_eye=1, every=4, detectors=oracles,
                                   phases=frozenset({"align", "lower"}))
    kept = [json.loads(x) for x in (free / "labels.jsonl").read_text().splitlines()]
    def frames(rs):
        return [{k: v for k, v in r.items() if k != "file"} for r in rs]

    assert frames(r for r in rows if r["phase"] in ("align", "lower")) == frames(kept)  # the same frames, no others


@pytest.mark.parametrize("argv, says", [(["--procedures", "1", "--phases", "lower,inserting"], "unknown phase inserting"),
                                        (["--phases", "lower"], "give --procedures EYES too")])
def test_procedure_phases_are_checked_before_anything_runs(argv, says, tmp_path, capsys):
    assert main(["dataset", "tip", *argv, "--out", str(tmp_path / "d")]) == 2
    assert says in capsys.readouterr().err and not (tmp_path / "d").exists()


def test_the_puncture_network_advises_unless_the_campaign_asks_it_to_stop_insertions():
    from rvc.cli import build_parser
    from rvc.sim.world import SimWorld
    from rvc.trials.campaign import real_detectors

    world = SimWorld(load_scenario(), render=False)
    assert not real_detectors(world)[2].stops_insertion
    assert real_detectors(world, network_stops=True)[2].stops_insertion
    assert build_parser().parse_args(["trials", "--network-stops", "--out", "x"]).network_stops
    assert not build_parser().parse_args(["trials", "--out", "x"]).network_stops


@pytest.mark.slow
def test_the_bench_times_a_campaign_with_the_shipped_networks(capsys):
    from rvc.cli import _bench_campaign

    r = _bench_campaign(load_scenario(), eyes=1, per_eye=1, jobs=1, device="cpu")
    assert r["n_trials"] == 1 and r["eyes"] == 1 and r["per_eye"] == 1 and r["jobs"] == 1
    assert r["realtime_factor"] > 0 and r["wall_s"] > 0
    assert "x real time with perception" in capsys.readouterr().out
