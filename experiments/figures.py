"""The paper's figures from our results: boxplots (Figs. 3-6, 8-11, 13-16), time
series with the detection flag (Figs. 7, 12, 17) and learning curves.
Every figure names the command that produced it."""
from __future__ import annotations

from pathlib import Path

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np

from experiments import files
from experiments.verdicts import Cells
from paper_tests import BASELINES
from scenarios import SCENARIOS
from checkpoints import parse_run_name

BOX_FIGURES = {("fixed", "F"): "3-4", ("fixed", "FM"): "5-6", ("square", "F"): "8-9",
               ("square", "FM"): "10-11", ("blinking", "F"): "13-14", ("blinking", "FM"): "15-16"}
SERIES_FIGURE = {"fixed": 7, "square": 12, "blinking": 17}


def save(fig, path: Path, command: str) -> Path:
    fig.text(0.01, 0.005, command, fontsize=7, color="gray")
    files.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)
    return path


def boxplots(cells: Cells, agents: list, trainings: list, fig_dir: Path, command: str) -> list:
    """One figure per scenario x training type, Y and Z side by side; all seeds' episodes pooled."""
    paths = []
    labels = agents + list(BASELINES)
    for scenario in SCENARIOS:
        for t in trainings:
            fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
            for ax, axis in zip(axes, ("y", "z")):
                data = [cells.data[(a, t, scenario, axis)].ravel() for a in labels]
                ax.boxplot(data, tick_labels=labels)
                ax.set_ylabel(f"E_{axis}, RMS error (cm)")
                ax.set_title(f"{axis.upper()} axis")
                ax.tick_params(axis="x", rotation=45)
                ax.grid(axis="y", alpha=0.3)
            fig.suptitle(f"{scenario} target, {t}-trained agents (paper Figs. {BOX_FIGURES[(scenario, t)]})")
            fig.tight_layout(rect=(0, 0.03, 1, 1))
            paths.append(save(fig, fig_dir / f"boxplot_{scenario}_{t}.png", command))
    return paths


def learning_curves(curves: dict, fig_dir: Path, command: str, references: dict | None = None) -> Path:
    """curves: {run name: [(env step, validation E cm), ...]}, one panel per agent type;
    references: {label: validation E cm} drawn as horizontal lines (the PD baselines)."""
    agents = list(dict.fromkeys(parse_run_name(r)[0] for r in curves))
    cols = min(4, len(agents))
    rows = int(np.ceil(len(agents) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(max(3.6 * cols, 7.5), 3.0 * rows + 0.6), squeeze=False,
                             sharey=True)
    for ax, agent in zip(axes.ravel(), agents):
        for run, c in curves.items():
            a, t, _ = parse_run_name(run)
            if a == agent:
                ax.plot([x[0] for x in c], [x[1] for x in c], color="C0" if t == "F" else "C1", lw=1, alpha=0.8,
                        label=t)
        for (label, value), style in zip((references or {}).items(), ("k--", "k:")):
            ax.axhline(value, color=style[0], ls=style[1:], lw=0.8, label=label)
        handles, names = ax.get_legend_handles_labels()
        uniq = dict(zip(names, handles))
        ax.legend(uniq.values(), uniq.keys(), fontsize=7)
        ax.set_title(agent)
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.grid(alpha=0.3, which="both")
        ax.set_xlabel("env steps")
    for ax in axes[:, 0]:
        ax.set_ylabel("validation E (cm)")
    for ax in axes.ravel()[len(agents):]:
        ax.set_visible(False)
    fig.suptitle("Validation error per evaluation, one line per seed (agent selection keeps the minimum);\n"
                 "PD lines: the F validation set (FM runs are validated on fixed + square episodes)", fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return save(fig, fig_dir / "learning_curves.png", command)


def curves_by_run(rows: list) -> dict:
    """curves.csv rows -> {run: [(env step, validation E cm), ...]}."""
    curves = {}
    for r in rows:
        curves.setdefault(r["run"], []).append((int(r["step"]), float(r["val_E_cm"])))
    return curves


def before_after(before: dict, after: dict, prefix: str, path: Path, command: str, labels=("before", "after")) -> Path:
    """Learning curves of the runs named prefix-s*, from two versions of the code, seeds as thin lines
    and the median over seeds as a thick one (a faster TD3 must learn as well)."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for curves, label, color in ((before, labels[0], "0.45"), (after, labels[1], "C0")):
        runs = sorted(r for r in curves if r.startswith(prefix + "-s"))
        if not runs:
            raise ValueError(f"no runs {prefix}-s* among {sorted(curves)[:4]}...")
        for r in runs:
            ax.plot(*zip(*curves[r]), color=color, lw=0.7, alpha=0.6)
        steps = [x[0] for x in curves[runs[0]]]
        median = np.median([[x[1] for x in curves[r]] for r in runs], axis=0)
        ax.plot(steps, median, color=color, lw=2.2, label=f"{label}: median of {len(runs)} seeds")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_yticks([t for t in (2, 3, 5, 7, 10, 20, 30, 50, 70, 100) if ax.get_ylim()[0] <= t <= ax.get_ylim()[1]])
    ax.grid(alpha=0.3, which="both")
    ax.set_xlabel("env steps")
    ax.set_ylabel("validation E (cm)")
    ax.set_title(f"{prefix}: validation error during training, same seeds", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return save(fig, path, command)


def time_series(res: dict, label: str, scenario: str, fig_dir: Path, command: str) -> Path:
    """UAV vs target in y and z for one test episode (uavtrack.evaluate(record=True)), detection flag below."""
    s, t = res["series"], res["series"]["t_s"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 3, 1]})
    for ax, k, name in ((axes[0], 0, "y"), (axes[1], 1, "z")):
        ax.plot(t, s["tag"][:, 0, k], "k--", label="target")
        ax.plot(t, s["drone"][:, 0, k], "C0", label="UAV")
        ax.set_ylabel(f"{name} (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[2].step(t, s["detected"][:, 0].astype(int), where="post", color="C3")
    axes[2].set_ylabel("tag detected")
    axes[2].set_yticks([0, 1])
    axes[2].set_xlabel("time (s)")
    fig.suptitle(f"{scenario} target, {label} (paper Fig. {SERIES_FIGURE[scenario]}): "
                 f"E_y {res['E'][0, 0]:.1f} cm, E_z {res['E'][0, 1]:.1f} cm")
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    return save(fig, fig_dir / f"timeseries_{scenario}.png", command)


if __name__ == "__main__":
    import argparse
    import csv
    import sys
    p = argparse.ArgumentParser(description="Learning curves of one agent and training type from two curves.csv files")
    p.add_argument("before"), p.add_argument("after"), p.add_argument("run", help="e.g. MLAE-F")
    p.add_argument("out", help="PNG to write")
    p.add_argument("--labels", nargs=2, default=("before", "after"))
    a = p.parse_args()
    read = lambda f: curves_by_run(list(csv.DictReader(open(f))))
    command = "python -m experiments.figures " + " ".join(f'"{x}"' if " " in x else x for x in sys.argv[1:])
    print(before_after(read(a.before), read(a.after), a.run, Path(a.out), command, tuple(a.labels)))
