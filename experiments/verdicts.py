"""The statistics behind the verdicts (beyond the paper, which reports single runs):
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

from experiments.claims import Claim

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


# --------------------------------------------------------------------------- multiplicity and stability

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
