"""Results -> the paper's Tables 5-7 and a verdict on each of its claims (tables.md).

Statistics (beyond the paper, which reports single runs):
  * a cell (agent x training x scenario x axis) is the median over training
    seeds of each seed's median over the test episodes;
  * its 95 % interval comes from a stratified bootstrap as in rliable: resample
    the seeds, then the episodes within each resampled seed;
  * a claim "A has less error than B" holds when the bootstrap probability
    P(cell_A < cell_B) is at least 0.95, does not hold when it is at most 0.05,
    and is inconclusive in between; "A is best among S" uses P(A is the
    minimum of S) the same way.  Claims that name no axis use E = (E_y + E_z) / 2
    per episode.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

import rewards as rw

SCENARIOS = ("fixed", "square", "blinking")
TABLE_NUMBER = {"fixed": 5, "square": 6, "blinking": 7}
BASELINE_LABELS = ("PD", "PD-tuned")
N_BOOT = 1000
HOLDS, FAILS = 0.95, 0.05


def read_rows(path: Path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class Cells:
    """Per-episode errors of every table cell, and their bootstrap replicates."""

    def __init__(self, rows: list, seed: int = 0):
        data = {}
        for r in rows:
            e = {"y": float(r["E_y"]), "z": float(r["E_z"])}
            e["mean"] = 0.5 * (e["y"] + e["z"])
            trainings = ("F", "FM") if r["training"] == "-" else (r["training"],)   # baselines: both columns
            for t in trainings:
                for axis, v in e.items():
                    key = (r["agent"], t, r["scenario"], axis)
                    data.setdefault(key, {}).setdefault(int(r["seed"]), []).append(v)
        # (seeds, episodes) arrays; every seed of a cell has the same test episodes
        self.data = {k: np.array([v[s] for s in sorted(v)]) for k, v in data.items()}
        self.rng = np.random.default_rng(seed)
        self._boot = {}

    def __contains__(self, key) -> bool:
        return key in self.data

    def point(self, key) -> float:
        return float(np.median(np.median(self.data[key], axis=1)))

    def resampled(self, key) -> np.ndarray:
        """Stratified bootstrap resamples of a cell's episodes, (N_BOOT, seeds, episodes)."""
        d = self.data[key]
        k, n = d.shape
        seeds = self.rng.integers(k, size=(N_BOOT, k)) if k > 1 else np.zeros((N_BOOT, 1), int)
        eps = self.rng.integers(n, size=(N_BOOT, k, n))
        return d[seeds[..., None], eps]

    def boot(self, key) -> np.ndarray:
        """Bootstrap replicates of the cell statistic, (N_BOOT,)."""
        if key not in self._boot:
            self._boot[key] = np.median(np.median(self.resampled(key), axis=2), axis=1)
        return self._boot[key]

    def interval(self, key) -> tuple:
        """95 % interval across seeds, or None for a single seed (no spread across seeds to show)."""
        if self.data[key].shape[0] < 2:
            return None
        lo, hi = np.percentile(self.boot(key), [2.5, 97.5])
        return float(lo), float(hi)


# --------------------------------------------------------------------------- Tables 5-7

def fmt_cell(cells: Cells, key) -> str:
    if key not in cells:
        return "–"
    iv = cells.interval(key)
    p = cells.point(key)
    return f"{p:.2f}" if iv is None else f"{p:.2f} [{iv[0]:.2f}, {iv[1]:.2f}]"


