"""The sensitivity study's 2 x 2 design: reward scale (0.01, 1) x penalty scale (1, 100), the F agents of
both families in each cell, so that the achievement-vs-classical effect is read in each cell and its
change across the bonus/penalty ratio is a bootstrapped difference-in-differences (experiments.sensitivity
writes it into results/sensitivity/summary.md).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import rewards as rw
from experiments import files
from experiments.verdicts import LEVEL, MARGIN, Cells, order_stat, verdict as rule
from scenarios import SCENARIOS


# (reward scale, penalty scale) -> the arm whose runs fill the cell, per family.  The classical reward
# has penalties only, so its runs depend on scale x penalty alone: its (1, x1) cell is its (0.01, x100) runs.
DESIGN = {
    (0.01, 1): {"achievement": "baseline", "classical": "baseline"},
    (0.01, 100): {"achievement": "weights_x100", "classical": "weights_x100"},
    (1, 1): {"achievement": "scale_1", "classical": "weights_x100"},
}
# A variant of the (0.01, x100) cell: the achievement agents with the exit price held at the baseline's
# ratio to the success value (--exit-price-factor 0.01), against the same classical runs; the difference
# from (0.01, x100) says whether that cell's loss comes from the exit price or from the bonus/penalty ratio.
VARIANTS = {"0.01, ×100, exit price held": ((0.01, 100), {"achievement": "exit_price_held", "classical": "weights_x100"})}


def design_rows(root: Path) -> tuple:
    """The F rows of every cell of DESIGN present under `root`, relabelled agent@arm (one label per
    run, so a run shared by two cells is resampled once) and the cells present."""
    rows, present, have = [], [], {}
    for cell, arms in [*DESIGN.items(), *((name, arms) for name, (_, arms) in VARIANTS.items())]:
        paths = {fam: root / arm / "results.csv" for fam, arm in arms.items()}
        if not all(p.exists() for p in paths.values()):
            continue
        if cell in DESIGN:
            present.append(cell)
        for fam, arm in arms.items():
            agents = rw.FAMILIES[fam]
            if (arm, fam) in have:
                continue
            have[(arm, fam)] = True
            rows += [{**r, "agent": f"{r['agent']}@{arm}"} for r in files.read_csv(paths[fam])
                     if r["training"] == "F" and r["agent"] in agents]
    return rows, present


def family_boot(cells: Cells, arm: str, agents: tuple, scenario: str):
    """Bootstrap replicates of log of the family mean of the agents' cells, and its point value."""
    keys = [(f"{a}@{arm}", "F", scenario, "mean") for a in agents]
    if any(k not in cells for k in keys):
        return None
    return (np.log(np.mean([cells.boot(k) for k in keys], axis=0)),
            float(np.log(np.mean([cells.point(k) for k in keys]))))


def _summarise(boot: np.ndarray, point: float) -> dict:
    """Point, 95 % interval (order statistics, as the verdicts) and the verdict of a log-ratio, as ratios - 1."""
    lo, hi = order_stat(boot, LEVEL / 2, False), order_stat(boot, LEVEL / 2, True)
    to_rel = lambda x: float(np.expm1(x))
    return {"d": to_rel(point), "interval": (to_rel(lo), to_rel(hi)),
            "verdict": rule((to_rel(lo), to_rel(hi)), MARGIN)}


