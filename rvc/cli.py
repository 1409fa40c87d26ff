"""The ``rvc`` command line (DESIGN.md, contracts)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rvc.config import ScenarioError, load_scenario


def _device(args) -> str:
    """``--device`` checked before anything runs (an unknown name or a GPU that is not there is an
    error), as the resolved name the workers and detectors take."""
    from rvc.perception.device import describe, resolve_device

    device = resolve_device(args.device)
    print(f"networks on {describe(device)}", flush=True)
    return str(device)


def _at_least(lo: int):
    """argparse type: an integer >= ``lo`` (argparse names the option in its error)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be at least {lo}, got {value}")
        return value
    return parse


COUNT, INDEX = _at_least(1), _at_least(0)


def _check_writable(option: str, path: str) -> None:
    """An output path (``--out``, the console's ``--record-dir``) that cannot be written is refused before
    any work: the folder it is in (or the folder itself) must be creatable under a writable folder.
    Nothing is created here."""
    target = Path(path).absolute()
    start = target if target.is_dir() else target.parent
    base = next(a for a in (start, *start.parents) if a.exists())
    if not base.is_dir():
        raise ValueError(f"{option} {path}: {base} is a file, not a folder")
    try:
        tempfile.TemporaryFile(dir=base).close()
    except OSError as e:
        raise ValueError(f"{option} {path}: cannot write in {base} ({e.strerror})") from None


def _render(args) -> int:
    from rvc.sim.scripted import render_sequence
    from rvc.sim.world import SimWorld

    scenario = load_scenario(args.scenario)
    world = SimWorld(scenario)
    t0 = time.perf_counter()
    rows = render_sequence(world, args.frames, Path(args.out))
    wall = time.perf_counter() - t0
    events = {
        "contact_frame": next((r["frame"] for r in rows if r["contact"]), None),
        "puncture_frame": next((r["frame"] for r in rows if r["punctured"]), None),
        "double_puncture_frame": next((r["frame"] for r in rows if r["double_punctured"]), None),
    }
    print(f"rendered {len(rows)} frames to {args.out} in {wall:.1f} s "
          f"({rows[-1]['t'] / wall:.1f}x real time); " + ", ".join(f"{k}={v}" for k, v in events.items()))
    return 0


