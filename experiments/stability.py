"""How far the verdicts can be trusted: Monte-Carlo error, fresh seeds, seed resamples, and what
more seeds would buy (the rule itself is in verdicts.py).

  * `bootstrap_seed_check`: the verdicts again with other bootstrap random seeds (same data);
    a verdict that changes is decided by Monte-Carlo error, not by the data.
  * `fresh_seeds`: the verdicts of two disjoint sets of training seeds (e.g. 0-9 and the fresh
    10-19), each on its own: reversals holds <-> does not hold (goal 0), and how many decided
    verdicts of the first set the second confirms.
  * `seed_bootstrap`: resample the training seeds of every (agent, training), re-judge; the share
    of resamples that give the verdict of the data (how often a fresh grid of the same size would
    repeat it, by the bootstrap's reckoning).
  * `decide_probability`: the predictive probability that a claim is decided at n' seeds (and k
    times the test episodes): today's relative difference d and its variance split into training
    noise var_s (bootstrap over seeds alone) and test-episode noise var_e (over episodes alone).
    With the grid extended, d' = d + N(0, var_s (n' - n) / n' + var_e (k - 1) / k) (the new seeds'
    and episodes' share; a flat prior on the true difference), and the verdict rule applied with
    se'^2 = var_s n / n' + var_e / k.  Unlike "the seeds at which today's d would just be decided",
    it counts the chance that d moves, so its expected count of decided claims can be checked
    against the fresh seeds (`fresh_seeds` does).
"""
from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

from experiments.claims import Claim
from experiments.verdicts import LEVEL, MARGIN, Cells, comparisons, judge

ORDERED = ("holds", "does not hold")
N_SEED_RESAMPLES = 50
N_BOOT_RESAMPLED = 1000         # replicates per seed resample (its verdict's own Monte-Carlo error is small beside the seeds')


def verdicts_of(cells: Cells, claims: list, margin: float = MARGIN) -> dict:
    """{claim text: Verdict} for the claims whose runs are present."""
    out = {}
    for c in claims:
        v = judge(cells, c, margin)
        if v is not None:
            out[c.text] = v
    return out


def bootstrap_seed_check(rows: list, claims: list, seeds=(0, 1, 2, 3, 4), first: Cells | None = None) -> dict:
    """{claim text: [verdict at each bootstrap random seed]} (`first`: the Cells of seeds[0], reused).
    Only a claim with a test's p-value within 5 Monte-Carlo standard errors of the level is
    re-judged (`Verdict.near_level`); the others keep their verdict, listed once."""
    first = first or Cells(rows, seed=seeds[0])
    base = verdicts_of(first, claims)
    near = [c for c in claims if c.text in base and base[c.text].near_level()]
    out = {t: [v.verdict] for t, v in base.items()}
    for s in seeds[1:]:
        for text, v in verdicts_of(Cells(rows, seed=s, n_boot=first.n_boot), near).items():
            out[text].append(v.verdict)
    return out


def split_by_seed(rows: list, first: set) -> tuple:
    """The rows of the training seeds in `first` and of the others (the deterministic baselines in both)."""
    pick = lambda inside: [r for r in rows if r["training"] == "-" or (int(r["seed"]) in first) == inside]
    return pick(True), pick(False)


def fresh_seeds(rows: list, claims: list, first: set, all_cells: Cells | None = None) -> dict:
    """Per claim the verdict at all seeds, of the seeds in `first` and of the others alone; the
    counts of reversals (holds <-> does not hold between the two sets), of the first set's decided
    verdicts that the second confirms, and the first set's projection of the decided count at all
    seeds against what all seeds decide."""
    low, high = split_by_seed(rows, first)
    cells = {"all": all_cells or Cells(rows), "first": Cells(low), "second": Cells(high)}
    got = {k: verdicts_of(c, claims) for k, c in cells.items()}
    per_claim, reversals, decided_first, confirmed = {}, [], 0, 0
    for c in claims:
        if not all(c.text in g for g in got.values()):
            continue
        v = {k: got[k][c.text].verdict for k in got}
        per_claim[c.text] = v
        if {v["first"], v["second"]} == set(ORDERED):
            reversals.append(c.text)
        if v["first"] != "inconclusive":
            decided_first += 1
            confirmed += v["second"] == v["first"]
    n_first = len({int(r["seed"]) for r in low if r["training"] != "-"})
    n_all = len({int(r["seed"]) for r in rows if r["training"] != "-"})
    views = noise_views(low, cells["first"])
    predicted = [decide_probability(views, c, n_first, n_all) for c in claims if c.text in per_claim]
    return {"claims": per_claim, "reversals": reversals, "decided_first": decided_first, "confirmed": confirmed,
            "predicted_decided_all": float(sum(p for p in predicted if p is not None)),
            "decided_all": sum(v["all"] != "inconclusive" for v in per_claim.values()),
            "seeds": (n_first, n_all - n_first)}