def scenario_table(cells: Cells, scenario: str, agents: list, trainings: list) -> str:
    lines = [f"### Table {TABLE_NUMBER[scenario]}: median error (cm), {scenario} target", "",
             "| Agent | " + " | ".join(f"{t} E_y | {t} E_z" for t in trainings) + " |",
             "|" + "---|" * (1 + 2 * len(trainings))]
    for agent in agents + list(BASELINE_LABELS):
        cols = [fmt_cell(cells, (agent, t, scenario, axis)) for t in trainings for axis in ("y", "z")]
        lines.append(f"| {agent} | " + " | ".join(cols) + " |")
    # The paper's "error reduction rate": the best RL agent of a column against the paper's PD.
    rates = []
    for t in trainings:
        for axis in ("y", "z"):
            best = min(cells.point((a, t, scenario, axis)) for a in agents)
            pd = cells.point(("PD", t, scenario, axis))
            rates.append(f"{100 * (pd - best) / pd:.0f} %")
    lines.append("| Error reduction rate (best RL vs PD) | " + " | ".join(rates) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- claims

def p_less(cells: Cells, a, b) -> float:
    return float(np.mean(cells.boot(a) < cells.boot(b)))


def p_best(cells: Cells, x, group: list, worst: bool = False) -> float:
    reps = np.stack([cells.boot(k) for k in group])            # (len(group), N_BOOT)
    pick = reps.argmax(axis=0) if worst else reps.argmin(axis=0)
    return float(np.mean(pick == group.index(x)))


def p_wider(cells: Cells, wide: list, narrow: list) -> float:
    """P(mean interquartile range of the `wide` cells > that of the `narrow` cells)."""
    iqr = lambda k: np.subtract(*np.percentile(cells.resampled(k).reshape(N_BOOT, -1), [75, 25], axis=1))
    return float(np.mean(np.mean([iqr(k) for k in wide], 0) > np.mean([iqr(k) for k in narrow], 0)))


def verdict(p: float) -> str:
    return "holds" if p >= HOLDS else "does not hold" if p <= FAILS else "inconclusive"


def paper_claims() -> list:
    """(claim, paper's evidence, kind, arguments) for every comparative claim of Sec. IV and V.
    "Best/worst of the agents" claims need all eight agents; without them they are "not run"."""
    agents = list(rw.AGENTS)
    A = ["CA", "CAE", "MLA", "MLAE"]
    C = [("fixed", "F"), ("square", "F")]
    claims = [
        ("MLAE-F has the least error of the F agents on the fixed target", "Table 5: 39.5 / 51.4",
         "best", ("MLAE", "F", "fixed", "mean", agents)),
        ("MLAE-F has the least error of the F agents on the square target", "Table 6: 43.3 / 54.4",
         "best", ("MLAE", "F", "square", "mean", agents)),
        ("CE-F has the most error of the F agents on the fixed target", "Sec. IV.A.1, Figs. 3-4",
         "worst", ("CE", "F", "fixed", "mean", agents)),
        ("PD has the most error on the square target (vs every F agent)", "Table 6: 300 / 319",
         "worst", ("PD", "F", "square", "mean", agents + ["PD"])),
        ("MLA has the least error of the FM agents on the fixed target", "Table 5: 64.9 / 114.0",
         "best", ("MLA", "FM", "fixed", "mean", agents)),
        ("MLA has the least error of the FM agents on the square target", "Sec. IV.B.1, Table 6: 80.0 / 118.1",
         "best", ("MLA", "FM", "square", "mean", agents)),
        ("CAE-F has the least Y error of the F agents on the blinking target", "Table 7: 51.6",
         "best", ("CAE", "F", "blinking", "y", agents)),
        ("MLE-F has the least Z error of the F agents on the blinking target", "Table 7: 52.8",
         "best", ("MLE", "F", "blinking", "z", agents)),
        ("CAE-FM has the least Y error of the FM agents on the blinking target", "Table 7: 60.6",
         "best", ("CAE", "FM", "blinking", "y", agents)),
        ("FM agents spread wider than F agents on the blinking target", "Sec. IV.C.1, Figs. 13-16",
         "wider", ("blinking",)),
        ("MLAE-F beats MLAE-FM on the fixed target (FM training hurt MLAE)", "Table 5: 39.5/51.4 vs 125/123",
         "less", (("MLAE", "F", "fixed", "mean"), ("MLAE", "FM", "fixed", "mean"))),
    ]
    for a in A:   # "CA, CAE, MLA, MLAE have much better performance than both PD and C" (fixed, F)
        claims.append((f"{a}-F beats C-F on the fixed target", "Sec. IV.A.1", "less",
                       ((a, "F", "fixed", "mean"), ("C", "F", "fixed", "mean"))))
        claims.append((f"{a}-F beats PD on the fixed target", "Sec. IV.A.1", "less",
                       ((a, "F", "fixed", "mean"), ("PD", "F", "fixed", "mean"))))
    for with_e, without in (("CAE", "CA"), ("MLAE", "MLA")):   # "achievement + exponential beats achievement alone"
        claims.append((f"{with_e}-F beats {without}-F on the fixed target", "Sec. IV.A.1", "less",
                       ((with_e, "F", "fixed", "mean"), (without, "F", "fixed", "mean"))))
    for ml, c in (("ML", "C"), ("MLE", "CE"), ("MLA", "CA"), ("MLAE", "CAE")):   # Sec. IV.E: multistage > combined
        for scenario, t in C:
            claims.append((f"multistage {ml}-{t} beats combined {c}-{t} on the {scenario} target", "Sec. IV.E",
                           "less", ((ml, t, scenario, "mean"), (c, t, scenario, "mean"))))
    for scenario, t in C:                                         # Sec. IV.E: achievement (CA) > continuous (C)
        claims.append((f"achievement CA-{t} beats classical C-{t} on the {scenario} target", "Sec. IV.E", "less",
                       (("CA", t, scenario, "mean"), ("C", t, scenario, "mean"))))
    for scenario in SCENARIOS:                                    # beyond the paper: the tuned classical baseline
        claims.append((f"MLAE-F beats the tuned PD on the {scenario} target (not a paper claim)", "—", "less",
                       (("MLAE", "F", scenario, "mean"), ("PD-tuned", "F", scenario, "mean"))))
    return claims


def evaluate_claim(cells: Cells, kind: str, args):
    """(probability, the numbers behind it) or None when the needed runs are missing."""
    if kind in ("best", "worst"):
        x, t, scenario, axis, group = args
        keys = [(g, t, scenario, axis) for g in group]
        if any(k not in cells for k in keys):
            return None
        p = p_best(cells, (x, t, scenario, axis), keys, worst=kind == "worst")
        ranked = sorted(keys, key=cells.point)
        pick = ranked[-1] if kind == "worst" else ranked[0]
        return p, f"{x}: {cells.point((x, t, scenario, axis)):.2f}; {kind} here: {pick[0]} {cells.point(pick):.2f}"
    if kind == "less":
        a, b = args
        if a not in cells or b not in cells:
            return None
        return p_less(cells, a, b), f"{cells.point(a):.2f} vs {cells.point(b):.2f}"
    if kind == "wider":
        (scenario,) = args
        wide = [(a, "FM", scenario, "mean") for a in rw.AGENTS]
        narrow = [(a, "F", scenario, "mean") for a in rw.AGENTS]
        if any(k not in cells for k in wide + narrow):
            return None
        iqr = lambda ks: np.mean([np.subtract(*np.percentile(cells.data[k], [75, 25])) for k in ks])
        return p_wider(cells, wide, narrow), f"mean IQR FM {iqr(wide):.2f} vs F {iqr(narrow):.2f}"
    raise ValueError(kind)


def claims_table(cells: Cells) -> str:
    lines = ["### The paper's claims", "",
             f"Verdict rule: *holds* if the bootstrap probability is ≥ {HOLDS}, *does not hold* if ≤ {FAILS}, "
             "else *inconclusive* (see the top of `report.py`). Numbers: cell medians in cm.", "",
             "| claim | paper | here | P | verdict |", "|---|---|---|---|---|"]
    skipped = 0
    for text, evidence, kind, args in paper_claims():
        got = evaluate_claim(cells, kind, args)
        if got is None:
            skipped += 1
            continue
        p, numbers = got
        lines.append(f"| {text} | {evidence} | {numbers} | {p:.2f} | {verdict(p)} |")
    if skipped:
        lines += ["", f"{skipped} more claims need agents that this command did not run "
                  "(`--agent all` runs them all)."]
    return "\n".join(lines)


def tables_markdown(rows: list, agents: list, trainings: list, n_seeds: int, n_test: int,
                    command: str, wall_s: float, reused: int = 0) -> tuple:
    """The whole tables.md, and the Cells it was computed from."""
    cells = Cells(rows)
    took = f"in {wall_s / 60:.1f} min" + (f" (reusing {reused} runs finished earlier)" if reused else "")
    head = (f"# uavtrack results\n\nProduced by `{command}` {took}. {n_seeds} seed(s) per "
            f"agent, {n_test} test episodes per scenario, the same episodes for every agent; E = RMS of the true "
            "tracking error over the episode, in cm. A cell is the median over seeds of the per-seed median over "
            "test episodes" + (", with a 95 % stratified-bootstrap interval." if n_seeds > 1 else ".") + "\n")
    parts = [head] + [scenario_table(cells, s, agents, trainings) + "\n" for s in SCENARIOS]
    parts.append(claims_table(cells) + "\n")
    return "\n".join(parts), cells


def labels_present(runs: list) -> tuple:
    """(agents in Table 4 order, trainings, number of seeds) of a list of run names."""
    parsed = [r.split("-") for r in runs]
    agents = [a for a in rw.AGENTS if any(p[0] == a for p in parsed)]
    trainings = [t for t in ("F", "FM") if any(p[1] == t for p in parsed)]
    return agents, trainings, len({p[2] for p in parsed})