def design_effects(rows: list, present: list) -> dict:
    """The achievement-vs-classical effect per design cell and scenario (family mean of the four
    achievement agents' cells over the four classical ones, as a ratio - 1: < 0 = achievement
    better), the differences-in-differences across the cells, the reward scale's own effect on each
    family and agent at penalty x1, and each family at its own better scale (penalty x1), all from one
    hierarchical bootstrap (test episodes shared by every arm)."""
    cells = Cells(rows)
    out = {"cells": {}, "did": {}, "own_scale": {}, "scale": {}, "variants": {}}
    fam = lambda arms, f: family_boot(cells, arms[f], rw.FAMILIES[f], sc)

    def effect(arms: dict):
        """(replicates, point) of log(achievement family / classical family) for these arms, or None."""
        a, c = fam(arms, "achievement"), fam(arms, "classical")
        return None if a is None or c is None else (a[0] - c[0], a[1] - c[1])

    for sc in SCENARIOS:
        eff = {cell: e for cell in present if (e := effect(DESIGN[cell])) is not None}
        for cell, e in eff.items():
            out["cells"][(cell, sc)] = _summarise(*e)
        pairs = {"penalty x1 -> x100 at scale 0.01 (bonus/penalty ratio / 100)": ((0.01, 1), (0.01, 100)),
                 "(0.01, x100) -> (1, x1): bonus/penalty ratio x 100, the classical runs the same": ((0.01, 100), (1, 1)),
                 "reward scale 0.01 -> 1 at ratio x1": ((0.01, 1), (1, 1))}
        for name, (u, v) in pairs.items():
            if u in eff and v in eff:
                out["did"][(name, sc)] = _summarise(eff[v][0] - eff[u][0], eff[v][1] - eff[u][1])
        for name, (base, arms) in VARIANTS.items():
            e = effect(arms)
            if e is None:
                continue
            out["variants"][(name, sc)] = _summarise(*e)
            if base in eff:
                out["did"][(f"({base[0]}, x{base[1]}) -> {name}", sc)] = _summarise(
                    e[0] - eff[base][0], e[1] - eff[base][1])
        # the reward scale's own effect at the README's ratio (penalty x1), per family and per agent:
        # E at scale 1 / E at scale 0.01 - 1 (< 0: better at scale 1)
        if (0.01, 1) in present and (1, 1) in present:
            for f, agents in rw.FAMILIES.items():
                u, v = DESIGN[(0.01, 1)][f], DESIGN[(1, 1)][f]
                for name, group in ((f"{f} family", agents), *((a, (a,)) for a in agents)):
                    at1, at001 = family_boot(cells, v, group, sc), family_boot(cells, u, group, sc)
                    if at1 is not None and at001 is not None:
                        out["scale"][(name, sc)] = _summarise(at1[0] - at001[0], at1[1] - at001[1])
        # each family at its better scale (penalty x1, the paper's ratio): the scale whose family mean is lower
        own = {}
        for f in ("achievement", "classical"):
            options = [(cell, fam(DESIGN[cell], f)) for cell in present if cell[1] == 1 or f == "classical"]
            options = [(cell, b) for cell, b in options if b is not None]
            if options:
                own[f] = min(options, key=lambda cb: cb[1][1])
        if len(own) == 2:
            (ca, a), (cc, c) = own["achievement"], own["classical"]
            out["own_scale"][sc] = {**_summarise(a[0] - c[0], a[1] - c[1]), "achievement_cell": ca,
                                    "classical_cell": (cc[0] * cc[1], 1)}
    return out


