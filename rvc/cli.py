"""The ``rvc`` command line (DESIGN.md, contracts)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from rvc.config import ScenarioError, load_scenario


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
    times = []
    for _ in range(args.frames):
        scene = world.render_scene(world.clock.now())
        t0 = time.perf_counter()
        world.renderer.render(scene, world.camera_state)
        times.append((time.perf_counter() - t0) * 1e3)
        world.robot.command_velocity(np.array([0, 0, -0.3e-3, 0, 0]))
        world.step(world.frame_period)
    render = {"median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)), "frames": len(times)}
    result = {"render": render}
    print(f"render: median {render['median_ms']:.2f} ms, p95 {render['p95_ms']:.2f} ms per 640x480 frame "
          f"({render['median_ms'] / 10.0:.2f} x the 10 ms target, {render['median_ms'] / 33.3:.2f} x the 33 ms frame)")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


def _progress(label: str):
    def show(i: int, n: int):
        if i == n or i % max(n // 20, 1) == 0:
            print(f"{label}: {i}/{n}", flush=True)
    return show


def _tip_set(folder: Path, split: str, n: int) -> Path:
    """The rendered tip set at ``folder``, rendered first if it is not there."""
    from rvc.sim.datasets import HELDOUT_SEEDS, TRAIN_SEEDS, write_tip_set

    if (folder / "labels.jsonl").is_file() and len((folder / "labels.jsonl").read_text().splitlines()) >= n:
        return folder
    seeds = TRAIN_SEEDS if split == "train" else HELDOUT_SEEDS
    return write_tip_set(load_scenario(), folder, n, seeds, progress=_progress(f"render {split} tips"))


def _dataset(args) -> int:
    _tip_set(Path(args.out), args.split, args.n)
    print(f"tip set ({args.split}, {args.n} images) in {args.out}")
    return 0


def _train(args) -> int:
    import torch

    from rvc.perception.tip_train import train_tip

    torch.set_num_threads(args.threads)
    data = Path(args.data)
    train_dir = _tip_set(data / "train", "train", args.n)
    facts = train_tip(train_dir, Path(args.out), steps=args.steps, seed=args.seed, lr=args.lr,
                      init=Path(args.init) if args.init else None)
    print(json.dumps(facts))
    return 0


CONTACT_CARD = Path("models/contact_ncc.json")


def _contact_sequences(scenario, n: int, seeds: range, start: int):
    from rvc.sim.sequences import contact_sequence

    show = _progress("render contact sequences")
    out, k = [], start
    while len(out) < n:
        try:
            out.append(contact_sequence(scenario, seeds[k]))
        except RuntimeError as e:  # an eye with no vein near the view is no example
            print(f"skipped: {e}")
        k += 1
        show(len(out), n)
    return out


def _tune(args) -> int:
    from rvc.perception.contact_tune import drop_curve, score, tune_gamma
    from rvc.sim.datasets import TRAIN_SEEDS

    seqs = _contact_sequences(load_scenario(args.scenario), args.examples, TRAIN_SEEDS, 5000)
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
    from rvc.perception.contact_tune import drop_curve, score
    from rvc.sim.datasets import HELDOUT_SEEDS

    if not CONTACT_CARD.is_file():
        raise RuntimeError(f"{CONTACT_CARD} not found: run `rvc tune contact` first")
    card = json.loads(CONTACT_CARD.read_text())
    seqs = _contact_sequences(load_scenario(args.scenario), args.n, HELDOUT_SEEDS, args.start)
    curves = [drop_curve(s, card["template_px"], card["roi_px"]) for s in seqs]
    result = {"kind": "contact", "roi_centre": "true tip pixel (the tip detector is scored by rvc eval tip)",
              **score(curves, seqs, card["gamma"])}
    o = result["overshoot_um"] or {"mean": float("nan"), "max": float("nan")}
    print(f"contact: {result['detected']}/{result['n']} detected, {result['early']} early, {result['missed']} missed; "
          f"overshoot mean {o['mean']:.0f} um, max {o['max']:.0f} um (paper: 39 / 82)")
    return result


def _eval(args) -> int:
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
    detector = TipDetector(Path(args.weights) if args.weights else None)
    samples = tip_samples(scenario, args.n, HELDOUT_SEEDS, start=args.start)
    result = {"kind": "tip", "scenario": args.scenario or "default", "heldout_seeds": f"{HELDOUT_SEEDS.start}+{args.start}",
              **evaluate_tip(detector, samples, np.random.default_rng(args.start))}
    for mode in ("track", "acquire"):
        m = result[mode]
        print(f"tip {mode}: median {m['median_px']:.2f} px, p95 {m['p95_px']:.2f} px, "
              f"low-confidence {100 * m['low_confidence_rate']:.1f}% ({m['median_ms']:.0f} ms/frame)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rvc", description="Autonomous retinal vein cannulation (simulated SHER bench)")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render microscope frames of a scripted needle path")
    r.add_argument("--scenario", default=None, help="scenario TOML (default: the shipped default)")
    r.add_argument("--frames", type=int, default=300)
    r.add_argument("--out", required=True, help="output folder for frame_NNNN.png and truth.jsonl")
    r.set_defaults(func=_render)

    d = sub.add_parser("dataset", help="render a labelled tip image set from the simulator")
    d.add_argument("kind", choices=["tip"])
    d.add_argument("--split", choices=["train", "heldout"], default="train", help="seed range: never shared")
    d.add_argument("--n", type=int, default=1500)
    d.add_argument("--out", required=True)
    d.set_defaults(func=_dataset)

    t = sub.add_parser("train", help="train a perception network on simulator data (long: run in the background)")
    t.add_argument("kind", choices=["tip"])
    t.add_argument("--data", default="data/tip", help="dataset folder (rendered there first if missing)")
    t.add_argument("--n", type=int, default=1500, help="training images")
    t.add_argument("--steps", type=int, default=1500)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--lr", type=float, default=2e-3, help="peak learning rate of the one-cycle schedule")
    t.add_argument("--init", default=None, help="continue from these weights instead of from scratch")
    t.add_argument("--out", default="models/tip_net.pt")
    t.set_defaults(func=_train)

    e = sub.add_parser("eval", help="evaluate a shipped model on freshly rendered held-out data")
    e.add_argument("kind", choices=["tip", "contact"])
    e.add_argument("--scenario", default=None)
    e.add_argument("--n", type=int, default=300, help="images (tip) or sequences (contact)")
    e.add_argument("--start", type=int, default=1000, help="offset into the held-out seed range")
    e.add_argument("--weights", default=None)
    e.add_argument("--threads", type=int, default=2)
    e.add_argument("--out", required=True, help="metrics JSON")
    e.set_defaults(func=_eval)

    u = sub.add_parser("tune", help="choose the NCC contact threshold gamma from example contacts")
    u.add_argument("kind", choices=["contact"])
    u.add_argument("--scenario", default=None)
    u.add_argument("--examples", type=int, default=14, help="example contacts (the paper used 14)")
    u.add_argument("--template-px", type=int, default=48)
    u.add_argument("--roi-px", type=int, default=128)
    u.set_defaults(func=_tune)

    b = sub.add_parser("bench", help="time the hot paths")
    b.add_argument("--scenario", default=None)
    b.add_argument("--frames", type=int, default=200)
    b.add_argument("--out", default=None, help="write the figures as JSON here")
    b.set_defaults(func=_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ScenarioError, ValueError, RuntimeError) as e:
        print(f"rvc {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
