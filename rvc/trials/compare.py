"""The comparison report (issue 6, part 4; paper, Fig. comparison): autonomous vs
robot-assisted vs free-hand campaigns side by side.

``write_comparison([D1, D2, ...], out)`` reads campaign folders written by ``rvc trials``
(any ``--mode``) and writes ``out/comparison.md`` and ``out/figures/``: tip trajectories
in image coordinates relative to the goal per mode (A-C), 3D trajectories (D-F), the Z
overshoot after the puncture (I), the placement error (J) and the tip speed profiles
during navigation (K) and insertion (L), with a table of the figures per mode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rvc.trials.report import fmt_stats, load_campaign

INSERT_PHASES = ("insert",)
NAVIGATION_PHASES = ("align", "navigate")


def _mode(summary: dict, trials: list[dict]) -> str:
    return summary.get("mode") or (trials[0].get("mode", "autonomous") if trials else "autonomous")


def _speed(rec: dict, phases) -> tuple[np.ndarray, np.ndarray]:
    rows = [r for r in rec["telemetry"] if r.get("phase") in phases and r.get("tip_m") is not None]
    if len(rows) < 3:
        return np.zeros(0), np.zeros(0)
    t = np.array([r["t"] for r in rows])
    p = np.array([r["tip_m"] for r in rows])
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.maximum(np.diff(t), 1e-6)
    return t[1:] - t[0], v * 1e3


def write_comparison(folders: list[Path], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not folders:
        raise ValueError("compare needs at least one campaign folder")
    runs = []
    for f in folders:
        f = Path(f)
        if not (f / "summary.json").is_file():
            raise ValueError(f"{f}: not a campaign folder (no summary.json; run `rvc trials --out {f}` first)")
        summary, trials, recs = load_campaign(f)
        runs.append((_mode(summary, trials), summary, trials, recs))
    out = Path(out)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    made = []

    def save(fig, name, caption):
        fig.tight_layout()
        fig.savefig(figs / name, dpi=110)
        plt.close(fig)
        made.append((name, caption))

    fig, axes = plt.subplots(1, len(runs), figsize=(4 * len(runs), 3.6), squeeze=False)
    for ax, (mode, _, trials, recs) in zip(axes[0], runs):
        for t in trials:
            rec = recs.get(t["trial"])
            if rec and rec.get("truth"):
                uv = np.array([g["tip_px"] for g in rec["truth"]]) - np.asarray(t["goal_px"])  # the true tip
                ax.plot(uv[:, 0], uv[:, 1], lw=0.7)
        ax.plot(0, 0, "kx")
        ax.set_title(mode)
        ax.set_xlabel("u - goal, px")
        ax.set_ylabel("v - goal, px")
        ax.invert_yaxis()
    save(fig, "A_C_image_trajectories.png", "A-C: tip trajectories in image coordinates, relative to the clicked goal")

    fig = plt.figure(figsize=(4 * len(runs), 3.8))
    for i, (mode, _, trials, recs) in enumerate(runs):
        ax = fig.add_subplot(1, len(runs), i + 1, projection="3d")
        for t in trials:
            rec = recs.get(t["trial"])
            if rec:
                p = (np.array([r["tip_m"] for r in rec["telemetry"]]) - rec["telemetry"][-1]["tip_m"]) * 1e3
                ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=0.7)
        ax.set_title(mode)
        ax.set_xlabel("x, mm")
        ax.set_ylabel("y, mm")
        ax.set_zlabel("z, mm")
    save(fig, "D_F_3d_trajectories.png", "D-F: 3D tip trajectories (robot frame, relative to the end point)")

    def per_mode(values, name, ylabel, caption):
        fig, ax = plt.subplots(figsize=(4.5, 3.4))
        for i, (mode, v) in enumerate(values):
            v = [x for x in v if x is not None]
            ax.plot(np.full(len(v), i) + np.random.default_rng(i).uniform(-0.12, 0.12, len(v)), v, "o", ms=4, alpha=0.7)
            if v:
                ax.hlines(np.mean(v), i - 0.25, i + 0.25, colors="k")
        ax.set_xticks(range(len(values)), [m for m, _ in values])
        ax.set_ylabel(ylabel)
        save(fig, name, caption)

    per_mode([(m, [abs(t["puncture_overshoot_um"][2]) if t["puncture_overshoot_um"] else None for t in tr])
              for m, _, tr, _ in runs], "I_z_overshoot.png", "|Dz| past the true puncture, um",
             "I: extra travel along Z after the true puncture (bar: mean)")
    per_mode([(m, [t["xy_error_um"] for t in tr]) for m, _, tr, _ in runs], "J_error_to_goal.png",
             "placement error, um", "J: placement error at the landing vs the clicked goal (bar: mean)")
    for name, phases, caption in (("K_velocity_navigation.png", NAVIGATION_PHASES, "K: tip speed during navigation"),
                                  ("L_velocity_insertion.png", INSERT_PHASES, "L: tip speed during the insertion")):
        fig, ax = plt.subplots(figsize=(5, 3.4))
        for i, (mode, _, trials, recs) in enumerate(runs):
            for j, t in enumerate(trials):
                tt, v = _speed(recs.get(t["trial"], {"telemetry": []}), phases)
                ax.plot(tt, v, lw=0.6, color=plt.cm.tab10(i), label=mode if j == 0 else None)
        ax.set_xlabel("time in phase, s")
        ax.set_ylabel("tip speed, mm/s")
        ax.legend()
        save(fig, name, caption)

    rows = [("success", lambda s: f"{s['n_success']} / {s['n_trials']}"),
            ("placement error, um", lambda s: fmt_stats(s["xy_error_um"])),
            ("Z overshoot after puncture (abs Dz), um", lambda s: fmt_stats(s["puncture_overshoot_dz_um"])),
            ("duration, s", lambda s: fmt_stats(s["duration_s"])), ("max RCM error, um", lambda s: fmt_stats(s["rcm_error_um"])),
            ("double punctures", lambda s: str(s["double_punctures"])), ("trials with damage", lambda s: str(s["damage"]))]
    lines = ["# Comparison: autonomous, robot-assisted and free-hand", "",
             "Campaigns: " + ", ".join(f"`{f}` ({m})" for f, (m, *_) in zip(folders, runs)), "",
             "| figure | " + " | ".join(m for m, *_ in runs) + " | paper |", "|" + " --- |" * (len(runs) + 2)]
    paper = {"Z overshoot after puncture (abs Dz), um": "autonomous mean 11, assisted mean 20"}
    for label, f in rows:
        lines.append(f"| {label} | " + " | ".join(f(s) for _, s, _, _ in runs) + f" | {paper.get(label, '')} |")
    lines += [""] + [f"![{c}](figures/{n})\n\n{c}\n" for n, c in made]
    path = out / "comparison.md"
    path.write_text("\n".join(lines))
    return path