def render_design(effects: dict, present: list) -> list:
    """Markdown lines of the 2 x 2 design and its headline, generated from `design_effects`."""
    pc = lambda x: f"{100 * x:+.0f} %"
    fmt = lambda e: f"{pc(e['d'])} [{pc(e['interval'][0])}, {pc(e['interval'][1])}] {e['verdict']}"
    lines = ["", "### Reward scale x penalty scale (2 x 2)", "",
             "Achievement agents (CA, CAE, MLA, MLAE) against classical agents (C, CE, ML, MLE), F training: the "
             "family mean of the four agents' cells, as achievement / classical − 1 (< 0: achievement better), "
             "with its 95 % bootstrap interval and the verdict of \"achievement beats classical\" by the rule of "
             "`tables.md`. Cells: (reward scale, penalty scale); the classical reward has penalties only, so its "
             "runs depend on scale × penalty alone and its (1, ×1) cell is its (0.01, ×100) runs (`DESIGN`). "
             "Missing cells: " + (", ".join(f"{c}" for c in DESIGN if c not in present) or "none") + ".", "",
             "| cell (scale, penalty) | arms (achievement / classical) | " + " | ".join(SCENARIOS) + " |",
             "|---|---|" + "---|" * len(SCENARIOS)]
    for cell in present:
        arms = f"{DESIGN[cell]['achievement']} / {DESIGN[cell]['classical']}"
        lines.append(f"| {cell[0]}, ×{cell[1]} | {arms} | " + " | ".join(
            fmt(effects["cells"][(cell, sc)]) if (cell, sc) in effects["cells"] else "–" for sc in SCENARIOS) + " |")
    for name in dict.fromkeys(n for n, _ in effects["variants"]):
        arms = VARIANTS[name][1]
        lines.append(f"| {name} | {arms['achievement']} / {arms['classical']} | " + " | ".join(
            fmt(effects["variants"][(name, sc)]) if (name, sc) in effects["variants"] else "–" for sc in SCENARIOS) + " |")
    names = sorted({n for n, _ in effects["did"]}, key=list(dict.fromkeys(n for n, _ in effects["did"])).index)
    if names:
        lines += ["", "Differences-in-differences (the effect's ratio between two cells − 1; < 0: the achievement "
                  "advantage grows; \"holds\" = it grows, \"does not hold\" = it shrinks):", "",
                  "| change | " + " | ".join(SCENARIOS) + " |", "|---|" + "---|" * len(SCENARIOS)]
        for n in names:
            lines.append(f"| {n} | " + " | ".join(fmt(effects["did"][(n, sc)]) if (n, sc) in effects["did"] else "–"
                                                  for sc in SCENARIOS) + " |")
    if effects["scale"]:
        lines += ["", "The reward scale's own effect at penalty ×1 (E at scale 1 / E at scale 0.01 − 1; < 0 and "
                  "\"holds\": better at scale 1; \"does not hold\": worse), per family and agent:", "",
                  "| family or agent | " + " | ".join(SCENARIOS) + " |", "|---|" + "---|" * len(SCENARIOS)]
        for n in dict.fromkeys(n for n, _ in effects["scale"]):
            lines.append(f"| {n} | " + " | ".join(fmt(effects["scale"][(n, sc)]) if (n, sc) in effects["scale"]
                                                  else "–" for sc in SCENARIOS) + " |")
    if effects["own_scale"]:
        lines += ["", "Each family at its own better reward scale (penalty ×1; the scale with the lower family mean, "
                  "chosen on these data, so slightly in each family's favour):", "",
                  "| scenario | achievement cell | classical (scale × penalty) | effect |", "|---|---|---|---|"]
        for sc, e in effects["own_scale"].items():
            lines.append(f"| {sc} | {e['achievement_cell']} | {e['classical_cell'][0]:g} | {fmt(e)} |")
    lines += ["", "**Headline** (generated from the rows above): " + headline(effects)]
    return lines


def headline(effects: dict) -> str:
    """One sentence per question of the design, in the words of the verdicts."""
    say = {"holds": "achievement beats classical", "does not hold": "classical beats achievement",
           "equivalent": "the families are equivalent", "inconclusive": "undecided"}
    moved = {"holds": "better", "does not hold": "worse", "equivalent": "unchanged", "inconclusive": "undecided"}
    parts = []
    for sc in SCENARIOS:
        cells = [(f"({c[0]}, ×{c[1]})", e) for (c, s), e in effects["cells"].items() if s == sc]
        cells += [(f"({n})", e) for (n, s), e in effects["variants"].items() if s == sc]
        if cells:
            parts.append(f"{sc}: " + "; ".join(f"{c} {say[e['verdict']]}" for c, e in cells))
        own = effects["own_scale"].get(sc)
        if own:
            parts[-1] += f"; each at its better scale {say[own['verdict']]} ({100 * own['d']:+.0f} %)"
        scale = [(f, effects["scale"][(f"{f} family", sc)]) for f in ("classical", "achievement")
                 if (f"{f} family", sc) in effects["scale"]]
        if scale:
            parts[-1] += "; scale 0.01 -> 1 at penalty ×1: " + ", ".join(
                f"{f} {moved[e['verdict']]} ({100 * e['d']:+.0f} %)" for f, e in scale)
    return ". ".join(parts) + "." if parts else "no cell of the design is present."
