"""The campaign report (issue 6, part 4): ``D/report.md`` and ``D/figures/*.png`` from a
campaign folder written by :func:`rvc.trials.campaign.write_campaign`, reproducing the
panels of the paper's main-results figure and a table of our figures beside the paper's.

Everything is read back from ``summary.json``, ``trials.jsonl`` and the per-trial
recordings (controller telemetry per frame and ground truth per frame), so a report can be
regenerated from any campaign folder (``rvc trials --report-only D``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# The paper's figures (results section; PHYSICS.md): what ours are put beside.
PAPER = {
    "xy_error_um": "mean 9, max 16",
    "rcm_error_um": "max 22",
    "duration_mpc_s": "mean < 35, max < 60",
    "contact_overshoot_um": "mean 39, max 82",
    "puncture_overshoot_dz_um": "mean 11, max 26",
    "success": "24 / 24 cannulated",
}
ROWS = [("placement error xy, um", "xy_error_um"), ("max RCM error, um", "rcm_error_um"),
        ("duration with MPC, s", "duration_mpc_s"), ("duration without MPC, s", "duration_no_mpc_s"),
        ("contact overshoot, um", "contact_overshoot_um"), ("puncture overshoot Dz, um", "puncture_overshoot_dz_um")]


def failure_cause(trial: dict) -> str | None:
    """Why a trial did not succeed, from the simulator's truth and the stop's own message (None: it
    succeeded): a hold outside the lumen names the cue that stopped the insertion."""
    if trial["success"]:
        return None
    dp = " (double puncture)" if trial["double_puncture"] else ""
    if trial["outcome"] != "hold":
        damage = "" if dp or not trial.get("damage") else f" ({'; '.join(trial['damage'])})"
        return f"{trial['outcome']}: {trial['message']}{dp}{damage}"
    if not trial["in_lumen"]:
        cue = next((m for _, e, m in trial.get("events", ()) if e == "puncture"), "")
        cue = cue.removeprefix("puncture (").removesuffix(")")
        return "hold outside the lumen" + (f" (puncture cue: {cue})" if cue else "") + dp
    if dp:
        return "hold in the lumen" + dp
    if trial.get("damage"):
        return f"hold in the lumen with damage ({'; '.join(trial['damage'])})"
    return "hold in the lumen, placement over 30 um"


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def load_campaign(folder: Path):
    summary = json.loads((folder / "summary.json").read_text())
    trials = [json.loads(x) for x in (folder / "trials.jsonl").read_text().splitlines() if x.strip()]
    recordings = {}
    for t in trials:
        f = folder / "recordings" / f"trial_{t['trial']:02d}.json"
        if f.is_file():
            recordings[t["trial"]] = json.loads(f.read_text())
    return summary, trials, recordings


def _series(rec: dict, key: str):
    rows = [r for r in rec["telemetry"] if r.get(key) is not None]
    if not rows:
        return np.zeros(0), np.zeros(0)
    t0 = rec["telemetry"][0]["t"]
    return np.array([r["t"] - t0 for r in rows]), np.array([r[key] for r in rows], dtype=float)


def _true_contact_t(rec: dict) -> float | None:
    t0 = rec["telemetry"][0]["t"] if rec["telemetry"] else 0.0
    return next((g["t"] - t0 for g in rec["truth"] if g.get("contact")), None)


def fmt_stats(d: dict | None) -> str:
    return "-" if not d else f"mean {d['mean']:.1f}, max {d['max']:.1f} (n {d['n']})"


def wall_use_text(summary: dict) -> str:
    """Where the workers' wall seconds went (:func:`summarize`'s ``wall_use_s``), in words; "" without it."""
    use = summary.get("wall_use_s")
    if not use:
        return ""
    return (f"of {use['workers']} x {summary['wall_s']:.0f} s of workers, {use['trials']:.0f} s in the trials, "
            f"{use['eyes_outside_trials']:.0f} s in the eyes around them, {use['outside_eyes']:.0f} s starting or "
            "waiting for the last eye")


def write_report(folder: Path) -> Path:
    """Render the figures and ``report.md`` into ``folder``; returns the report's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    summary, trials, recs = load_campaign(folder)
    figs = folder / "figures"
    figs.mkdir(exist_ok=True)
    eyes = sorted({t["eye_seed"] for t in trials})
    colour = {e: plt.cm.tab10(i % 10) for i, e in enumerate(eyes)}
    made: list[tuple[str, str]] = []

    def save(fig, name: str, caption: str):
        fig.tight_layout()
        fig.savefig(figs / name, dpi=110)
        plt.close(fig)
        made.append((name, caption))

    # A: clicked goals per eye; B: tip trajectories in image coordinates.
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for t in trials:
        a.plot(*t["goal_px"], "o", color=colour[t["eye_seed"]], label=f"eye {t['eye_seed']}")
        rec = recs.get(t["trial"])
        if rec:
            uv = np.array([r["tip_px"] for r in rec["telemetry"]])
            b.plot(uv[:, 0], uv[:, 1], "-", lw=0.8, color=colour[t["eye_seed"]])
            b.plot(*t["goal_px"], "x", color="k", ms=5)
    for ax, title in ((a, "A  clicked goals per eye"), (b, "B  tip trajectories (x: goal)")):
        ax.set(xlim=(0, 640), ylim=(480, 0), xlabel="u, px", ylabel="v, px", title=title, aspect="equal")
    handles = {h.get_label(): h for h in a.get_lines()}
    a.legend(handles.values(), handles.keys(), fontsize=7)
    save(fig, "A_B_goals_trajectories.png", "A: goals clicked on each eye; B: the detected tip in the image, per trial")

    # C, E, G, I: pixel error over time per eye; D, F, H, J: max NCC over time, true contact marked.
    n = len(eyes)
    fig, axes = plt.subplots(2, n, figsize=(3.6 * n, 6), squeeze=False)
    for i, e in enumerate(eyes):
        for t in (t for t in trials if t["eye_seed"] == e and t["trial"] in recs):
            rec = recs[t["trial"]]
            style = "-" if t["mpc"] else "--"
            axes[0, i].plot(*_series(rec, "pixel_error"), style, lw=0.9)
            tt, ncc = _series(rec, "ncc_score")
            line = axes[1, i].plot(tt, ncc, style, lw=0.9)
            tc = _true_contact_t(rec)
            if tc is not None:
                axes[1, i].axvline(tc, color=line[0].get_color(), lw=0.6, ls=":")
        axes[0, i].set(title=f"eye {e}: pixel error", xlabel="t, s", ylabel="px", yscale="symlog")
        axes[1, i].set(title=f"eye {e}: max NCC (dotted: true contact)", xlabel="t, s", ylabel="max NCC")
    save(fig, "C-J_pixel_error_ncc.png", "C, E, G, I: pixel error to the goal over time (solid MPC, dashed no-MPC); "
         "D, F, H, J: max NCC over time with the true first contact dotted")

    # K-P: per-trial bars.
    idx = [t["trial"] + 1 for t in trials]
    cols = ["tab:blue" if t["mpc"] else "tab:orange" for t in trials]
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    val = lambda k: [np.nan if t.get(k) is None else t[k] for t in trials]  # noqa: E731 (operator trials lack some)
    panels = [("K  placement error, um", val("xy_error_um"), 16.0), ("M  max RCM error, um", val("rcm_error_max_um"), 22.0),
              ("N  contact overshoot, um", val("contact_overshoot_um"), 82.0)]
    for ax, (title, v, paper_max) in zip(axes[0], panels):
        ax.bar(idx, v, color=cols)
        ax.axhline(paper_max, color="k", ls="--", lw=0.8)
        ax.set(title=title + " (dashed: paper max)", xlabel="trial")
    dur = [[t["duration_s"] for t in trials if not t["mpc"] and t["outcome"] == "hold"],
           [t["duration_s"] for t in trials if t["mpc"] and t["outcome"] == "hold"]]
    axes[1, 0].boxplot([d if d else [np.nan] for d in dur], tick_labels=["no MPC", "MPC"])
    axes[1, 0].set(title="L  duration to hold, s", ylabel="s")
    axes[1, 1].plot(val("contact_delay_s"), "o")
    axes[1, 1].set(title="O  contact delay (true contact to stop), s", xlabel="trial index")
    d = np.array([t["puncture_overshoot_um"] if t["puncture_overshoot_um"] else [np.nan] * 3 for t in trials])
    for k, name in enumerate("xyz"):
        axes[1, 2].plot(idx, np.abs(d[:, k]), "o", label=f"|D{name}|")
    axes[1, 2].axhline(26.0, color="k", ls="--", lw=0.8)
    axes[1, 2].set(title="P  puncture overshoot, um (dashed: paper max Dz)", xlabel="trial")
    axes[1, 2].legend(fontsize=7)
    save(fig, "K-P_per_trial.png", "K: placement error (true tip at the first contact of the lowering); M: max RCM error; N: contact overshoot (blue MPC, orange "
         "no-MPC); L: durations; O: contact delay; P: puncture overshoot")

    lines = [f"# Campaign report: {summary['n_trials']} trials", "",
             f"{summary['n_success']} of {summary['n_trials']} succeeded (tip in the lumen at the hold, no double "
             f"puncture, placement within 30 um); {summary['aborted']} ended otherwise; "
             f"{_count(summary['double_punctures'], 'double puncture')}; {summary.get('damage', 0)} with damage. "
             f"Simulated {summary['realtime_factor']:.2f} x real time"
             f"{f' ({use})' if (use := wall_use_text(summary)) else ''}"
             f"{', the tip networks in ' + summary['tip_precision'] if summary.get('tip_precision') else ''}. "
             "Every figure is from the simulator's ground truth.",
             "", "| metric | ours | paper |", "| --- | --- | --- |"]
    for label, key in ROWS:
        lines.append(f"| {label} | {fmt_stats(summary.get(key))} | {PAPER.get(key, '-')} |")
    lines.append(f"| success | {summary['n_success']} / {summary['n_trials']} | {PAPER['success']} |")
    if summary.get("failures"):
        lines += ["", "## Failures by cause", "", "| trials | cause |", "| --- | --- |"]
        lines += [f"| {n} | {cause} |" for cause, n in summary["failures"].items()]
    lines += ["", "## Trials", "", "| trial | eye | MPC | outcome | success | xy um | RCM max um | duration s | "
              "message (a failed trial: its cause) |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for t in trials:
        xy = "-" if t["xy_error_um"] is None else f"{t['xy_error_um']:.1f}"
        cause = failure_cause(t)
        lines.append(f"| {t['trial'] + 1} | {t['eye_seed']} | {'yes' if t['mpc'] else 'no'} | {t['outcome']} | "
                     f"{'yes' if cause is None else '**no**'} | {xy} | {t['rcm_error_max_um']:.1f} | "
                     f"{t['duration_s']:.1f} | {cause or t['message'] or ''} |")
    lines += ["", "## Figures", ""]
    for name, caption in made:
        lines += [f"![{caption}](figures/{name})", "", f"*{caption}*", ""]
    out = folder / "report.md"
    out.write_text("\n".join(lines) + "\n")
    return out
