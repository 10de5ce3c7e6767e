"""Results -> the paper's Tables 5-7 (tables.md) and figures (boxplots, time series,
learning curves).  Reads what run_experiments.py wrote under agents/.

Statistics: a cell is the median over seeds of each seed's median over test
episodes; with two or more seeds it carries a 95 % interval from a stratified
bootstrap (resample seeds, then episodes within each seed), as in rliable.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

import rewards as rw
import uavtrack as ut

SCENARIOS = ("fixed", "square", "blinking")
TABLE_NUMBER = {"fixed": 5, "square": 6, "blinking": 7}
BOX_FIGURES = {("fixed", "F"): "3-4", ("fixed", "FM"): "5-6", ("square", "F"): "8-9",
               ("square", "FM"): "10-11", ("blinking", "F"): "13-14", ("blinking", "FM"): "15-16"}
SERIES_FIGURE = {"fixed": 7, "square": 12, "blinking": 17}
N_BOOT = 2000


def _read(path: Path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def load_rows(out: Path, runs: list) -> list:
    rows = _read(out / "agents" / "baselines" / "episodes.csv")
    for r in runs:
        rows += _read(out / "agents" / r / "episodes.csv")
    return rows


def errors(rows: list, agent: str, training: str, scenario: str, axis: str) -> dict:
    """{seed: array of per-episode E (cm)} for one table cell."""
    by_seed = {}
    for r in rows:
        if r["agent"] == agent and r["training"] in (training, "-") and r["scenario"] == scenario:
            by_seed.setdefault(int(r["seed"]), []).append(float(r[f"E_{axis}"]))
    return {s: np.array(v) for s, v in sorted(by_seed.items())}


def cell_stat(by_seed: dict, rng: np.random.Generator) -> tuple:
    """(point, lo, hi): median over seeds of per-seed medians, 95 % stratified bootstrap."""
    seeds = list(by_seed.values())
    point = float(np.median([np.median(e) for e in seeds]))
    if len(seeds) < 2:
        return point, np.nan, np.nan
    boot = np.empty(N_BOOT)
    for b in range(N_BOOT):
        pick = rng.integers(len(seeds), size=len(seeds))
        boot[b] = np.median([np.median(rng.choice(seeds[i], size=len(seeds[i]))) for i in pick])
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return point, float(lo), float(hi)


def _fmt(stat: tuple) -> str:
    p, lo, hi = stat
    return f"{p:.2f}" if np.isnan(lo) else f"{p:.2f} [{lo:.2f}, {hi:.2f}]"


def scenario_table(rows: list, scenario: str, agents: list, trainings: list, rng) -> tuple:
    """Markdown of one of Tables 5-7 and its cell statistics {(agent, training, axis): stat}."""
    stats = {}
    head = "| Agent | " + " | ".join(f"{t} E_y | {t} E_z" for t in trainings) + " |"
    lines = [f"### Table {TABLE_NUMBER[scenario]}: median error (cm), {scenario} target", "",
             head, "|" + "---|" * (1 + 2 * len(trainings))]
    for agent in agents + ["PD", "PD-tuned"]:
        cells = []
        for t in trainings:
            for axis in ("y", "z"):
                by_seed = errors(rows, agent, t, scenario, axis)
                stats[(agent, t, axis)] = cell_stat(by_seed, rng) if by_seed else (np.nan,) * 3
                cells.append(_fmt(stats[(agent, t, axis)]) if by_seed else "–")
        lines.append(f"| {agent} | " + " | ".join(cells) + " |")
    # Paper's "error reduction rate": best RL agent against the paper's PD, per column.
    cells = []
    for t in trainings:
        for axis in ("y", "z"):
            best = min(stats[(a, t, axis)][0] for a in agents)
            pd = stats[("PD", t, axis)][0]
            cells.append(f"{100 * (pd - best) / pd:.0f} %")
    lines.append("| Error reduction rate (best RL vs PD) | " + " | ".join(cells) + " |")
    return "\n".join(lines), stats


def tables_markdown(rows: list, agents: list, trainings: list, n_seeds: int, n_test: int,
                    command: str, wall_s: float) -> tuple:
    rng = np.random.default_rng(0)
    parts = [f"# uavtrack results\n\nProduced by `{command}` in {wall_s / 60:.1f} min. "
             f"{n_seeds} seed(s) per agent, {n_test} test episodes per scenario; E = RMS of the true "
             "tracking error over the episode, in cm. A cell is the median over seeds of the per-seed median "
             "over test episodes" + (", with a 95 % stratified-bootstrap interval across seeds." if n_seeds > 1
                                      else ".") + "\n"]
    all_stats = {}
    for scenario in SCENARIOS:
        md, stats = scenario_table(rows, scenario, agents, trainings, rng)
        parts.append(md + "\n")
        all_stats[scenario] = stats
    return "\n".join(parts), all_stats


# --------------------------------------------------------------------------- figures

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def boxplots(rows: list, agents: list, trainings: list, fig_dir: Path, command: str) -> list:
    plt = _plt()
    paths = []
    for scenario in SCENARIOS:
        for t in trainings:
            fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=False)
            labels = agents + ["PD", "PD-tuned"]
            for ax, axis in zip(axes, ("y", "z")):
                data = [np.concatenate(list(errors(rows, a, t, scenario, axis).values()) or [np.array([np.nan])])
                        for a in labels]
                ax.boxplot(data, tick_labels=labels, showfliers=True)
                ax.set_ylabel(f"E_{axis} (cm)")
                ax.set_title(f"{axis.upper()} axis")
                ax.tick_params(axis="x", rotation=45)
                ax.grid(axis="y", alpha=0.3)
            fig.suptitle(f"{scenario} target, {t}-trained agents (paper Figs. {BOX_FIGURES[(scenario, t)]})")
            fig.text(0.01, 0.01, command, fontsize=7, color="gray")
            fig.tight_layout(rect=(0, 0.03, 1, 1))
            p = fig_dir / f"boxplot_{scenario}_{t}.png"
            _save(fig, p)
            paths.append(p)
    return paths


def learning_curves(out: Path, runs: list, fig_dir: Path, command: str) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for r in runs:
        c = _read(out / "agents" / r / "curve.csv")
        ax.plot([int(x["step"]) for x in c], [float(x["val_E_cm"]) for x in c], label=r, lw=1.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("validation error, mean RMS (cm)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Learning curves (agent selection keeps the minimum)")
    fig.text(0.01, 0.01, command, fontsize=7, color="gray")
    p = fig_dir / "learning_curves.png"
    _save(fig, p)
    return p


def time_series(policy, label: str, scenario: str, fig_dir: Path, command: str) -> Path:
    """Figs. 7, 12, 17: UAV vs target in y and z for test episode 0, detection flag underneath."""
    plt = _plt()
    import run_experiments as rx
    episodes = ut.scenario_episodes(scenario, 1, rx.TEST_SEEDS[scenario], ut.EnvConfig())
    res = ut.evaluate(policy, episodes, ut.TEST_STEPS[scenario], seed=rx.TEST_SEEDS[scenario], record=True)
    s = res["series"]
    t = s["t_s"]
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
    fig.text(0.01, 0.005, command, fontsize=7, color="gray")
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    p = fig_dir / f"timeseries_{scenario}.png"
    _save(fig, p)
    return p


def _save(fig, path: Path) -> None:
    plt = _plt()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


# --------------------------------------------------------------------------- all outputs

def write_all(out: Path, runs: list, n_test: int, wall_s: float, command: str) -> str:
    import run_experiments as rx
    import torch
    rows = load_rows(out, runs)
    rx.write_csv(out / "results.csv", rows, rx.RESULT_FIELDS)
    parsed = [r.split("-") for r in runs]
    agents = [a for a in rw.AGENTS if any(p[0] == a for p in parsed)]
    trainings = [t for t in rx.TRAININGS if any(p[1] == t for p in parsed)]
    n_seeds = len({p[2] for p in parsed})
    md, stats = tables_markdown(rows, agents, trainings, n_seeds, n_test, command, wall_s)
    rx.atomic_write(out / "tables.md", lambda tmp: Path(tmp).write_text(md))
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    boxplots(rows, agents, trainings, fig_dir, command)
    learning_curves(out, runs, fig_dir, command)
    for scenario in SCENARIOS:
        # Best agent of the scenario: least mean of the E_y and E_z cells; its lowest seed's checkpoint.
        best = min(((a, t) for a in agents for t in trainings),
                   key=lambda at: stats[scenario][(at[0], at[1], "y")][0] + stats[scenario][(at[0], at[1], "z")][0])
        run = next(r for r in runs if r.startswith(f"{best[0]}-{best[1]}-"))
        ckpt = torch.load(out / "agents" / run / "actor.pt", weights_only=True)
        time_series(ut.actor_policy(ut.load_actor(ckpt["actor"])), f"{best[0]}-{best[1]}", scenario, fig_dir, command)
    return md
