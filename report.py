"""Results -> the paper's Tables 5-7 and a verdict on each of its claims (tables.md).

Statistics (beyond the paper, which reports single runs):
  * a cell (agent x training x scenario x axis) is the median over training
    seeds of each seed's median over the test episodes;
  * its 95 % interval comes from a hierarchical bootstrap: resample the
    training seeds of the cell, and the test episodes; every agent flies the
    same test episodes, so the episode resample is shared by all cells (paired
    comparisons), while seeds are resampled per agent (independent runs);
  * a claim "A has less error than B" holds when the bootstrap probability
    P(cell_A < cell_B) is at least 0.95, does not hold when it is at most 0.05,
    and is inconclusive in between; "A is best among S" uses P(A is the
    minimum of S) the same way.  Claims that name no axis use E = (E_y + E_z) / 2
    per episode.  With one seed the probability covers test-episode noise only,
    and the verdict says so.
"""
from __future__ import annotations

import zlib

import numpy as np

import rewards as rw

SCENARIOS = ("fixed", "square", "blinking")
TABLE_NUMBER = {"fixed": 5, "square": 6, "blinking": 7}
BASELINE_LABELS = ("PD", "PD-tuned")
N_BOOT = 1000
HOLDS, FAILS = 0.95, 0.05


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
        self.seed = seed
        self._boot = {}

    def _rng(self, *parts: str) -> np.random.Generator:
        """A generator fixed by its purpose, so results do not depend on the order of calls."""
        return np.random.default_rng([self.seed, zlib.crc32("/".join(parts).encode())])

    def __contains__(self, key) -> bool:
        return key in self.data

    def point(self, key) -> float:
        return float(np.median(np.median(self.data[key], axis=1)))

    def resampled(self, key) -> np.ndarray:
        """Bootstrap resamples of a cell's errors, (N_BOOT, seeds, episodes): seeds per
        (agent, training, scenario), episodes shared by every cell of the scenario."""
        agent, training, scenario, _ = key
        d = self.data[key]
        k, n = d.shape
        seeds = self._rng("seeds", agent, training, scenario).integers(k, size=(N_BOOT, k))
        eps = self._rng("episodes", scenario).integers(n, size=(N_BOOT, n))
        return d[seeds[..., None], eps[:, None, :]]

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
    Claims about "the best/worst of the agents" need all eight agents, else they are skipped."""
    agents = list(rw.AGENTS)
    achievement = ["CA", "CAE", "MLA", "MLAE"]
    plain = ["C", "CE", "ML", "MLE"]
    cell = lambda a, t, sc, ax="mean": (a, t, sc, ax)
    claims = []
    for sc, table, nums in (("fixed", 5, ("39.5", "51.4")), ("square", 6, ("43.3", "54.4"))):
        for ax, num in zip(("y", "z"), nums):
            claims.append((f"MLAE-F has the least {ax.upper()} error of the F agents on the {sc} target",
                           f"Table {table}: {num}", "best", ("MLAE", "F", sc, ax, agents)))
    claims += [
        ("CE-F has the most error of the F agents on the fixed target", "Sec. IV.A.1, Figs. 3-4",
         "worst", ("CE", "F", "fixed", "mean", agents)),
        ("achievement agents (CA, CAE, MLA, MLAE) spread narrower than the others on the fixed target, F",
         "Sec. IV.A.1: narrower boxes", "wider", ([cell(a, "F", "fixed") for a in plain],
                                                  [cell(a, "F", "fixed") for a in achievement])),
        ("MLA has the least error of the FM agents on the fixed target", "Table 5: 64.9 / 114.0",
         "best", ("MLA", "FM", "fixed", "mean", agents)),
        ("MLAE-F beats MLAE-FM on the fixed target (FM training hurt MLAE)", "Table 5: 39.5/51.4 vs 125/123",
         "less", (cell("MLAE", "F", "fixed"), cell("MLAE", "FM", "fixed"))),
        ("PD has the most error on the square target (vs every F agent)", "Table 6: 300 / 319",
         "worst", ("PD", "F", "square", "mean", agents + ["PD"])),
        ("FM agents do worse than F agents on the square target (mean over the eight)", "Sec. IV.B.1: decline",
         "group_less", ([cell(a, "F", "square") for a in agents], [cell(a, "FM", "square") for a in agents])),
        ("MLA has the least error of the FM agents on the square target", "Sec. IV.B.1, Table 6: 80.0 / 118.1",
         "best", ("MLA", "FM", "square", "mean", agents)),
        ("CE has the most error of the FM agents on the square target", "Sec. IV.B.1",
         "worst", ("CE", "FM", "square", "mean", agents)),
        ("CAE-F has the least error of the F agents on the blinking target",
         "Abstract, Sec. V (Table 7's mean favours MLE-F: 54.6 vs 59.4)", "best", ("CAE", "F", "blinking", "mean", agents)),
        ("CAE-F has the least Y error of the F agents on the blinking target", "Table 7: 51.6",
         "best", ("CAE", "F", "blinking", "y", agents)),
        ("MLE-F has the least Z error of the F agents on the blinking target", "Table 7: 52.8",
         "best", ("MLE", "F", "blinking", "z", agents)),
        ("CAE-FM has the least Y error of the FM agents on the blinking target", "Table 7: 60.6",
         "best", ("CAE", "FM", "blinking", "y", agents)),
        ("CE-FM has the least Z error of the FM agents on the blinking target", "Table 7: 56.1",
         "best", ("CE", "FM", "blinking", "z", agents)),
        ("MLAE-F is not the best F agent on the blinking target", "Sec. IV.D",
         "not_best", ("MLAE", "F", "blinking", "mean", agents)),
        ("MLA-F is not the best F agent on the blinking target", "Sec. IV.D",
         "not_best", ("MLA", "F", "blinking", "mean", agents)),
        ("FM agents spread wider than F agents on the blinking target", "Sec. IV.C.1, Figs. 13-16",
         "wider", ([cell(a, "FM", "blinking") for a in agents], [cell(a, "F", "blinking") for a in agents])),
    ]
    for a in ("CA", "CAE", "MLA"):   # "MLA, CAE and CA have much better performances than both PD and C"
        for b in ("C", "PD"):
            claims.append((f"{a}-F beats {b} on the fixed target", "Sec. IV.A.1", "less",
                           (cell(a, "F", "fixed"), cell(b, "F", "fixed"))))
    for with_e, without in (("CAE", "CA"), ("MLAE", "MLA")):   # "achievement + exponential beats achievement alone"
        claims.append((f"{with_e}-F beats {without}-F on the fixed target", "Sec. IV.A.1", "less",
                       (cell(with_e, "F", "fixed"), cell(without, "F", "fixed"))))
    for ml, c in (("ML", "C"), ("MLE", "CE"), ("MLA", "CA"), ("MLAE", "CAE")):   # Sec. IV.E: multistage > combined
        for sc in ("fixed", "square"):
            claims.append((f"multistage {ml}-F beats combined {c}-F on the {sc} target", "Sec. IV.E",
                           "less", (cell(ml, "F", sc), cell(c, "F", sc))))
    for sc in ("fixed", "square"):                                # Sec. IV.E: achievement (CA) > continuous (C)
        claims.append((f"achievement CA-F beats classical C-F on the {sc} target", "Sec. IV.E", "less",
                       (cell("CA", "F", sc), cell("C", "F", sc))))
    for sc in SCENARIOS:                                          # beyond the paper: the tuned classical baseline
        claims.append((f"MLAE-F beats the tuned PD on the {sc} target (not a paper claim)", "—", "less",
                       (cell("MLAE", "F", sc), cell("PD-tuned", "F", sc))))
    return claims


def evaluate_claim(cells: Cells, kind: str, args):
    """(probability that the claim is true, the numbers behind it), or None when runs are missing."""
    if kind in ("best", "worst", "not_best"):
        x, t, scenario, axis, group = args
        keys = [(g, t, scenario, axis) for g in group]
        if any(k not in cells for k in keys):
            return None
        p = p_best(cells, (x, t, scenario, axis), keys, worst=kind == "worst")
        ranked = sorted(keys, key=cells.point)
        pick = ranked[-1] if kind == "worst" else ranked[0]
        numbers = f"{x}: {cells.point((x, t, scenario, axis)):.2f}; {'worst' if kind == 'worst' else 'best'} " \
                  f"here: {pick[0]} {cells.point(pick):.2f}"
        return (1.0 - p if kind == "not_best" else p), numbers
    if kind == "less":
        a, b = args
        if a not in cells or b not in cells:
            return None
        return p_less(cells, a, b), f"{cells.point(a):.2f} vs {cells.point(b):.2f}"
    if kind == "group_less":
        a, b = args
        if any(k not in cells for k in a + b):
            return None
        mean = lambda ks: np.mean([cells.boot(k) for k in ks], axis=0)
        return float(np.mean(mean(a) < mean(b))), \
            f"mean {np.mean([cells.point(k) for k in a]):.2f} vs {np.mean([cells.point(k) for k in b]):.2f}"
    if kind == "wider":
        wide, narrow = args
        if any(k not in cells for k in wide + narrow):
            return None
        iqr = lambda ks: np.mean([np.subtract(*np.percentile(cells.data[k], [75, 25])) for k in ks])
        return p_wider(cells, wide, narrow), f"mean IQR {iqr(wide):.2f} vs {iqr(narrow):.2f}"
    raise ValueError(kind)


def claims_table(cells: Cells, n_seeds: int) -> str:
    lines = ["### The paper's claims", "",
             f"Verdict rule: *holds* if the bootstrap probability is ≥ {HOLDS}, *does not hold* if ≤ {FAILS}, "
             "else *inconclusive* (see the top of `report.py`). Numbers: cell medians in cm. \"(1 seed)\": "
             "the probability covers test-episode noise only, not training noise.", "",
             "| claim | paper | here | P | verdict |", "|---|---|---|---|---|"]
    skipped = 0
    for text, evidence, kind, args in paper_claims():
        got = evaluate_claim(cells, kind, args)
        if got is None:
            skipped += 1
            continue
        p, numbers = got
        v = verdict(p) + (" (1 seed)" if n_seeds < 2 else "")
        lines.append(f"| {text} | {evidence} | {numbers} | {p:.2f} | {v} |")
    if skipped:
        lines += ["", f"{skipped} more claims need agents that this command did not run "
                  "(`--agent all` runs them all)."]
    return "\n".join(lines)


def tables_markdown(rows: list, agents: list, trainings: list, n_seeds: int, n_test: int,
                    command: str, wall_s: float, reused: int = 0) -> tuple:
    """The whole tables.md, and the Cells it was computed from."""
    cells = Cells(rows)
    took = ("" if wall_s is None else f"in {wall_s / 60:.1f} min"
            + (f" (reusing {reused} runs finished earlier)" if reused else ""))
    head = (f"# uavtrack results\n\nProduced by `{command}`{' ' + took if took else ''}. {n_seeds} seed(s) per "
            f"agent, {n_test} test episodes per scenario, the same episodes for every agent; E = RMS of the true "
            "tracking error over the episode, in cm. A cell is the median over seeds of the per-seed median over "
            "test episodes" + (", with a 95 % hierarchical-bootstrap interval (`report.py`)." if n_seeds > 1 else ".") + "\n")
    parts = [head] + [scenario_table(cells, s, agents, trainings) + "\n" for s in SCENARIOS]
    parts.append(claims_table(cells, n_seeds) + "\n")
    return "\n".join(parts), cells


def labels_present(runs: list) -> tuple:
    """(agents in Table 4 order, trainings, number of seeds) of a list of run names."""
    parsed = [r.split("-") for r in runs]
    agents = [a for a in rw.AGENTS if any(p[0] == a for p in parsed)]
    trainings = [t for t in ("F", "FM") if any(p[1] == t for p in parsed)]
    return agents, trainings, len({p[2] for p in parsed})


# --------------------------------------------------------------------------- two versions of the code

def versions_table(before: list, after: list, labels=("before", "after")) -> str:
    """Markdown: every agent x training x scenario cell (E = (E_y + E_z) / 2) of two results.csv row
    lists made by two versions of the code on the same test episodes, with P(after < before).

    The rows are pooled as agents "A|before" and "A|after": seeds are resampled per version,
    test episodes jointly (paired).  If the versions learn alike, about 5 % of the cells fall
    outside [0.025, 0.975] by chance."""
    tag = lambda rows, label: [{**r, "agent": f"{r['agent']}|{label}"} for r in rows if r["training"] != "-"]
    cells = Cells(tag(before, labels[0]) + tag(after, labels[1]))
    keys = sorted({(r["agent"], r["training"]) for r in after if r["training"] != "-"},
                  key=lambda at: (list(rw.AGENTS).index(at[0]), at[1]))
    lines = [f"| run | scenario | {labels[0]} | {labels[1]} | P({labels[1]} < {labels[0]}) |", "|---|---|---|---|---|"]
    outside = total = 0
    for agent, t in keys:
        for s in SCENARIOS:
            b, a = (f"{agent}|{labels[0]}", t, s, "mean"), (f"{agent}|{labels[1]}", t, s, "mean")
            if b not in cells or a not in cells:
                continue
            p = p_less(cells, a, b)
            total += 1
            outside += not 0.025 <= p <= 0.975
            lines.append(f"| {agent}-{t} | {s} | {fmt_cell(cells, b)} | {fmt_cell(cells, a)} | {p:.2f} |")
    lines += ["", f"{outside} of {total} cells outside [0.025, 0.975] (about {0.05 * total:.1f} expected by chance)."]
    return "\n".join(lines)


def pooled_rows(first: list, second: list) -> list:
    """Two grids made on the same test episodes as one with more seeds: the second grid's seeds
    are renumbered after the first's; the (deterministic) baselines are taken once, from the first."""
    shift = 1 + max(int(r["seed"]) for r in first)
    return first + [{**r, "seed": str(int(r["seed"]) + shift)} for r in second if r["training"] != "-"]


if __name__ == "__main__":
    import csv
    import sys
    args = sys.argv[1:]
    pooled = args[:1] == ["--pooled"]
    if len(args) != 2 + pooled:
        sys.exit("usage: python report.py [--pooled] FIRST_results.csv SECOND_results.csv\n"
                 "  compares two versions cell by cell, or (--pooled) reports them as one grid of more seeds")
    read = lambda f: list(csv.DictReader(open(f, newline="")))
    first, second = read(args[-2]), read(args[-1])
    if not pooled:
        print(versions_table(first, second))
    else:
        rows = pooled_rows(first, second)
        runs = sorted({f"{r['agent']}-{r['training']}-s{r['seed']}" for r in rows if r["training"] != "-"})
        agents, trainings, n_seeds = labels_present(runs)
        n_test = sum(r["scenario"] == "fixed" and r["agent"] == "PD" for r in rows)
        print(tables_markdown(rows, agents, trainings, n_seeds, n_test, "python report.py " + " ".join(args), None)[0])
