"""The regret of a tracker for a UAV known only as a range (decision 35): in each held-out world and scenario,
its cell over the best specialist's cell, the best controller a user could have had had they known the world.

The specialists of a world: the PID and the PD tuned in it (the ceilings), the PID and the PD tuned over the
range, and the range design trained in it (range_design.SPECIALISTS, where there is one).  The best is the one
of least cell, per axis (E_y, E_z) and both axes (each episode's (E_y + E_z) / 2, the tuners' objective).
A ratio's interval: the 2.5 and 97.5 percentiles of the ratio of the two cells' bootstrap replicates
(verdicts.Cells: seeds and test episodes resampled, the episodes paired, as every verdict of the grid).
Per controller: the worst ratio and the geometric mean over the inside worlds, on the fixed and square tests,
blinking apart (its camera blinks off: every controller coasts)."""
from __future__ import annotations

import numpy as np

import scenarios as sc
from experiments import files
from experiments.range_design import ARMS, INSIDE, SPECIALISTS, in_distribution

CANDIDATES = ("PID-ceiling", "PD-ceiling", "PID-range", "PD-range")
AXES = ("y", "z", "mean")              # E_y, E_z, both axes (verdicts.Cells' "mean" of each episode)
HEADLINE = ("fixed", "square")
REGRET_FIELDS = ["world", "scenario", "axis", "controller", "cell_cm", "best", "best_cell_cm", "ratio", "lo", "hi"]


def key(label: str, scenario: str, axis: str) -> tuple:
    """A controller's cell key in verdicts.Cells: its training (an arm's, F for the rest: a baseline has both)."""
    return label, ARMS[label][0] if label in ARMS else "F", scenario, axis


def best_specialist(cells, world: str, scenario: str, axis: str) -> tuple | None:
    """(label, cell) of the specialist of least cell in `world`, or None if none was flown."""
    labels = list(CANDIDATES) + [a for a, w in SPECIALISTS.items() if w == world]
    keys = [key(label, scenario, axis) for label in labels if key(label, scenario, axis) in cells]
    if not keys:
        return None
    best = min(keys, key=cells.point)
    return best[0], cells.point(best)


def ratio(cells, label: str, best: str, scenario: str, axis: str) -> tuple:
    """(ratio, lo, hi) of `label`'s cell over `best`'s, the interval from the cells' paired bootstrap."""
    a, b = key(label, scenario, axis), key(best, scenario, axis)
    boot = cells.boot(a) / cells.boot(b)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return cells.point(a) / cells.point(b), float(lo), float(hi)


def regret_rows(cells_of, labels: list) -> list:
    """REGRET_FIELDS rows of every label in every world of `cells_of` ({world: verdicts.Cells}) it was flown in."""
    out = []
    for world, cells in cells_of.items():
        for scenario in sc.SCENARIOS:
            for axis in AXES:
                best = best_specialist(cells, world, scenario, axis)
                if best is None:
                    continue
                for label in labels:
                    if key(label, scenario, axis) not in cells:
                        continue
                    r, lo, hi = ratio(cells, label, best[0], scenario, axis)
                    out.append({"world": world, "scenario": scenario, "axis": axis, "controller": label,
                                "cell_cm": f"{cells.point(key(label, scenario, axis)):.4f}", "best": best[0],
                                "best_cell_cm": f"{best[1]:.4f}", "ratio": f"{r:.4f}", "lo": f"{lo:.4f}",
                                "hi": f"{hi:.4f}"})
    return out


def worst_and_mean(rows: list, label: str, scenarios=HEADLINE, axis: str = "mean", worlds=INSIDE) -> tuple | None:
    """(worst ratio, where, geometric mean, worlds counted) of `label` over `worlds` and `scenarios`, leaving out
    the worlds its training distribution holds; None if it was flown in none of them."""
    held = [w for w in worlds if w not in in_distribution(label)]
    got = [r for r in rows if r["controller"] == label and r["axis"] == axis and r["scenario"] in scenarios
           and r["world"] in held]
    if not got:
        return None
    worst = max(got, key=lambda r: float(r["ratio"]))
    gm = float(np.exp(np.mean([np.log(float(r["ratio"])) for r in got])))
    return float(worst["ratio"]), f"{worst['world']}, {worst['scenario']}", gm, len({r["world"] for r in got})


def headline(rows: list, labels: list) -> list:
    """Markdown: per controller, its worst and mean regret over the inside worlds it was flown in."""
    L = ["| controller | inside worlds | worst, fixed and square (both axes) | geometric mean | worst Y, worst Z | "
         "blinking: worst, geometric mean |", "| --- | --- | --- | --- | --- | --- |"]
    for label in labels:
        both = worst_and_mean(rows, label)
        if both is None:
            continue
        y, z, blink = (worst_and_mean(rows, label, axis="y"), worst_and_mean(rows, label, axis="z"),
                       worst_and_mean(rows, label, scenarios=("blinking",)))
        L.append(f"| {label} | {both[3]} | {both[0]:.2f} ({both[1]}) | {both[2]:.2f} | {y[0]:.2f}, {z[0]:.2f} | "
                 f"{blink[0]:.2f}, {blink[2]:.2f} |")
    return L


def per_world(rows: list, labels: list) -> list:
    """Markdown: in each world and scenario, the best specialist and each controller's both-axes ratio [interval]."""
    L = ["| world | scenario | best specialist (cm) | " + " | ".join(labels) + " |",
         "| --- | --- | --- | " + " | ".join("---" for _ in labels) + " |"]
    index = {(r["world"], r["scenario"], r["controller"]): r for r in rows if r["axis"] == "mean"}
    worlds = list(dict.fromkeys(r["world"] for r in rows))
    for world in worlds:
        for scenario in sc.SCENARIOS:
            first = next((r for (w, s, _), r in index.items() if w == world and s == scenario), None)
            if first is None:
                continue
            cells = []
            for label in labels:
                r = index.get((world, scenario, label))
                mark = "*" if world in in_distribution(label) else ""
                cells.append(f"{float(r['ratio']):.2f}{mark} [{float(r['lo']):.2f}, {float(r['hi']):.2f}]" if r else "·")
            L.append(f"| {world} | {scenario} | {first['best']} ({float(first['best_cell_cm']):.2f}) | "
                     + " | ".join(cells) + " |")
    return L


def write_rows(path, rows: list) -> None:
    files.write_csv(path, rows, REGRET_FIELDS)
