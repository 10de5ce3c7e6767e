"""The budget study: how many env steps a training run needs (results/budget/).

    python run_experiments.py --agent C ML CA MLAE --training F --seeds 3 --steps 60000 --out results/budget
    python -m experiments.budget                  # -> results/budget/summary.md and figures/budget_curves.png

Agent selection keeps the best validated actor, so what a budget B buys is the best validation
error up to B.  For an agent without stages (C, CA) a run of budget B is exactly the first B steps
of the long run (same seed, same schedule), so its curve answers the question for every B at once.
For a multistage agent the stage boundaries scale with the budget, so its long run tells only
whether it has converged at the long budget itself.

The rule: the grid budget is the smallest B (a multiple of 5 000 steps, at least 20 000) from which training on to
the longest budget L improves the stage-less achievement agents' median-over-seeds best validation
by less than CONVERGED (5 %), provided L itself has converged (its last quarter, 0.75 L -> L,
improved by less than 5 %).  "Within 5 % of what L buys" is used rather than the last quarter of
B alone because best-so-far curves have plateaus: a run can sit still for 20 000 steps and then
improve again.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

import rewards as rw

CONVERGED = 0.05
STAGELESS = tuple(a for a, spec in rw.AGENTS.items() if not spec.multistage)     # C, CE, CA, CAE


def best_so_far(curve_rows: list) -> dict:
    """{run: (steps, best validation E up to each step)} from curves.csv rows."""
    runs = {}
    for r in curve_rows:
        runs.setdefault(r["run"], []).append((int(r["step"]), float(r["val_E_cm"])))
    return {run: (np.array([s for s, _ in c]), np.minimum.accumulate([e for _, e in c])) for run, c in runs.items()}


def median_best(runs: dict, cell: str, step: int) -> float:
    """Median over the cell's seeds of the best validation error up to `step`."""
    vals = [best[steps <= step][-1] for run, (steps, best) in runs.items() if run.rsplit("-", 1)[0] == cell
            and (steps <= step).any()]
    return float(np.median(vals)) if vals else float("nan")


def gain(runs: dict, cell: str, start: int, end: int) -> float:
    """Relative improvement of the median best validation from `start` to `end` env steps."""
    a = median_best(runs, cell, start)
    return (a - median_best(runs, cell, end)) / a


def quarter_gain(runs: dict, cell: str, budget: int) -> float:
    """Relative improvement of the median best validation over the last quarter of `budget`."""
    return gain(runs, cell, int(0.75 * budget), budget)


def compare_short_runs(long_rows: list, short_rows: list) -> list:
    """For the multistage cells: the median best validation of runs of a shorter budget (their own
    stage schedule) against the long runs of the same seeds: lines of markdown."""
    long_runs, short_runs = best_so_far(long_rows), best_so_far(short_rows)
    lines = []
    for cell in sorted({r.rsplit("-", 1)[0] for r in long_runs}):
        if cell.split("-")[0] in STAGELESS:
            continue
        seeds = [r for r in long_runs if r.rsplit("-", 1)[0] == cell and r in short_runs]
        if not seeds:
            continue
        short = float(np.median([short_runs[r][1][-1] for r in seeds]))
        long = float(np.median([long_runs[r][1][-1] for r in seeds]))
        budget_short = int(max(short_runs[r][0].max() for r in seeds))
        budget_long = int(max(long_runs[r][0].max() for r in seeds))
        lines.append(f"- {cell}, seeds {', '.join(r.rsplit('-', 1)[1] for r in seeds)}: runs of {budget_short} steps "
                     f"reach a median best validation of {short:.2f} cm, runs of {budget_long} steps {long:.2f} cm: "
                     f"the longer budget gains {100 * (short - long) / short:.1f} %"
                     f" ({'within' if (short - long) / short < CONVERGED else 'more than'} {100 * CONVERGED:.0f} %).")
    return lines