def _bench(args) -> int:
    from rvc.sim.world import SimWorld

    scenario = load_scenario(args.scenario)
    world = SimWorld(scenario)
    times, frames, stride = [], [], max(1, args.frames // 60)  # about 60 frames kept for the perception timing
    for k in range(args.frames):
        scene = world.render_scene(world.clock.now())
        t0 = time.perf_counter()
        image = world.renderer.render(scene, world.camera_state)
        times.append((time.perf_counter() - t0) * 1e3)
        if k % stride == 0:
            frames.append((image, world.truth().tip_px))
        world.robot.command_velocity(np.array([0, 0, -0.3e-3, 0, 0]))
        world.step(world.frame_period)
    render = {"median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)), "frames": len(times)}
    result = {"render": render}
    print(f"render: median {render['median_ms']:.2f} ms, p95 {render['p95_ms']:.2f} ms per 640x480 frame "
          f"({render['median_ms'] / 10.0:.2f} x the 10 ms target, {render['median_ms'] / 33.3:.2f} x the 33 ms frame)")
    device = _device(args)
    result["perception"] = _bench_perception(frames, args.threads, device)
    from rvc.control.bench import bench_optimizer

    opt = result["optimizer"] = bench_optimizer()
    ours, croc = opt["ours"], opt["crocoddyl"]
    croc_text = (f"crocoddyl FDDP {croc['cold_ms']:.1f} ms ({opt['ratio_crocoddyl_over_ours_cold']:.2f} x our cold)"
                 if isinstance(croc, dict) else f"crocoddyl {croc}")
    print(f"optimizer: cold {ours['cold_ms']:.1f} ms, warm {ours['warm_ms']:.1f} ms, MPC re-plan "
          f"{ours['mpc_replan_ms']:.1f} ms ({ours['mpc_replan_ms'] / opt['frame_ms']:.2f} of the 33 ms frame); {croc_text}")
    from app.controller import estop_latency

    stop = result["estop"] = estop_latency(scenario)
    print(f"E-stop: API call to zero commanded velocity median {stop['median_ms']:.3f} ms, max {stop['max_ms']:.3f} ms "
          f"over {stop['samples']} procedures ({stop['median_ms'] / stop['control_cycle_ms']:.3f} of the "
          f"{stop['control_cycle_ms']:.0f} ms control cycle)")
    if args.campaign_eyes:
        result["campaign"] = _bench_campaign(scenario, args.campaign_eyes, args.campaign_per_eye, args.jobs, device)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


def _bench_campaign(scenario, eyes: int, per_eye: int, jobs: int, device: str) -> dict:
    """The campaign's real-time factor with perception included (issue 6): ``rvc trials`` with the shipped
    networks, the first half without MPC, ``jobs`` eyes at a time, into a folder thrown away after."""
    from rvc.trials.campaign import run_campaign
    from rvc.trials.report import wall_use_text

    with tempfile.TemporaryDirectory(prefix="rvc-bench-") as tmp:
        s = run_campaign(scenario, eyes, per_eye, "paper", jobs, Path(tmp), device=device)
    out = {"eyes": eyes, "per_eye": per_eye, "jobs": jobs, "n_trials": s["n_trials"], "n_success": s["n_success"],
           "realtime_factor": s["realtime_factor"], "wall_s": s["wall_s"], "wall_use_s": s["wall_use_s"]}
    print(f"campaign: {eyes} eyes x {per_eye} trials, {jobs} at a time: {out['realtime_factor']:.2f} x real time with "
          f"perception ({out['wall_s']:.0f} s wall, {wall_use_text(s)}; {out['n_success']} / {out['n_trials']} succeeded)")
    return out


def _bench_perception(frames, threads: int, device: str = "cpu") -> dict:
    """Perception per 30 Hz frame on rendered frames of a lowering needle (issue 3, part 6): tip
    tracking, the NCC contact update, the retina's image motion (goal re-registration), and the
    puncture network's step at its 7 Hz share of the frames; the networks on ``device`` (the int8
    tip network on the CPU only), OpenCV's parts on the CPU."""
    import torch

    from rvc.perception.contact import NccContactDetector
    from rvc.perception.puncture_detector import DEFAULT_WEIGHTS as PUNCTURE_WEIGHTS
    from rvc.perception.puncture_net import NETWORK_HZ, SOURCE_HZ, PunctureNet, crop_around
    from rvc.perception.retina_motion import RetinaMotion
    from rvc.perception.tip_detector import TipDetector
    from rvc.perception.device import describe
    from rvc.perception.tip_net import image_tensor, inference_bf16
    from rvc.perception.weights import load_weights
    from rvc.types import Frame

    from rvc.perception.tip_detector import DEFAULT_WEIGHTS as TIP_WEIGHTS, int8_available

    torch.set_num_threads(threads)
    tip = TipDetector(int8=False, device=device)
    tip8 = TipDetector(int8=True) if int8_available(tip.device, [TIP_WEIGHTS]) else None
    card = json.loads(CONTACT_CARD.read_text()) if CONTACT_CARD.is_file() else {}
    ncc = NccContactDetector(card.get("gamma", 0.18), card.get("template_px", 48), card.get("roi_px", 128))
    shipped = PUNCTURE_WEIGHTS.is_file()
    puncture = (load_weights(PunctureNet(), PUNCTURE_WEIGHTS) if shipped else PunctureNet().eval()).for_inference(
        None, tip.device)
    ms = {"tip": [], "tip_int8": [], "ncc": [], "retina": [], "puncture": []}
    around, hidden = frames[0][1], None
    for detector in (tip, tip8):  # as in a procedure: the whole first frame searched, then the tip tracked
        if detector is not None:
            detector.acquire(Frame(image=frames[0][0], t=0.0))
    ncc.start(frames[0][0], around)
    retina = RetinaMotion(frames[0][0])
    for k, (image, _) in enumerate(frames):
        t0 = time.perf_counter()
        est = tip.track(Frame(image=image, t=k / SOURCE_HZ), around)
        t1 = time.perf_counter()
        if tip8 is not None:
            tip8.track(Frame(image=image, t=k / SOURCE_HZ), around)
            ms["tip_int8"].append((time.perf_counter() - t1) * 1e3)
            t1 = time.perf_counter()
        ncc.update(image, (est.u, est.v))
        t2 = time.perf_counter()
        retina.transform(image)
        t3 = time.perf_counter()
        p, hidden = puncture.step(image_tensor(crop_around(image, (est.u, est.v)), tip.device), hidden)
        float(p[0])  # the probability read back, as the detector does (on a GPU: waits for the step)
        t4 = time.perf_counter()
        for name, dt in (("tip", t1 - t0), ("ncc", t2 - t1), ("retina", t3 - t2), ("puncture", t4 - t3)):
            ms[name].append(dt * 1e3)
        around = (est.u, est.v)
    med = {f"{k}_ms": float(np.median(v)) for k, v in ms.items() if v}
    share = NETWORK_HZ / SOURCE_HZ
    frame_ms = med["tip_ms"] + med["ncc_ms"] + med["retina_ms"] + share * med["puncture_ms"]
    out = {**med, "puncture_share": share, "frame_ms": frame_ms, "budget_ms": 1e3 / SOURCE_HZ,
           "ratio_to_budget": frame_ms / (1e3 / SOURCE_HZ), "frames": len(frames), "torch_threads": torch.get_num_threads(),
           "device": describe(tip.device), "tip_precision": tip.precision, "puncture_bf16": inference_bf16(None, tip.device),
           "frame_ms_tip_int8": frame_ms - med["tip_ms"] + med["tip_int8_ms"] if tip8 is not None else None,
           "puncture_weights": str(PUNCTURE_WEIGHTS) if shipped else "random init (no shipped weights: timing only)"}
    print(f"perception: tip {med['tip_ms']:.1f} ms + NCC {med['ncc_ms']:.2f} ms + retina motion {med['retina_ms']:.2f} ms"
          f" + puncture {med['puncture_ms']:.1f} ms "
          f"x 7/30 = {frame_ms:.1f} ms per frame ({out['ratio_to_budget']:.2f} of the 33 ms budget; "
          f"{len(frames)} frames, networks on {out['device']}, {out['torch_threads']} torch threads, tip network "
          f"{tip.precision}, puncture network "
          f"{'bfloat16' if out['puncture_bf16'] else 'float32'}"
          f"{'' if shipped else ', puncture net random init: no ' + str(PUNCTURE_WEIGHTS.name) + ' yet'})")
    if tip8 is not None:
        print(f"perception with the int8 tip network ({med['tip_int8_ms']:.1f} ms): {out['frame_ms_tip_int8']:.1f} ms "
              f"per frame ({out['frame_ms_tip_int8'] / out['budget_ms']:.2f} of the budget)")
    return out


def _progress(label: str):
    def show(i: int, n: int):
        if i == n or i % max(n // 20, 1) == 0:
            print(f"{label}: {i}/{n}", flush=True)
    return show


def _tip_set(folder: Path, split: str, n: int, start: int = 0, vein_share: float = 0.0,
             junction_share: float = 0.0, heights_um: tuple[float, float] | None = None) -> Path:
    """The rendered tip set at ``folder``, rendered first if it is not there."""
    from rvc.sim.datasets import HELDOUT_SEEDS, TRAIN_SEEDS, write_tip_set

    if (folder / "labels.jsonl").is_file() and len((folder / "labels.jsonl").read_text().splitlines()) >= n:
        return folder
    seeds = TRAIN_SEEDS if split == "train" else HELDOUT_SEEDS
    return write_tip_set(load_scenario(), folder, n, seeds, start, progress=_progress(f"render {split} tips"),
                         vein_share=vein_share, junction_share=junction_share, heights_um=heights_um)


def _site_shares(args) -> dict:
    """``--vein-share``, ``--junction-share`` and ``--heights``, checked before anything is rendered."""
    for name in ("vein_share", "junction_share"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    heights = args.heights
    if heights is not None and not (-60.0 <= heights[0] < heights[1] <= 1600.0):
        raise ValueError(f"--heights must be LO < HI within -60..1600 um (pressing in up to 60 um), got "
                         f"{heights[0]:g} {heights[1]:g}")
    return {"vein_share": args.vein_share, "junction_share": args.junction_share,
            "heights_um": None if heights is None else (float(heights[0]), float(heights[1]))}


def _dataset(args) -> int:
    if args.kind == "puncture":
        return _puncture_dataset(args)
    if args.procedures is not None:
        return _procedure_tip_set(args)
    if args.phases is not None:
        raise ValueError("--phases picks the frames of --procedures: give --procedures EYES too")
    n = args.n or 1500
    _tip_set(Path(args.out), args.split, n, args.start or 0, **_site_shares(args))
    heights = "" if args.heights is None else f", tips {args.heights[0]:g}-{args.heights[1]:g} um over the tissue"
    print(f"tip set ({args.split}, {n} images, {100 * args.vein_share:.0f}% over veins along the needle, "
          f"{100 * args.junction_share:.0f}% of those near a junction{heights}) in {args.out}")
    return 0


def _procedure_tip_set(args) -> int:
    import torch

    from rvc.trials.procedure_frames import PROCEDURE_EYES, write_procedure_tip_set

    if args.split != "train":
        raise ValueError("--procedures writes training frames only (its eyes are never held out)")
    if args.procedures > 200:  # at least 1: its argparse type
        raise ValueError(f"--procedures must be 1..200 eyes, got {args.procedures}")
    phases = None
    if args.phases is not None:
        from rvc.procedure.navigation import Phase

        phases = frozenset(p.strip() for p in args.phases.split(","))
        if bad := sorted(phases - {p.value for p in Phase}):
            raise ValueError(f"--phases: unknown phase {', '.join(bad)} (phases: {', '.join(p.value for p in Phase)})")
    torch.set_num_threads(1)
    start = args.start or 0

    def show(k, n, frames, misses):
        print(f"procedure eyes: {k}/{n}, {frames} frames kept ({misses} tracker misses)", flush=True)

    write_procedure_tip_set(load_scenario(), Path(args.out), args.procedures, start=start, progress=show, phases=phases)
    print(f"procedure tip set (eyes {PROCEDURE_EYES.start + start}.., 6 procedures each) in {args.out}")
    return 0


PUNCTURE_SEED_OFFSET = 2000  # puncture events start here in TRAIN_SEEDS / HELDOUT_SEEDS (dataset split)


def _puncture_dataset(args) -> int:
    from rvc.sim.datasets import HELDOUT_SEEDS, TRAIN_SEEDS
    from rvc.sim.sequences import write_puncture_set

    n = args.n or (220 if args.split == "train" else 50)
    seeds = TRAIN_SEEDS if args.split == "train" else HELDOUT_SEEDS
    start = PUNCTURE_SEED_OFFSET if args.start is None else args.start
    lo, hi = args.speeds
    if not 0 < lo <= hi <= 2.0:
        raise ValueError(f"--speeds must be 0 < LO <= HI <= 2 mm/s, got {lo} {hi}")
    a_lo, a_hi = args.approach
    if not -200 <= a_lo <= a_hi <= 200:
        raise ValueError(f"--approach must be -200 <= LO <= HI <= 200 um, got {a_lo} {a_hi}")
    write_puncture_set(load_scenario(), Path(args.out), n, seeds, start, speed_range=(lo * 1e-3, hi * 1e-3),
                       approach_m=(a_lo * 1e-6, a_hi * 1e-6), off_vein_share=args.off_vein_share,
                       progress=_progress(f"render {args.split} puncture events"))
    print(f"puncture set ({args.split}, {n} events at {lo:g}-{hi:g} mm/s, lowering stopped {a_lo:g} to {a_hi:g} um "
          f"past the first contact, {100 * args.off_vein_share:.0f}% off-vein negatives, seeds {seeds.start + start}..) "
          f"in {args.out}")
    return 0


TRAIN_DEFAULTS = {
    "tip": {"data": "data/tip", "n": 1500, "steps": 1500, "lr": 2e-3, "batch": 16, "out": "models/tip_net.pt"},
    "puncture": {"data": "data/puncture", "steps": 3000, "lr": 3e-3, "batch": 32, "out": "models/puncture_net.pt"},
    "puncture-full": {"data": "data/puncture", "steps": 700, "lr": 1e-3, "batch": 2, "out": "models/puncture_net.pt"},
}


def _train_puncture(args) -> int:
    from rvc.perception.puncture_train import train_puncture, train_puncture_head

    if args.stage == "head":
        facts = train_puncture_head(Path(args.data) / "train", Path(args.out), Path(args.encoder_init or "models/tip_net.pt"),
                                    steps=args.steps, n=args.n, batch=args.batch, lr=args.lr, seed=args.seed,
                                    looks=args.looks, log=lambda m: print(m, flush=True), device=args.device)
        print(json.dumps(facts), flush=True)
        return 0
    facts = train_puncture(Path(args.data) / "train", Path(args.out), steps=args.steps, n=args.n, batch=args.batch,
                           lr=args.lr, seed=args.seed, init=Path(args.init) if args.init else None,
                           encoder_init=Path(args.encoder_init) if args.encoder_init else None,
                           save_every=args.save_every, log=lambda m: print(m, flush=True), device=args.device)
    print(json.dumps(facts), flush=True)
    return 0


def _train(args) -> int:
    import torch

    from rvc.perception.tip_train import train_tip

    defaults = "puncture-full" if args.kind == "puncture" and args.stage == "full" else args.kind
    for k, v in TRAIN_DEFAULTS[defaults].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    torch.set_num_threads(args.threads)
    args.device = _device(args)
    if args.kind == "puncture":
        if args.also:
            raise ValueError("--also is for the tip network: the puncture network trains on one --data folder")
        return _train_puncture(args)
    data = Path(args.data)
    train_dir = _tip_set(data / "train", "train", args.n)
    facts = train_tip(train_dir, Path(args.out), steps=args.steps, batch=args.batch, seed=args.seed, lr=args.lr,
                      init=Path(args.init) if args.init else None, crop=args.crop,
                      log=lambda m: print(m, flush=True), device=args.device,
                      extra_dirs=tuple(Path(d) / "train" for d in args.also))
    print(json.dumps(facts))
    from rvc.perception.int8 import ranges_path

    if (stale := ranges_path(Path(args.out))).is_file():
        stale.unlink()  # calibrated for the weights just replaced
        print(f"removed {stale}: the new weights run in float until `rvc quantize --weights {args.out}`")
    return 0


CONTACT_CARD = Path("models/contact_ncc.json")


def _contact_sequences(scenario, n: int, seeds: range, start: int, speed: float):
    """``n`` contact sequences lowered at ``speed`` m/s."""
    from rvc.sim.sequences import contact_sequence

    show = _progress("render contact sequences")
    out, k = [], start
    while len(out) < n:
        try:
            out.append(contact_sequence(scenario, seeds[k], speed=speed))
        except RuntimeError as e:  # an eye with no vein near the view is no example
            print(f"skipped: {e}")
        k += 1
        show(len(out), n)
    return out


def _tune(args) -> int:
    from rvc.perception.contact_tune import drop_curve, score, tune_gamma
    from rvc.sim.datasets import TRAIN_SEEDS
    from rvc.sim.sequences import LOWER_SPEED

    seqs = _contact_sequences(load_scenario(args.scenario), args.examples, TRAIN_SEEDS, 5000, LOWER_SPEED)
    curves = [drop_curve(s, args.template_px, args.roi_px) for s in seqs]
    gamma = tune_gamma(curves, seqs)
    expected = score(curves, seqs, gamma)
    card = {"detector": "NCC (TM_CCOEFF_NORMED) contact detector", "gamma": gamma, "template_px": args.template_px,
            "roi_px": args.roi_px, "examples": args.examples, "example_seeds": f"{TRAIN_SEEDS.start + 5000}..",
            "rule": "smallest gamma no example reaches before its true contact, plus 0.01",
            "expected": expected, "command": f"rvc tune contact --examples {args.examples}"}
    CONTACT_CARD.parent.mkdir(exist_ok=True)
    CONTACT_CARD.write_text(json.dumps(card, indent=2))
    o = expected["overshoot_um"] or {"mean": float("nan"), "max": float("nan")}
    print(f"gamma = {gamma:.3f} from {args.examples} examples; expected overshoot mean {o['mean']:.0f} um, "
          f"max {o['max']:.0f} um; written to {CONTACT_CARD}")
    return 0


def _eval_contact(args) -> dict:
    from rvc.perception.contact_tune import drop_curve, first_detection, score, score_detections, slide_detection
    from rvc.perception.tip_detector import TipDetector
    from rvc.procedure.navigation import ProcedureParams
    from rvc.sim.datasets import HELDOUT_SEEDS
    from rvc.sim.sequences import LOWER_SPEED

    if not CONTACT_CARD.is_file():
        raise RuntimeError(f"{CONTACT_CARD} not found: run `rvc tune contact` first")
    card = json.loads(CONTACT_CARD.read_text())
    if args.lower_speed is not None and not 0 < args.lower_speed <= 2:
        raise ValueError(f"--lower-speed must be in (0, 2] mm/s, got {args.lower_speed}")
    speed = args.lower_speed * 1e-3 if args.lower_speed is not None else LOWER_SPEED
    seqs = _contact_sequences(load_scenario(args.scenario), args.n, HELDOUT_SEEDS, args.start, speed)
    curves = [drop_curve(s, card["template_px"], card["roi_px"]) for s in seqs]
    ncc = [first_detection(c, card["gamma"]) for c in curves]
    tip = TipDetector(reacquire_below=0.05, device=args.device)
    params = ProcedureParams()
    slide_px, across_px = params.contact_slide_px, params.contact_slide_across_px
    slide = [slide_detection(s, tip, slide_px, across_px) for s in seqs]
    either = [min((k for k in pair if k is not None), default=None) for pair in zip(ncc, slide)]
    result = {"kind": "contact", "roi_centre": "true tip pixel (the tip detector is scored by rvc eval tip)",
              "lowering_speed_mm_s": speed * 1e3, **score(curves, seqs, card["gamma"]),
              "tip_slide": {"threshold_px": slide_px, "across_px": across_px, "tip": "shipped tip network",
                            **score_detections(slide, seqs)},
              "either": score_detections(either, seqs)}
    for name, r in (("NCC", result), ("tip slide", result["tip_slide"]), ("either (the procedure)", result["either"])):
        o = r["overshoot_um"] or {"mean": float("nan"), "max": float("nan")}
        print(f"contact by {name}: {r['detected']}/{r['n']} detected, {r['early']} early, {r['missed']} missed; "
              f"overshoot mean {o['mean']:.0f} um, max {o['max']:.0f} um at {speed * 1e3:.2f} mm/s (paper: 39 / 82)")
    return result


EVAL_POST_S = 1.0  # held-out puncture sequences run this long past the true puncture


def _puncture_sequences(scenario, n: int, seeds: range, start: int, speed: float):
    """Yield ``n`` fresh puncture sequences (one at a time: each holds its full frames)."""
    from rvc.sim.sequences import puncture_sequence

    show, made, k = _progress("render and score puncture sequences"), 0, start
    while made < n:
        try:
            seq = puncture_sequence(scenario, seeds[k], speed=speed, post_s=(EVAL_POST_S, EVAL_POST_S))
        except RuntimeError as e:  # no vein near the view, or the tip met no vein wall
            print(f"skipped: {e}")
        else:
            yield seq
            made += 1
            show(made, n)
        k += 1


def _eval_puncture(args) -> dict:
    import torch

    from rvc.perception.puncture_detector import PunctureDetector
    from rvc.perception.puncture_eval import evaluate_puncture
    from rvc.sim.datasets import HELDOUT_SEEDS
    from rvc.sim.sequences import INSERT_SPEED

    if args.tracker_jitter is not None and not args.set:
        raise ValueError("--tracker-jitter re-centres the crops of a rendered set: give --set D too")
    torch.set_num_threads(args.threads)
    detector = PunctureDetector(Path(args.weights) if args.weights else None, device=args.device)
    if args.set:
        from rvc.perception.puncture_eval import evaluate_puncture_set

        result = {"kind": "puncture", "set": args.set,
                  "crop_centre": "true tip pixel" if args.tracker_jitter is None else
                  f"true tip pixel plus the tracker's scatter (seed {args.tracker_jitter})",
                  **evaluate_puncture_set(detector, Path(args.set), args.tracker_jitter)}
        z = result["dz_implied_um"] or {"mean": float("nan"), "max": float("nan")}
        d = result["delay_s"] or {"median": float("nan")}
        neg = result["negatives"]
        print(f"puncture ({args.set}{', crops with the tracker scatter' if args.tracker_jitter is not None else ''}): "
              f"{result['detected']}/{result['n']} detected, {result['early']} early, "
              f"{result['missed']} missed; delay median {d['median']:.3f} s; Dz implied mean {z['mean']:.1f} um, "
              f"max {z['max']:.1f} um (paper: 11 / 26)"
              + (f"; fired on {neg['false_fires']} of {neg['n']} insertions that never punctured" if neg["n"] else ""))
        return result
    seqs = _puncture_sequences(load_scenario(args.scenario), args.n, HELDOUT_SEEDS, args.start, INSERT_SPEED)
    result = {"kind": "puncture", "scenario": args.scenario or "default",
              "heldout_seeds": f"{HELDOUT_SEEDS.start}+{args.start}", "insertion_speed_mm_s": INSERT_SPEED * 1e3,
              "crop_centre": "true tip pixel (the tip detector is scored by rvc eval tip)",
              "detector_armed": "at the start of insertion, 0-20 um past the true first contact",
              "window_s": f"{EVAL_POST_S} s past the true puncture (no detection by then: missed)",
              "delay": "exposure time of the frame the detector fired on minus the true puncture time",
              "dz": "implied = delay x speed x |dir_z|; robot = kinematic tip descent since the puncture; "
                    "tip = true tip descent since the wall gave (includes the pop)",
              **evaluate_puncture(detector, seqs)}
    d, z = result["delay_s"] or {"median": float("nan"), "max": float("nan")}, result["dz_implied_um"]
    z = z or {"mean": float("nan"), "max": float("nan")}
    print(f"puncture: {result['detected']}/{result['n']} detected, {result['early']} early (false detection before "
          f"the true puncture), {result['missed']} missed; delay median {d['median']:.3f} s, max {d['max']:.3f} s; "
          f"Dz implied mean {z['mean']:.1f} um, max {z['max']:.1f} um at {INSERT_SPEED * 1e3:.3f} mm/s (paper: 11 / 26)")
    return result


def _eval(args) -> int:
    if args.kind != "puncture" and (args.set or args.tracker_jitter is not None):
        raise ValueError(f"--set and --tracker-jitter score the puncture network, not the {args.kind} detector")
    if args.kind != "contact" and args.lower_speed is not None:
        raise ValueError(f"--lower-speed sets the contact sequences' lowering, not the {args.kind} data's")
    args.device = _device(args)
    if args.kind == "puncture":
        result = _eval_puncture(args)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
        return 0
    if args.kind == "contact":
        result = _eval_contact(args)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
        return 0
    import torch

    from rvc.perception.tip_detector import TipDetector
    from rvc.perception.tip_eval import evaluate_tip
    from rvc.sim.datasets import HELDOUT_SEEDS, tip_samples

    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario)
    detector = TipDetector(Path(args.weights) if args.weights else None, int8=args.int8, device=args.device)
    shares = _site_shares(args)
    samples = tip_samples(scenario, args.n, HELDOUT_SEEDS, start=args.start, **shares)
    result = {"kind": "tip", "scenario": args.scenario or "default", "heldout_seeds": f"{HELDOUT_SEEDS.start}+{args.start}",
              "precision": detector.precision, **shares,
              **evaluate_tip(detector, samples, np.random.default_rng(args.start))}
    for mode in ("track", "acquire"):
        m = result[mode]
        print(f"tip {mode}: median {m['median_px']:.2f} px, p95 {m['p95_px']:.2f} px, "
              f"low-confidence {100 * m['low_confidence_rate']:.1f}% ({m['median_ms']:.0f} ms/frame, {detector.precision})")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


def _quantize(args) -> int:
    """Activation ranges for the int8 tip network (:mod:`rvc.perception.int8`) from frames of training
    worlds: a tracking crop about each tip, up to 40 px off as at run time, and every fifth frame whole."""
    import torch

    from rvc.perception.int8 import calibrate, ranges_path, save_ranges
    from rvc.perception.tip_detector import DEFAULT_WEIGHTS
    from rvc.perception.tip_net import TipNet, image_tensor
    from rvc.perception.weights import load_weights
    from rvc.sim.datasets import TRAIN_SEEDS, tip_samples

    torch.set_num_threads(args.threads)
    weights = Path(args.weights) if args.weights else DEFAULT_WEIGHTS
    net = load_weights(TipNet(), weights)
    rng = np.random.default_rng(args.start)
    roi = 128
    show = _progress("calibration frames")

    def inputs():
        samples = tip_samples(load_scenario(args.scenario), args.n, TRAIN_SEEDS, start=args.start,
                              vein_share=args.vein_share)
        for k, (image, (u, v), _) in enumerate(samples):
            x0 = int(np.clip(round(u + rng.uniform(-40, 40) - roi / 2), 0, image.shape[1] - roi))
            y0 = int(np.clip(round(v + rng.uniform(-40, 40) - roi / 2), 0, image.shape[0] - roi))
            yield image_tensor(image[y0:y0 + roi, x0:x0 + roi])
            if k % 5 == 0:
                yield image_tensor(image)
            show(k + 1, args.n)

    out = ranges_path(weights) if args.out is None else Path(args.out)
    save_ranges(calibrate(net, inputs()), out)
    print(f"int8 activation ranges of {weights.name} from {args.n} training frames (worlds {TRAIN_SEEDS.start}"
          f"+{args.start}..): {out}")
    return 0


def _compare(args) -> int:
    from rvc.trials.compare import write_comparison

    print(f"written {write_comparison([Path(f) for f in args.folders], Path(args.out))}")
    return 0


def _trials(args) -> int:
    from rvc.trials.campaign import run_campaign
    from rvc.trials.report import wall_use_text

    if args.per_eye is None:
        args.per_eye = {"autonomous": 6, "assisted": 8, "freehand": 2}[args.mode]
    if args.protocol == "console" and args.mode != "autonomous":
        raise ValueError("--protocol console starts autonomous trials from the console's bench; the operator "
                         "modes have their own start")
    mpc = "none" if args.no_mpc else "all" if args.mpc or args.protocol == "console" else "paper"
    s = run_campaign(load_scenario(args.scenario), args.eyes, args.per_eye, mpc, args.jobs, Path(args.out), args.mode,
                     int8=args.int8, network_stops=args.network_stops, device=_device(args), protocol=args.protocol)
    fmt = lambda d: "-" if d is None else f"mean {d['mean']:.1f}, max {d['max']:.1f}"  # noqa: E731
    print(f"{s['n_success']}/{s['n_trials']} success, {s['double_punctures']} double punctures, {s['aborted']} aborted; "
          f"xy error um {fmt(s['xy_error_um'])} (paper 9 / 16); RCM error um {fmt(s['rcm_error_um'])} (paper max 22); "
          f"duration MPC s {fmt(s['duration_mpc_s'])} (paper mean 35); contact overshoot um "
          f"{fmt(s['contact_overshoot_um'])} (paper 39 / 82); puncture Dz um {fmt(s['puncture_overshoot_dz_um'])} "
          f"(paper 11 / 26); {s['realtime_factor']:.2f}x real time ({wall_use_text(s)}); written to {args.out}")
    for cause, n in s["failures"].items():
        print(f"  {n:3d}  {cause}")
    return 0


def _faults(args) -> int:
    from rvc.trials.faults import FAULTS, PHASES, run_fault_campaign

    kinds = list(FAULTS) if args.kinds is None else [k.strip() for k in args.kinds.split(",") if k.strip()]
    phases = list(PHASES) if args.phases is None else [k.strip() for k in args.phases.split(",") if k.strip()]
    base = load_scenario(args.scenario)
    seeds = [base.seed + 100 + k for k in range(args.seeds)]

    def show(r):
        state = ("not reached" if not r["injected"] else "COMPLETED" if r["completed"] else
                 "safe stop" if r["safe_stop"] else r["outcome"])
        site = f" site {r['site'] + 1}" if r["site"] else ""  # the procedure ended before the phase at the first
        print(f"{r['kind']:>22} in {r['phase']:<6} seed {r['seed']}{site}: {state}"
              f"{' (detected)' if r['detected'] else ''} - {r['message'] or '-'}"
              f"{'  UNSAFE: ' + ', '.join(r['unsafe']) if r['unsafe'] else ''}", flush=True)

    from functools import partial

    from rvc.trials.campaign import real_detectors

    s = run_fault_campaign(base, kinds, phases, seeds, Path(args.out), partial(real_detectors, device=_device(args)),
                           progress=show, jobs=args.jobs)
    print(f"{s['faults_injected']} faults injected ({s['not_reached']} runs ended before the phase), "
          f"{s['detected']}/{s['must_detect']} detected, {s['safe_stops']} safe stops, "
          f"{s['completed_despite_fault']} completed despite the fault, {s['unexplained_stops']} stops without a "
          f"reason, {s['sites_retried']} runs at a second or third site, unsafe events {s['unsafe_total']} "
          f"{s['unsafe_events']}; written to {args.out}/summary.json")
    for ph, row in s["by_phase"].items():
        print(f"  {ph}: reached on {len(row['eyes_reached'])} of {len(row['eyes'])} eyes, {row['injected']} injected, "
              f"{row['detected']}/{row['must_detect']} detected, {row['safe_stops']} safe stops, "
              f"{row['completed']} completed, unsafe {row['unsafe_events']}")
    return 0 if s["unsafe_total"] == 0 and s["unexplained_stops"] == 0 else 1


def _replay(args) -> int:
    from rvc.procedure.recording import describe, open_recording

    path = Path(args.recording)
    if path.is_dir() and not (path / "meta.json").exists():  # a folder of recordings: each of them
        found = sorted(p for p in path.iterdir() if (p / "meta.json").is_file())
        if not found:
            raise ValueError(f"{path}: neither a recording nor a folder of recordings (no meta.json in it or below)")
        for folder in found:
            print(describe(open_recording(folder, images=False)), flush=True)
        return 0
    print(describe(open_recording(path, images=False)))
    return 0


def _console(args) -> int:
    from functools import partial

    from app.server import serve
    from rvc.trials.campaign import real_detectors

    if args.record_dir and not args.replay:
        _check_writable("--record-dir", args.record_dir)
    console = serve(load_scenario(args.scenario), args.host, args.port, args.allow_remote, args.passcode,
                    detectors=partial(real_detectors, int8=args.int8, device=_device(args)), feed_fps=args.feed_fps,
                    replay=Path(args.replay) if args.replay else None,
                    record_dir=None if args.record_dir == "" else Path(args.record_dir))
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        print("stopping the console: the robot stops", flush=True)
    finally:
        console.close()
    return 0


def _add_device(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="auto", help="where the networks run: auto (a CUDA GPU if PyTorch sees "
                        "one, else the CPU; the default), cpu, cuda or cuda:N")


def _add_precision(parser: argparse.ArgumentParser) -> None:
    """``--int8`` / ``--float``: the tip networks quantised or in float; neither: int8 where it can
    run (rvc.perception.tip_detector.int8_available), float elsewhere."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--int8", dest="int8", action="store_const", const=True, default=None,
                   help="the tip networks quantised to int8 (the default on a CPU with the x86 int8 kernels)")
    g.add_argument("--float", dest="int8", action="store_const", const=False,
                   help="the tip networks in float (bfloat16 where the CPU has it, float32 on a GPU)")


def _add_heights(parser: argparse.ArgumentParser) -> None:
    """``--heights LO HI`` of ``rvc dataset tip`` and ``rvc eval tip`` (checked by :func:`_site_shares`)."""
    parser.add_argument("--heights", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                        help="tip: the tip's height over the tissue drawn uniformly from this range, um (negative: "
                             "pressing in; default: the four bands pressing, 0-150, 150-600, 600-1600 um)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rvc", description="Autonomous retinal vein cannulation (simulated SHER bench)")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render microscope frames of a scripted needle path")
    r.add_argument("--scenario", default=None, help="scenario TOML (default: the shipped default)")
    r.add_argument("--frames", type=COUNT, default=300)
    r.add_argument("--out", required=True, help="output folder for frame_NNNN.png and truth.jsonl")
    r.set_defaults(func=_render)

    d = sub.add_parser("dataset", help="render a labelled tip image set from the simulator")
    d.add_argument("kind", choices=["tip", "puncture"])
    d.add_argument("--split", choices=["train", "heldout"], default="train", help="seed range: never shared")
    d.add_argument("--n", type=COUNT, default=None, help="images (tip: 1500) or events (puncture: 220 train, 50 heldout)")
    d.add_argument("--start", type=INDEX, default=None, help="offset into the split's seed range (tip: default 0, "
                   f"puncture: default {PUNCTURE_SEED_OFFSET}; puncture writers on disjoint offsets can share --out)")
    d.add_argument("--vein-share", type=float, default=0.0, help="tip: share of images with the tip where a "
                   "procedure puts it, near a vein running along the needle (the rest anywhere in the field)")
    d.add_argument("--junction-share", type=float, default=0.0, help="tip: share of those vein sites within 0.15 mm "
                   "of where the vein meets another vessel")
    _add_heights(d)
    d.add_argument("--procedures", type=COUNT, default=None, metavar="EYES",
                   help="tip: frames of the autonomous procedure itself, six back to back on each of EYES eyes "
                   "(every 4th frame and every tracker miss over 4 px; --start offsets the eye numbers)")
    d.add_argument("--phases", default=None, metavar="P1,P2",
                   help="tip, with --procedures: keep only frames of these phases (e.g. align,lower,contact: "
                        "the free-space network's, without the insertion's)")
    d.add_argument("--speeds", type=float, nargs=2, default=(0.05, 0.3), metavar=("LO", "HI"),
                   help="puncture: insertion speeds drawn from this range, mm/s (default 0.05 0.3)")
    d.add_argument("--approach", type=float, nargs=2, default=(0.0, 20.0), metavar=("LO", "HI"),
                   help="puncture: the lowering stops this far past the true first contact, um, drawn from the range "
                        "(negative: above the surface, the insertion starts in free space; default 0 20)")
    d.add_argument("--off-vein-share", type=float, default=0.0, metavar="F",
                   help="puncture: share of negative events inserted into bare retina beside the vein (never punctured)")
    d.add_argument("--out", required=True)
    d.set_defaults(func=_dataset)

    t = sub.add_parser("train", help="train a perception network on simulator data (long: run in the background)")
    t.add_argument("kind", choices=["tip", "puncture"])
    t.add_argument("--data", default=None, help="dataset folder, with train/ in it (tip: data/tip, rendered there "
                                                 "first if missing; puncture: data/puncture, from `rvc dataset puncture`)")
    t.add_argument("--also", nargs="+", default=[], metavar="DIR",
                   help="tip: more dataset folders like --data's (train/ in each, from `rvc dataset tip --out DIR/train`), "
                        "trained on together with it")
    t.add_argument("--n", type=COUNT, default=None, help="training images (tip: 1500) or events (puncture: all)")
    t.add_argument("--steps", type=COUNT, default=None, help="tip: 1500, puncture: 3000 head, 700 full")
    t.add_argument("--seed", type=INDEX, default=0)
    t.add_argument("--threads", type=COUNT, default=2)
    t.add_argument("--lr", type=float, default=None, help="peak learning rate of the one-cycle schedule (tip: 2e-3, puncture: 3e-3 head, 1e-3 full)")
    t.add_argument("--init", default=None, help="continue from these weights instead of from scratch")
    t.add_argument("--encoder-init", default=None, help="puncture: start the encoder from these tip-network weights (head stage: models/tip_net.pt)")
    t.add_argument("--batch", type=COUNT, default=None, help="images (tip: 16) or clips (puncture: 32 head, 2 full) per step")
    t.add_argument("--stage", choices=["head", "full"], default="head",
                   help="puncture: head = encoder from the tip network, frozen, recurrent head trained on cached "
                        "features (minutes); full = end to end with the paper's loss from --init (hours)")
    t.add_argument("--looks", type=COUNT, default=3, help="puncture head: cached looks per event (1 as rendered + augmented)")
    t.add_argument("--crop", type=_at_least(32), default=128, help="tip: side of the training crops, px")
    t.add_argument("--save-every", type=COUNT, default=50, help="puncture: checkpoint to --out every this many steps")
    t.add_argument("--out", default=None, help="tip: models/tip_net.pt, puncture: models/puncture_net.pt")
    _add_device(t)
    t.set_defaults(func=_train)

    e = sub.add_parser("eval", help="evaluate a shipped model on freshly rendered held-out data")
    e.add_argument("kind", choices=["tip", "contact", "puncture"])
    e.add_argument("--scenario", default=None)
    e.add_argument("--n", type=COUNT, default=300, help="images (tip) or sequences (contact, puncture: use 50)")
    e.add_argument("--start", type=INDEX, default=1000, help="offset into the held-out seed range")
    e.add_argument("--weights", default=None)
    e.add_argument("--vein-share", type=float, default=0.0, help="tip: share of images with the tip near a vein "
                   "running along the needle, as in a procedure (see rvc dataset tip)")
    e.add_argument("--junction-share", type=float, default=0.0, help="tip: share of those near a vessel junction")
    _add_heights(e)
    e.add_argument("--set", default=None, help="puncture: score on this rendered held-out set (rvc dataset puncture --split heldout) instead of rendering fresh sequences")
    e.add_argument("--lower-speed", type=float, default=None, metavar="MM_S",
                   help="contact: lower at this speed (mm/s; default 0.2, as the shipped card's data)")
    e.add_argument("--tracker-jitter", type=INDEX, default=None, metavar="SEED",
                   help="puncture --set: crops re-centred off the tip as the tracker's estimate scatters (seeded)")
    _add_precision(e)
    e.add_argument("--threads", type=COUNT, default=2)
    e.add_argument("--out", required=True, help="metrics JSON")
    _add_device(e)
    e.set_defaults(func=_eval)

    q = sub.add_parser("quantize", help="calibrate the int8 tip network's activation ranges on training frames")
    q.add_argument("--scenario", default=None)
    q.add_argument("--n", type=COUNT, default=128, help="training frames (a tracking crop each, every fifth whole)")
    q.add_argument("--start", type=INDEX, default=5000, help="offset into the training seed range")
    q.add_argument("--vein-share", type=float, default=0.6, help="share of tips near a vein along the needle")
    q.add_argument("--weights", default=None, help="float weights (default: the shipped tip network)")
    q.add_argument("--threads", type=COUNT, default=2)
    q.add_argument("--out", default=None, help="ranges file (default: beside the weights, NAME.int8.pt)")
    q.set_defaults(func=_quantize)

    u = sub.add_parser("tune", help="choose the NCC contact threshold gamma from example contacts")
    u.add_argument("kind", choices=["contact"])
    u.add_argument("--scenario", default=None)
    u.add_argument("--examples", type=COUNT, default=14, help="example contacts (the paper used 14)")
    u.add_argument("--template-px", type=int, default=48)
    u.add_argument("--roi-px", type=int, default=128)
    u.set_defaults(func=_tune)

    c = sub.add_parser("trials", help="run a cannulation campaign headless (the paper's 24-trial protocol)")
    c.add_argument("--scenario", default=None)
    c.add_argument("--eyes", type=COUNT, default=4)
    c.add_argument("--per-eye", type=COUNT, default=None,
                   help="trials per eye (default as in the paper: 6 autonomous, 8 assisted, 2 free-hand on 4 eyes)")
    c.add_argument("--mode", choices=["autonomous", "assisted", "freehand"], default="autonomous",
                   help="who performs the trials: the system, or the modelled surgeon with the SHER or free-hand")
    g = c.add_mutually_exclusive_group()
    g.add_argument("--no-mpc", action="store_true", help="every trial without MPC")
    g.add_argument("--mpc", action="store_true", help="every trial with MPC (default: the first half without)")
    c.add_argument("--jobs", type=COUNT, default=1, help="eyes run in parallel processes")
    c.add_argument("--protocol", choices=["paper", "console"], default="paper",
                   help="paper: before each trial the operator brings the needle near the target (the paper's "
                        "experiments); console: the needle starts where the console hands it over and each next "
                        "site is clicked from where the last one's retraction left it, every trial with MPC")
    _add_precision(c)
    c.add_argument("--network-stops", action="store_true",
                   help="the puncture network's fire ends the insertion, as in the paper (default: it advises; the "
                        "tip-retreat cue and the insertion cap end it)")
    _add_device(c)
    c.add_argument("--out", required=True)
    c.set_defaults(func=_trials)

    c = sub.add_parser("compare", help="comparison report of campaigns (autonomous vs assisted vs free-hand)")
    c.add_argument("folders", nargs="+", help="campaign folders written by rvc trials")
    c.add_argument("--out", required=True)
    c.set_defaults(func=_compare)

    f = sub.add_parser("faults", help="fault-injection campaign: every fault kind x phase x seed (issue 7)")
    f.add_argument("--scenario", default=None)
    f.add_argument("--kinds", default=None, help="comma-separated fault kinds (default: all, and operator_estop)")
    f.add_argument("--phases", default=None,
                   help="comma-separated phases the fault strikes in (default: align,lower,insert,hold)")
    f.add_argument("--seeds", type=COUNT, default=1, help="eyes per kind and phase")
    f.add_argument("--jobs", type=COUNT, default=1, help="runs in parallel processes")
    _add_device(f)
    f.add_argument("--out", required=True)
    f.set_defaults(func=_faults)

    o = sub.add_parser("console", help="serve the browser console against the simulated SHER")
    o.add_argument("--scenario", default=None, help="scenario TOML (default: the shipped default)")
    o.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    o.add_argument("--port", type=int, default=8080)
    o.add_argument("--allow-remote", action="store_true", help="allow a --host reachable from other machines "
                                                                 "(taking control then needs the operator passcode)")
    o.add_argument("--passcode", default=None, help="operator passcode to take control (with --allow-remote it is "
                                                    "required: default a random one, printed)")
    _add_precision(o)
    o.add_argument("--feed-fps", type=float, default=30.0, help="most feed frames per second pushed to browsers "
                                                               "(lower it for slow browsers, e.g. software WebGL)")
    o.add_argument("--replay", default=None, help="replay a recording (a folder the console recorded, or "
                   "D/recordings/trial_NN.json from rvc trials: its video, telemetry and eye) instead of the simulator")
    o.add_argument("--record-dir", default="recordings", help="each procedure's video, telemetry and events are "
                   "written here as they happen, a folder per procedure (default ./recordings; '' records nothing)")
    _add_device(o)
    o.set_defaults(func=_console)

    y = sub.add_parser("replay", help="print what happened in a recorded procedure (a console recording, also one "
                                      "cut short by a crash, or D/recordings/trial_NN.json)")
    y.add_argument("recording", help="a recording folder, a folder of them, or a campaign trial_NN.json")
    y.set_defaults(func=_replay)

    b = sub.add_parser("bench", help="time the hot paths")
    b.add_argument("--scenario", default=None)
    b.add_argument("--frames", type=COUNT, default=200)
    b.add_argument("--threads", type=COUNT, default=2, help="torch threads of the perception timing")
    b.add_argument("--out", default=None, help="write the figures as JSON here")
    b.add_argument("--campaign-eyes", type=INDEX, default=4,
                   help="eyes of the campaign timed for its real-time factor (default the paper's 4; 0: none)")
    b.add_argument("--campaign-per-eye", type=COUNT, default=6, help="trials per eye of that campaign (the paper's 6)")
    b.add_argument("--jobs", type=COUNT, default=2, help="eyes of that campaign run in parallel processes")
    _add_device(b)
    b.set_defaults(func=_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "out", None) is not None:
            _check_writable("--out", args.out)
        return args.func(args)
    except (ScenarioError, ValueError, RuntimeError, OSError) as e:
        print(f"rvc {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