def seed_bootstrap(cells: Cells, claims: list, n_resamples: int = N_SEED_RESAMPLES, seed: int = 0) -> dict:
    """{claim text: share of seed resamples whose verdict equals the data's}.  Each resample draws the
    seeds of every RL (agent, training) with replacement and re-judges with the full bootstrap on
    them (the episode resamples are shared, so a resample costs no new episode medians)."""
    base = verdicts_of(cells, claims)
    groups = {}
    for key, d in cells.data.items():
        if d.shape[0] > 1:
            groups[key[:2]] = d.shape[0]
    rng = np.random.default_rng(seed)
    same = {t: 0 for t in base}
    for _ in range(n_resamples):
        view = cells.with_seeds({g: rng.integers(k, size=k) for g, k in sorted(groups.items())},
                                min(N_BOOT_RESAMPLED, cells.n_boot))
        for t, v in verdicts_of(view, [c for c in claims if c.text in base]).items():
            same[t] += v.verdict == base[t].verdict
    return {t: s / n_resamples for t, s in same.items()}


# --------------------------------------------------------------------------- what more seeds would buy

def noise_views(rows: list, cells: Cells | None = None) -> dict:
    """The rows bootstrapped three ways: both noises, seeds alone, test episodes alone (the last
    shares the episode resamples, and so the episode medians, of `cells`)."""
    both = cells or Cells(rows)
    episodes = Cells(rows, seed=both.seed, resample=("episodes",), n_boot=both.n_boot)
    episodes._per_seed, episodes._counts = both._per_seed, both._counts
    return {"both": both, "seeds": Cells(rows, seed=both.seed, resample=("seeds",), n_boot=both.n_boot),
            "episodes": episodes}


def _nearest(claim: Claim, cells: Cells, rivals: dict) -> str:
    """The rival a best / worst claim is nearest to: the best (worst) of the others by the point estimate."""
    x, t, scenario, axis, _ = claim.args
    pt = lambda g: cells.point((g, t, scenario, axis), claim.stat)
    return (max if claim.kind == "worst" else min)(rivals, key=pt)


def noise_split(views: dict, claim: Claim) -> dict | None:
    """d (the bootstrap median of the claim's relative difference; best / worst: against the nearest
    rival), its standard error from training noise alone and from test-episode noise alone, and the
    critical values of the interval's two ends (the lower end of best / worst is Bonferroni-corrected)."""
    got = {k: comparisons(v, claim) for k, v in views.items()}
    if got["both"] is None:
        return None
    kind, rivals, _ = got["both"]
    g = _nearest(claim, views["both"], rivals) if kind in ("best", "worst", "not_best") else ""
    k = len(rivals)
    z, z_k = NormalDist().inv_cdf(1 - LEVEL / 2), NormalDist().inv_cdf(1 - LEVEL / (2 * k))
    z_lo, z_hi = (z_k, z) if kind in ("best", "worst") else (z, z_k) if kind == "not_best" else (z, z)
    sign = -1 if kind == "not_best" else 1
    d = sign * float(np.median(rivals[g]))
    var = {w: float(np.var(got[w][1][g])) for w in ("seeds", "episodes")}
    return {"d": d, "var_s": var["seeds"], "var_e": var["episodes"], "z_lo": z_lo, "z_hi": z_hi}


def decide_probability(views: dict, claim: Claim, n_seeds: int, n_new: float, episode_factor: float = 1.0,
                       margin: float = MARGIN) -> float | None:
    """Predictive probability that `claim` is decided (holds, does not hold or equivalent) with
    n_new seeds per cell and episode_factor times the test episodes (see the module docstring)."""
    s = noise_split(views, claim)
    if s is None:
        return None
    d, var_s, var_e = s["d"], s["var_s"], s["var_e"]
    se = math.sqrt(var_s * n_seeds / n_new + var_e / episode_factor)
    spread = math.sqrt(max(var_s * (n_new - n_seeds) / n_new, 0) + var_e * (episode_factor - 1) / episode_factor)
    lo, hi = -s["z_hi"] * se, s["z_lo"] * se          # d' in [lo, hi]: neither ordering decided
    eq_lo, eq_hi = max(lo, -margin + s["z_lo"] * se), min(hi, margin - s["z_hi"] * se)
    cdf = (lambda x: NormalDist(d, spread).cdf(x)) if spread > 0 else (lambda x: float(d <= x))
    undecided = cdf(hi) - cdf(lo) - (max(cdf(eq_hi) - cdf(eq_lo), 0.0) if eq_hi > eq_lo else 0.0)
    return float(min(max(1 - undecided, 0.0), 1.0))