def summary(curve_rows: list, command: str, short_rows: list | None = None, inputs: str = "") -> tuple:
    """(summary.md, the chosen budget or None) of a budget study's curves.csv rows; `inputs`: the
    provenance line (`provenance.inputs_line`)."""
    runs = best_so_far(curve_rows)
    cells = sorted({run.rsplit("-", 1)[0] for run in runs}, key=lambda c: (c.split("-")[0].startswith("ML"), c))
    longest = max(int(s.max()) for s, _ in runs.values())
    # From 20 000 on, a budget's PDExplrStps is the long run's 5 000 (--steps N gives min(5 000, N / 4)),
    # so a stage-less run of that budget is exactly the long run's first steps.
    budgets = list(range(20_000, longest + 1, 5_000))
    lines = [f"# Budget study\n\nProduced by `{command}`. Median over seeds of the best validation error (cm) "
             "up to each budget B (what agent selection keeps), its relative improvement over the last quarter "
             f"of B (0.75 B → B), and what training on to {longest} steps would still gain (B → {longest}). "
             "Multistage agents' rows below their own budget are not what a run of that budget would give "
             f"(their stages scale with the budget). Converged: < {100 * CONVERGED:.0f} %."
             + (f"\n\n{inputs}" if inputs else "") + "\n",
             "| budget | " + " | ".join(f"{c} best | last quarter | → {longest}" for c in cells) + " |",
             "|---|" + "---|---|---|" * len(cells)]
    for b in budgets:
        cols = []
        for c in cells:
            cols += [f"{median_best(runs, c, b):.2f}", f"{100 * quarter_gain(runs, c, b):.1f} %",
                     f"{100 * gain(runs, c, b, longest):.1f} %"]
        lines.append(f"| {b} | " + " | ".join(cols) + " |")
    achievement = [c for c in cells if c.split("-")[0] in rw.FAMILIES["achievement"]]
    stageless = [c for c in achievement if c.split("-")[0] in STAGELESS]
    long_ok = bool(stageless) and all(quarter_gain(runs, c, longest) < CONVERGED for c in stageless)
    chosen = next((b for b in budgets if all(gain(runs, c, b, longest) < CONVERGED for c in stageless)), None) \
        if long_ok else None
    lines += ["", "Rule: the smallest budget from which training on to the longest budget improves every stage-less "
              f"achievement agent ({', '.join(stageless) or 'none'}) by < {100 * CONVERGED:.0f} % (a run of that "
              "budget is exactly the first steps of the long run), provided the longest budget has converged "
              f"itself (last quarter < {100 * CONVERGED:.0f} %). "
              + (f"**Chosen: {chosen} env steps.**" if chosen else
                 f"**Not reached: the longest budget, {longest} steps, has not converged by the rule.**")]
    for c in cells:
        if c.split("-")[0] not in STAGELESS:
            g = quarter_gain(runs, c, longest)
            lines.append(f"- {c} (multistage: stages scale with the budget, so only its own budget {longest} is "
                         f"measured): last-quarter gain {100 * g:.1f} %, "
                         f"{'converged' if g < CONVERGED else 'not converged'} by the rule.")
    if short_rows:
        lines += ["", "Multistage agents at a shorter budget (their own runs, e.g. the sensitivity baseline's, same seeds):"]
        lines += compare_short_runs(curve_rows, short_rows)
    return "\n".join(lines) + "\n", chosen


def figure(curve_rows: list, path: Path, command: str) -> None:
    """figures/budget_curves.png: each run's validation error per evaluation and its best so far."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    from experiments import figures
    runs = best_so_far(curve_rows)
    raw = {}
    for r in curve_rows:
        raw.setdefault(r["run"], []).append((int(r["step"]), float(r["val_E_cm"])))
    cells = sorted({run.rsplit("-", 1)[0] for run in runs})
    fig, axes = plt.subplots(1, len(cells), figsize=(3.6 * len(cells), 3.6), sharey=True, squeeze=False)
    for ax, c in zip(axes[0], cells):
        for run, pts in raw.items():
            if run.rsplit("-", 1)[0] == c:
                ax.plot(*zip(*pts), color="C0", lw=0.7, alpha=0.5)
                ax.plot(runs[run][0], runs[run][1], color="C1", lw=1.2)
        ax.set_title(c)
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.grid(alpha=0.3, which="both")
        ax.set_xlabel("env steps")
    axes[0, 0].set_ylabel("validation E (cm)")
    fig.suptitle("Budget study: validation error per evaluation (blue) and best so far (orange), one line per seed",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 0.95))
    figures.save(fig, path, command)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="The budget study's summary (see the module docstring).")
    p.add_argument("--dir", default="results/budget", help="the study's output folder (default: %(default)s)")
    p.add_argument("--compare", help="curves.csv of shorter-budget runs of the same seeds, for the multistage agents")
    a = p.parse_args(argv)
    out = Path(a.dir)
    if not (out / "curves.csv").exists():
        print(f"error: {out}/curves.csv is missing: run the study first (see `python -m experiments.budget --help`)",
              file=sys.stderr)
        return 2
    rows = list(csv.DictReader(open(out / "curves.csv", newline="")))
    command = "python -m experiments.budget" + (" " + " ".join(argv if argv is not None else sys.argv[1:])).rstrip()
    short = list(csv.DictReader(open(a.compare, newline=""))) if a.compare else None
    from experiments import provenance
    inputs = provenance.inputs_line([out / "curves.csv"] + ([Path(a.compare)] if a.compare else []), out)
    md, _ = summary(rows, command, short, inputs)
    (out / "figures").mkdir(exist_ok=True)
    figure(rows, out / "figures" / "budget_curves.png", command)
    (out / "summary.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
