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
    is equivalent when the 95 % interval of the relative difference lies inside
    +-MARGIN, and is inconclusive otherwise; "A is best among S" compares A with
    the least of the others the same way.  Claims that name no axis use
    E = (E_y + E_z) / 2 per episode.  Spread claims compare each seed's
    interquartile range over its test episodes (the paper's boxes are one agent
    each), per axis.  With one seed the probability covers test-episode noise
    only, and the verdict says so;
  * multiplicity: Holm-Bonferroni over the claims table; stability: every
    verdict again from each half of the seeds;
  * what would decide an inconclusive claim: its interval's variance split into
    training noise (shrinks with seeds) and test-episode noise (does not), and
    the seeds (at today's and at 4x the test episodes) at which today's
    difference would be decided.
"""
from __future__ import annotations

import zlib

import numpy as np

import rewards as rw
from claims import SCENARIOS, Claim, paper_claims

TABLE_NUMBER = {"fixed": 5, "square": 6, "blinking": 7}
BASELINE_LABELS = ("PD", "PD-tuned")
N_BOOT = 4000                  # replicates: P resolves 1/4000, below Holm's smallest threshold (0.05 / ~45)
HOLDS, FAILS = 0.95, 0.05
MARGIN = 0.10                  # equivalence margin, relative to the better cell (justified in tables.md)


class Cells:
    """Per-episode errors of every table cell, and their bootstrap replicates."""

    def __init__(self, rows: list, seed: int = 0, resample: tuple = ("seeds", "episodes")):
        """`resample` names what the bootstrap resamples; one of the two alone splits an
        interval into its training-noise and test-episode-noise parts (`seeds_to_decide`)."""
        if not resample or set(resample) - {"seeds", "episodes"}:
            raise ValueError(f"resample must name 'seeds' and/or 'episodes', not {resample!r}")
        self.resample = tuple(resample)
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
        seeds = self._rng("seeds", agent, training, scenario).integers(k, size=(N_BOOT, k)) \
            if "seeds" in self.resample else np.broadcast_to(np.arange(k), (N_BOOT, k))
        eps = self._rng("episodes", scenario).integers(n, size=(N_BOOT, n)) \
            if "episodes" in self.resample else np.broadcast_to(np.arange(n), (N_BOOT, n))
        return d[seeds[..., None], eps[:, None, :]]

    def boot(self, key) -> np.ndarray:
        """Bootstrap replicates of the cell statistic, (N_BOOT,)."""
        if key not in self._boot:
            self._boot[key] = np.median(np.median(self.resampled(key), axis=2), axis=1)
        return self._boot[key]

    def spread(self, key) -> float:
        """Median over seeds of each seed's interquartile range over its test episodes (a paper box per seed)."""
        return float(np.median(np.subtract(*np.percentile(self.data[key], [75, 25], axis=1))))

    def boot_spread(self, key) -> np.ndarray:
        """Bootstrap replicates of `spread`, (N_BOOT,)."""
        iqr = np.subtract(*np.percentile(self.resampled(key), [75, 25], axis=2))      # (N_BOOT, seeds)
        return np.median(iqr, axis=1)

    def between_seed_spread(self, key) -> float:
        """Interquartile range across seeds of the per-seed medians: training instability, its own quantity."""
        return float(np.subtract(*np.percentile(np.median(self.data[key], axis=1), [75, 25])))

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

def claim_statistics(cells: Cells, claim: Claim):
    """(A, B, numbers) for a claim read as "A < B": bootstrap replicates of the two sides, so that
    P = P(A < B) is the probability the claim is true and (A - B) / min(A, B) its relative
    difference; None when runs are missing.  For "x is best", A = x and B = the least of the
    others; "x is worst": A = the most of the others, B = x; spreads compare per-seed IQRs."""
    kind, args = claim.kind, claim.args
    if kind in ("best", "worst", "not_best"):
        x, t, scenario, axis, group = args
        keys = [(g, t, scenario, axis) for g in group]
        if any(k not in cells for k in keys):
            return None
        me = cells.boot(keys[group.index(x)])
        others = np.stack([cells.boot(k) for k in keys if k[0] != x])
        ranked = sorted(keys, key=cells.point)
        pick = ranked[-1] if kind == "worst" else ranked[0]
        numbers = f"{x}: {cells.point((x, t, scenario, axis)):.2f}; {'worst' if kind == 'worst' else 'best'} " \
                  f"here: {pick[0]} {cells.point(pick):.2f}"
        if kind == "worst":
            return others.max(axis=0), me, numbers
        if kind == "not_best":           # "x is not the best": the best of the others beats x
            return others.min(axis=0), me, numbers
        return me, others.min(axis=0), numbers
    a, b = args
    if kind == "less":
        if a not in cells or b not in cells:
            return None
        return cells.boot(a), cells.boot(b), f"{cells.point(a):.2f} vs {cells.point(b):.2f}"
    if any(k not in cells for k in a + b):
        return None
    if kind == "group_less":
        mean = lambda ks: np.mean([cells.boot(k) for k in ks], axis=0)
        return mean(a), mean(b), f"mean {np.mean([cells.point(k) for k in a]):.2f} vs " \
                                 f"{np.mean([cells.point(k) for k in b]):.2f}"
    if kind == "narrower":
        spread = lambda ks: np.mean([cells.boot_spread(k) for k in ks], axis=0)
        point = lambda ks: np.mean([cells.spread(k) for k in ks])
        between = lambda ks: np.mean([cells.between_seed_spread(k) for k in ks])
        return spread(a), spread(b), (f"per-seed IQR {point(a):.2f} vs {point(b):.2f}; between-seed IQR of "
                                      f"seed medians {between(a):.2f} vs {between(b):.2f} (not the claim)")
    raise ValueError(kind)


def verdict(p: float, rel_interval: tuple | None = None, margin: float = 0.10) -> str:
    """holds (P >= 0.95), does not hold (P <= 0.05), equivalent (the 95 % interval of the relative
    difference inside +-margin), else inconclusive."""
    if p >= HOLDS:
        return "holds"
    if p <= FAILS:
        return "does not hold"
    if rel_interval is not None and -margin < rel_interval[0] and rel_interval[1] < margin:
        return "equivalent"
    return "inconclusive"


def judge(cells: Cells, claim: Claim, margin: float = MARGIN):
    """(P, relative-difference interval, verdict, numbers, p-value of the verdict) of a claim, or None
    when runs are missing.  P counts ties as half (identical cells give P = 0.5).  The p-value is
    two-sided for holds / does not hold, 2 min(P, 1 - P), since either can be decided; for
    equivalence it is 2 max(P(rel <= -margin), P(rel >= margin)) (two one-sided tests), so each
    verdict is a test at level 0.05; an inconclusive claim carries the smaller of the two."""
    got = claim_statistics(cells, claim)
    if got is None:
        return None
    a, b, numbers = got
    p = float(np.mean(a < b) + 0.5 * np.mean(a == b))
    rel = (a - b) / np.maximum(np.minimum(a, b), 1e-9)
    lo, hi = np.percentile(rel, [2.5, 97.5])
    v = verdict(p, (lo, hi), margin)
    p_order = 2 * min(p, 1 - p)
    p_equiv = 2 * max(np.mean(rel <= -margin), np.mean(rel >= margin))
    p_value = {"holds": p_order, "does not hold": p_order, "equivalent": p_equiv}.get(v, min(p_order, p_equiv))
    return p, (float(lo), float(hi)), v, numbers, float(min(p_value, 1.0))


def relative_difference(cells: Cells, claim: Claim) -> np.ndarray | None:
    """Bootstrap replicates of a claim's relative difference (A - B) / min(A, B)."""
    got = claim_statistics(cells, claim)
    if got is None:
        return None
    a, b, _ = got
    return (a - b) / np.maximum(np.minimum(a, b), 1e-9)


MAX_SEEDS = 1000                # the projection searches seed counts up to this


def noise_views(rows: list, cells: Cells | None = None) -> dict:
    """The rows bootstrapped three ways: both noises, seeds alone, test episodes alone."""
    return {"both": cells or Cells(rows), "seeds": Cells(rows, resample=("seeds",)),
            "episodes": Cells(rows, resample=("episodes",))}


def seeds_to_decide(views: dict, claim: Claim, n_seeds: int, margin: float = MARGIN,
                    episode_factor: float = 1.0) -> dict | None:
    """The seeds per cell at which `claim` would just be decided if its relative difference d
    (the bootstrap median) stayed where it is: a planning number, not a promise (if today's d
    were the truth, a grid of that size would decide the claim about half the time).

    The bootstrap variance of d is split by bootstrapping the seeds alone (training noise,
    shrinks as 1 / seeds) and the test episodes alone (does not shrink with seeds):
    var(n') = var_seeds * n / n' + var_episodes / k for n' seeds and k times the test episodes
    (`episode_factor`).  The projected replicates are today's, shrunk about d by
    sqrt(var(n') / var(n)), so they keep the skew of today's (e.g. of "x is best", a difference
    against the least of the others), and the verdict rule itself is applied to them; at n' = n and
    k = 1 they are today's replicates, so an inconclusive claim always projects to more seeds than
    it has.  Returns the least n' <= MAX_SEEDS that decides it, MAX_SEEDS + 1 if more are needed,
    None if no number of seeds would (the test-episode part alone is too wide)."""
    full = relative_difference(views["both"], claim)
    if full is None:
        return None
    parts = [relative_difference(views[what], claim) for what in ("seeds", "episodes")]
    d = float(np.median(full))
    var_s, var_e = (float(np.var(p)) for p in parts)
    out = {"d": d, "se_seeds": var_s ** 0.5, "se_episodes": (var_e / episode_factor) ** 0.5, "seeds": None}
    if var_s + var_e == 0:
        return out

    def decided(n_new: float) -> bool:
        shrink = np.sqrt((var_s * n_seeds / n_new + var_e / episode_factor) / (var_s + var_e))
        rel = d + (full - d) * shrink
        p = float(np.mean(rel < 0) + 0.5 * np.mean(rel == 0))
        return verdict(p, tuple(np.percentile(rel, [2.5, 97.5])), margin) != "inconclusive"

    if not decided(np.inf):
        return out
    if not decided(MAX_SEEDS):
        return {**out, "seeds": MAX_SEEDS + 1}
    lo, hi = 0, MAX_SEEDS                      # decided(hi); not decided(lo) (0 seeds: no information)
    while hi - lo > 1:                         # the shrink falls with n', so decided() is monotone
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if decided(mid) else (mid, hi)
    return {**out, "seeds": hi}


def projection_table(views: dict, n_seeds: int, n_test: int, undecided: list, margin: float = MARGIN,
                     episode_factor: int = 4) -> str:
    """`seeds_to_decide` for the inconclusive claims, with the test episodes of now and `episode_factor`
    times as many, and the count still inconclusive at more seeds."""
    lines = ["### Seeds that would decide the inconclusive claims", "",
             "Projection (`report.seeds_to_decide`): the seeds per cell at which the verdict rule would just "
             "decide a claim if its relative difference d stayed at today's bootstrap median. Its bootstrap "
             "variance is split into training noise (bootstrap over seeds alone, shrinks as 1/seeds) and "
             "test-episode noise (bootstrap over episodes alone, does not), and today's replicates are shrunk "
             "about d accordingly. A planning number and optimistic: if today's d were the truth, a grid of that "
             "size would decide the claim about half the time, and claims decided today can fall back. \"never\": "
             "no number of seeds would (the test-episode noise alone is too wide, or d sits at the margin). "
             "se: the standard error of d from each noise alone, today.", "",
             f"| claim | d | se (training noise) | se (test episodes) | seeds to decide, {n_test} test episodes | "
             f"… {episode_factor * n_test} test episodes |", "|---|---|---|---|---|---|"]
    need = {1: [], episode_factor: []}
    n_txt = lambda n: "never" if n is None else (f"{n}" if n <= MAX_SEEDS else f"> {MAX_SEEDS}")
    for c in undecided:
        pr = {k: seeds_to_decide(views, c, n_seeds, margin, k) for k in need}
        if pr[1] is None:
            continue
        for k in need:
            need[k].append(pr[k]["seeds"])
        lines.append(f"| {c.text}{' *(ours)*' if c.ours else ''} | {100 * pr[1]['d']:+.0f} % | "
                     f"{100 * pr[1]['se_seeds']:.0f} % | {100 * pr[1]['se_episodes']:.0f} % | "
                     f"{n_txt(pr[1]['seeds'])} | {n_txt(pr[episode_factor]['seeds'])} |")
    left = lambda k, m: sum(n is None or n > m for n in need[k])
    for k, n_ep in ((1, n_test), (episode_factor, episode_factor * n_test)):
        lines += ["", f"Projected still inconclusive with {n_ep} test episodes: " + ", ".join(
            f"{left(k, m)} at {m} seeds" for m in (2 * n_seeds, 4 * n_seeds, 10 * n_seeds)) + f" (of the "
            f"{len(need[k])} inconclusive now; {sum(n is None for n in need[k])} never by seeds alone)."]
    return "\n".join(lines)


def holm(pvalues: list, alpha: float = 0.05) -> list:
    """Holm-Bonferroni step-down: which of the p-values (None = no test) are rejected at family level alpha."""
    tested = sorted((p, i) for i, p in enumerate(pvalues) if p is not None)
    m, keep, out = len(tested), True, [None] * len(pvalues)
    for k, (p, i) in enumerate(tested):
        keep = keep and p <= alpha / (m - k)
        out[i] = keep
    return out


def split_halves(rows: list) -> tuple | None:
    """The RL rows split by training seed into the lower and the upper half (baselines in both), or None
    with fewer than 4 seeds."""
    seeds = sorted({int(r["seed"]) for r in rows if r["training"] != "-"})
    if len(seeds) < 4:
        return None
    low = set(seeds[:len(seeds) // 2])
    pick = lambda lower: [r for r in rows if r["training"] == "-" or (int(r["seed"]) in low) == lower]
    return pick(True), pick(False)


def claims_table(cells: Cells, n_seeds: int, halves: tuple | None = None, margin: float = MARGIN) -> str:
    """The claims with P, verdict, the Holm-Bonferroni column and, given `halves` (two Cells), each
    half's verdict; followed by the counts."""
    judged = [(c, judge(cells, c, margin)) for c in paper_claims()]
    skipped = sum(j is None for _, j in judged)
    judged = [(c, j) for c, j in judged if j is not None]
    decided = [j[2] != "inconclusive" for _, j in judged]
    survives = holm([j[4] for _, j in judged])                     # every claim is a test in the family
    lines = ["### The paper's claims", "",
             "| claim | paper | here | P | rel. diff. [95 %] | verdict | Holm | halves |", "|---|---|---|---|---|---|---|---|"]
    counts, agree, flips, contradictions = {}, 0, [], 0
    for (c, (p, rel, v, numbers, _)), dp, ok in zip(judged, decided, survives):
        counts[v] = counts.get(v, 0) + 1
        halves_col = ""
        if halves is not None:
            hv = [judge(h, c, margin) for h in halves]
            hv = [x[2] if x else "–" for x in hv]
            same = hv[0] == hv[1]
            agree += same
            if not same:
                flips.append(c.text)
                contradictions += {hv[0], hv[1]} == {"holds", "does not hold"}
            halves_col = f"{hv[0]} / {hv[1]}" + ("" if same else " **(flips)**")
        holm_col = ("yes" if ok else "no") if dp else ""
        text = c.text + (" *(ours)*" if c.ours else "")
        v_txt = v + (" (1 seed)" if n_seeds < 2 else "")
        lines.append(f"| {text} | {c.source} | {numbers} | {p:.3f} | {100 * rel[0]:+.0f} %, {100 * rel[1]:+.0f} % "
                     f"| {v_txt} | {holm_col} | {halves_col} |")
    n = len(judged)
    summary = ", ".join(f"{counts.get(v, 0)} {v}" for v in ("holds", "does not hold", "equivalent", "inconclusive"))
    n_decided = sum(decided)
    n_holm = sum(bool(ok) for ok, dp in zip(survives, decided) if dp)
    lines += ["", f"{n} claims: {summary} ({sum(not c.ours for c, _ in judged)} of them the paper's, the rest marked "
              f"*(ours)*). Of the {n_decided} decided (holds / does not hold / equivalent), {n_holm} survive Holm-Bonferroni at "
              f"family level 0.05 across all {n} claims."]
    if halves is not None:
        lines += ["", f"Split-half stability: {agree} of {n} verdicts ({100 * agree / max(n, 1):.0f} %) are the same in "
                  f"the lower and the upper half of the seeds; {contradictions} of the {len(flips)} flips go from holds "
                  "to does not hold, the others between a decided verdict and inconclusive (or equivalent)"
                  + (f". Flips: {'; '.join(flips)}." if flips else ".")]
    if skipped:
        lines += ["", f"{skipped} more claims need agents that this command did not run "
                  "(`--agent all` runs them all)."]
    return "\n".join(lines)


VERDICT_RULE = (
    "Verdict rule (`report.py`): a claim \"A < B\" (for \"x is best\": x against the least of the others) "
    "*holds* if the bootstrap probability P(A < B) ≥ {holds}, *does not hold* if P ≤ {fails}, is *equivalent* "
    "if the 95 % bootstrap interval of the relative difference (A − B) / min(A, B) lies inside ±{margin:.0f} %, "
    "else *inconclusive*. The margin, fixed before the grid: ±{margin:.0f} % of the better cell is about the "
    "test-episode noise of one agent's cell at the default 32 test episodes per scenario, i.e. about the "
    "smallest difference they resolve for one agent even without training noise, so a smaller margin could "
    "rarely be met (the 95 % half-width of the paper's PD, a deterministic agent, from resampling its {n_test} "
    "test episodes: {noise}). *Holm*: whether a decided verdict survives a "
    "Holm–Bonferroni correction over all claims of the table at family level 0.05, with the bootstrap p-value "
    "of the verdict: 2·min(P, 1 − P) for holds / does not hold (two-sided, as either can be decided), "
    "2·max(P(rel ≤ −margin), P(rel ≥ margin)) for equivalent. *halves*: the verdict from the lower and the "
    "upper half of the seeds alone. Numbers: cell medians in cm. \"(1 seed)\": the probability covers "
    "test-episode noise only, not training noise.")


def episode_noise(cells: Cells, agent: str = "PD") -> str:
    """The relative 95 % half-width of one deterministic agent's cells from test-episode resampling alone."""
    out = []
    for s in SCENARIOS:
        key = (agent, "F", s, "mean")
        if key in cells:
            lo, hi = np.percentile(cells.boot(key), [2.5, 97.5])
            half = 100 * (hi - lo) / 2 / cells.point(key)
            n = cells.data[key].shape[1]
            at_32 = "" if n == 32 else f" (≈ ±{half * np.sqrt(n / 32):.0f} % at 32)"
            out.append(f"{s} ±{half:.0f} %{at_32}")
    return ", ".join(out) or "n/a"


def tables_markdown(rows: list, agents: list, trainings: list, n_seeds: int, n_test: int,
                    command: str, wall_s: float, reused: int = 0, compute: str = "") -> tuple:
    """The whole tables.md, and the Cells it was computed from."""
    cells = Cells(rows)
    took = ("" if wall_s is None else f"(this command: {wall_s / 60:.1f} min before writing its outputs"
            + (f", reusing {reused} runs finished earlier)" if reused else ")"))
    head = (f"# uavtrack results\n\nProduced by `{command}`{' ' + took if took else ''}. {n_seeds} seed(s) per "
            f"agent, {n_test} test episodes per scenario, the same episodes for every agent; E = RMS of the true "
            "tracking error over the episode, in cm. A cell is the median over seeds of the per-seed median over "
            "test episodes" + (", with a 95 % hierarchical-bootstrap interval (`report.py`)." if n_seeds > 1 else ".")
            + (f" {compute}" if compute else "") + "\n")
    parts = [head, VERDICT_RULE.format(holds=HOLDS, fails=FAILS, margin=100 * MARGIN, n_test=n_test,
                                       noise=episode_noise(cells)) + "\n"]
    parts += [scenario_table(cells, s, agents, trainings) + "\n" for s in SCENARIOS]
    halves = split_halves(rows)
    parts.append(claims_table(cells, n_seeds, halves and tuple(Cells(h) for h in halves)) + "\n")
    if n_seeds > 1:
        undecided = [c for c in paper_claims() if (j := judge(cells, c)) is not None and j[2] == "inconclusive"]
        parts.append(projection_table(noise_views(rows, cells), n_seeds, n_test, undecided) + "\n")
    return "\n".join(parts), cells


def labels_present(runs: list) -> tuple:
    """(agents in Table 4 order, trainings, number of seeds) of a list of run names."""
    parsed = [r.split("-") for r in runs]
    agents = [a for a in rw.AGENTS if any(p[0] == a for p in parsed)]
    trainings = [t for t in ("F", "FM") if any(p[1] == t for p in parsed)]
    return agents, trainings, len({p[2] for p in parsed})


# --------------------------------------------------------------------------- two versions of the code

def p_less(cells: Cells, a, b) -> float:
    return float(np.mean(cells.boot(a) < cells.boot(b)))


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


def main(argv=None) -> None:
    import argparse
    import csv
    p = argparse.ArgumentParser(description="Compare two results.csv cell by cell; or (--pooled) report them as "
                                            "one grid of more seeds; or report one results.csv, optionally a "
                                            "subset of its trainings and seeds (tables.md to stdout).")
    p.add_argument("results", nargs="+", help="one or two results.csv files")
    p.add_argument("--pooled", action="store_true", help="two grids reported as one of more seeds")
    p.add_argument("--training", nargs="+", choices=("F", "FM"), help="one file: keep these trainings")
    p.add_argument("--seed", nargs="+", type=int, help="one file: keep these training seeds")
    a = p.parse_args(argv)
    if len(a.results) not in (1, 2) or (len(a.results) == 1) == a.pooled:
        p.error("give two files (or --pooled and two files), or one file to report")
    if len(a.results) == 2 and (a.training or a.seed):
        p.error("--training and --seed select from one file")
    read = lambda f: list(csv.DictReader(open(f, newline="")))
    files = [read(f) for f in a.results]
    if len(files) == 2 and not a.pooled:
        print(versions_table(*files))
        return
    rows = pooled_rows(*files) if a.pooled else [
        r for r in files[0] if r["training"] == "-" or ((a.training is None or r["training"] in a.training)
                                                        and (a.seed is None or int(r["seed"]) in a.seed))]
    runs = sorted({f"{r['agent']}-{r['training']}-s{r['seed']}" for r in rows if r["training"] != "-"})
    if not runs:
        p.error("no runs left after --training / --seed")
    agents, trainings, n_seeds = labels_present(runs)
    n_test = sum(r["scenario"] == "fixed" and r["agent"] == "PD" for r in rows)
    command = "python report.py " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    print(tables_markdown(rows, agents, trainings, n_seeds, n_test, command, None)[0])


if __name__ == "__main__":
    main()
