"""The statistics behind the verdicts (beyond the paper, which reports single runs).

  * A cell (agent x training x scenario x axis) is the median over training seeds of each
    seed's median over the test episodes (a claim may ask for another percentile of the test
    episodes, `Claim.stat`).  Its interval comes from a hierarchical bootstrap: resample the
    training seeds of the cell, and the test episodes; every agent flies the same test
    episodes, so the episode resample is shared by all cells (paired comparisons).  The runs
    of one training seed share their initial weights and random streams (the same seed seeds
    TD3 and the training env of every agent and training), and their per-seed medians
    correlate (the achievement agents' at +0.39 on average on the 20-seed grid, pair by pair
    from -0.1 to +0.9; `stability.seed_correlations`, printed in tables.md), so the seeds are
    paired too (PAIRED, docs/decisions.md 23): one
    resample of seed indices is shared by every cell with the same training seeds, whatever
    its agent, training or scenario.  A cell whose seeds differ (an agent lacking a seed)
    gets a resample of its own, so its comparisons are unpaired.  PAIRED = False resamples
    the seeds of each agent x training x scenario independently (the design before).
  * One level, LEVEL = 0.05, for everything a verdict prints.  A claim reads "A < B" (less
    error); its statistic is the relative difference rel = (A - B) / min(A, B), and its
    two-sided 95 % bootstrap interval [lo, hi] decides:
        holds          hi < 0                 (one-sided test at 2.5 %)
        does not hold  lo > 0                 (one-sided test at 2.5 %)
        equivalent     -MARGIN < lo, hi < +MARGIN   (TOST, each one-sided test at 2.5 %)
        inconclusive   otherwise.
    The interval's ends are order statistics of the replicates (index LEVEL/2 * N_BOOT), so
    "hi < 0" is exactly "at most 2.5 % of the replicates have rel >= 0": the verdict, its
    interval and its p-value (two-sided, decided iff p <= LEVEL) can never disagree.
  * "x is best among S" is an intersection-union test, read off one interval for
    theta = the relative difference between x and the best of its K rivals (max over the
    rivals r of rel(x, r)):  upper end  max_r hi_r  with each hi_r at 95 %  (x beats EACH rival);
    lower end  max_r lo_r  with each lo_r at 1 - LEVEL / K  (some rival beats x, Bonferroni over
    the K rivals).  Each end is a one-sided 97.5 % bound for theta, so the rule above applies
    unchanged: holds = x beats every rival; does not hold = some rival beats x; equivalent =
    x is within +-MARGIN of the best of the others.  "x is worst" is the same with the
    comparisons reversed, "x is not the best" the negated interval of "x is best".
  * Multiplicity: Holm across the whole claims table, with the p-values of the verdicts reached.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from experiments.claims import Claim
from training import TRAININGS

LEVEL = 0.05                   # every verdict, interval and p-value: two-sided 95 %, each side at 2.5 %
N_BOOT = 4000                  # replicates (a multiple of 40, so LEVEL / 2 * N_BOOT is a whole replicate)
# The equivalence margin, relative to the better cell (docs/decisions.md 29).  Against it, the sensing margin: a tracking UAV cannot act on a
# difference it cannot sense, and its tag detector's pose noise at the tracking distance is
# noise_base_m + noise_per_m * d_ref_m = 0.2 + 0.2 * 1.5 = 0.5 cm per axis (tag_camera.CameraConfig,
# uavtrack.EnvConfig), 3 % of the tag's side (CameraConfig.tag_side_m, 16 cm) and a sixth of the
# 3 cm Algorithm 3 calls "on target" (EnvConfig.trmnl_sta_thrshld).  That margin is therefore
# absolute, about +-0.5 cm, not a percentage: +-10 % equals it at a 5 cm cell, is stricter on the
# fixed and square cells of the achievement agents (2-4 cm: 0.2-0.4 cm, below the sensor's noise)
# and looser on the blinking cells (12-13 cm: 1.2-1.3 cm, still under half the on-target 3 cm).
# 10 % is kept (fixed before the grid, from the test-episode noise of one cell at 32 episodes);
# tables.md prints the verdict counts at +-5/10/15/20 % and at the sensing margin's +-0.5 cm beside it.
MARGIN = 0.10
SENSING_MARGIN_CM = 0.5        # the absolute sensing margin (above), for the comparison in tables.md
PAIRED = True                  # seeds resampled jointly across the cells of the same training seeds (above)
VERDICTS = ("holds", "does not hold", "equivalent", "inconclusive")


@dataclass(frozen=True)
class Verdict:
    """What one claim's data say.  `interval` is (lo, hi) of the claim's relative difference
    (A - B) / min(A, B) for "A < B" (theta for best / worst), at `level`; `p` the bootstrap share
    of replicates on the claimed side (for best / worst the least over the rivals); `p_value` the
    p-value of the verdict reached (decided iff p_value <= LEVEL; inconclusive: the least of the
    candidates), the number Holm corrects."""
    verdict: str
    interval: tuple
    p: float
    p_value: float
    numbers: str
    versus: str = ""           # best / worst: the rival behind each end of the interval
    p_values: tuple = ()       # (holds, does not hold, equivalent): each test's p-value

    def near_level(self, band: float = 5.0) -> bool:
        """Whether a test's p-value lies within `band` Monte-Carlo standard errors of LEVEL (at the
        replicates used): only then can another bootstrap random seed plausibly change the verdict."""
        se = 2 * (LEVEL / 2 * (1 - LEVEL / 2) / self.n_boot * self.rivals) ** 0.5     # Bonferroni terms: x sqrt(K)
        return any(abs(p - LEVEL) < band * se for p in self.p_values)

    n_boot: int = N_BOOT
    rivals: int = 1


class _FirstRows(dict):
    """A view of a Cells' per-seed cache that hands out only the first n replicates."""

    def __init__(self, cells: "Cells", n: int):
        super().__init__()
        self._cells, self._n = cells, n

    def __contains__(self, kq) -> bool:
        return True

    def __getitem__(self, kq):
        key, q = kq
        return self._cells.per_seed(key, q)[:self._n] if q not in (25, 75) else self._spread_part(key, q)

    def _spread_part(self, key, q):
        full = self._cells._per_seed
        if (key, q) not in full:
            full[(key, 25)], full[(key, 75)] = self._cells._percentiles(key, (25, 75))
        return full[(key, q)][:self._n]


class Cells:
    """Per-episode errors of every table cell, and their bootstrap replicates."""

    def __init__(self, rows: list, seed: int = 0, resample: tuple = ("seeds", "episodes"), n_boot: int = N_BOOT,
                 paired: bool = PAIRED):
        """`resample` names what the bootstrap resamples; one of the two alone splits an interval
        into its training-noise and test-episode-noise parts (`stability.project`); `paired`: one
        seed resample shared by the cells of the same training seeds (PAIRED, the module docstring)."""
        if not resample or set(resample) - {"seeds", "episodes"}:
            raise ValueError(f"resample must name 'seeds' and/or 'episodes', not {resample!r}")
        if n_boot % 40:
            raise ValueError(f"n_boot must be a multiple of 40 (LEVEL / 2 of it a whole replicate), not {n_boot}")
        self.resample, self.seed, self.n_boot, self.paired = tuple(resample), seed, n_boot, paired
        data = {}
        for r in rows:
            e = {"y": float(r["E_y"]), "z": float(r["E_z"])}
            e["mean"] = 0.5 * (e["y"] + e["z"])
            trainings = TRAININGS if r["training"] == "-" else (r["training"],)   # baselines: both columns
            for t in trainings:
                for axis, v in e.items():
                    key = (r["agent"], t, r["scenario"], axis)
                    data.setdefault(key, {}).setdefault(int(r["seed"]), []).append(v)
        # (seeds, episodes) arrays; every seed of a cell has the same test episodes
        self.data = {k: np.array([v[s] for s in sorted(v)]) for k, v in data.items()}
        self.seeds = {k: tuple(sorted(v)) for k, v in data.items()}      # the training seeds of each row of data
        self._full_data = self.data              # what `per_seed` reads, also in a `with_seeds` view
        self._per_seed, self._boot, self._columns, self._counts, self._picks = {}, {}, {}, {}, {}
        self._n_all = n_boot                     # replicates computed (a view may use the first n_boot)

    def _rng(self, *parts: str) -> np.random.Generator:
        """A generator fixed by its purpose, so results do not depend on the order of calls."""
        return np.random.default_rng([self.seed, zlib.crc32("/".join(parts).encode())])

    def __contains__(self, key) -> bool:
        return key in self.data

    def point(self, key, q: float = 50) -> float:
        """The cell: median over seeds of each seed's q-th percentile over its test episodes."""
        return float(np.median(np.percentile(self.data[key], q, axis=1)))

    def per_seed(self, key, q: float = 50) -> np.ndarray:
        """Each seed's q-th percentile over the resampled test episodes, (n_boot, seeds)."""
        if (key, q) not in self._per_seed:
            self._per_seed[(key, q)] = self._percentiles(key, (q,))[0]
        return self._per_seed[(key, q)]

    def _percentiles(self, key, qs: tuple) -> list:
        """`per_seed` for several percentiles in one pass.  The episode resample is one multiset of
        counts per replicate and scenario, shared by every cell; a resampled percentile is an order
        statistic (numpy's linear interpolation between two), read from the seed's sorted errors and
        the cumulative counts, so the resample is never materialised.  Only a window of ranks around
        the wanted ones is summed (+-5 binomial sds of the count below a rank); the rare replicate
        whose order statistic falls outside it is recomputed over all ranks."""
        d = self._full_data[key]
        k, n = d.shape
        if "episodes" not in self.resample:
            return [np.broadcast_to(np.percentile(d, q, axis=1), (self.n_boot, k)) for q in qs]
        counts = self._episode_counts(key[2], n)                                   # (n, n_boot)
        order = np.argsort(d, axis=1)
        ranked = np.take_along_axis(d, order, axis=1)                              # (k, n)
        pos = [q / 100 * (n - 1) for q in qs]
        half = int(np.ceil(5 * np.sqrt(n / 4))) + 1
        lo_rank, hi_rank = max(0, int(min(pos)) - half), min(n, int(np.ceil(max(pos))) + half + 1)
        # (k, window, n_boot): replicates last, so the cumulative sum runs over contiguous rows
        cum = counts[order[:, lo_rank:hi_rank]]
        for i in range(1, cum.shape[1]):          # a cumulative sum, in place: numpy's is ~10x slower here
            cum[:, i] += cum[:, i - 1]
        if lo_rank > 0:      # counts below the window, (k, n_boot): one matrix product
            below = ((np.argsort(order, axis=1) < lo_rank).astype(np.float32) @ counts.astype(np.float32))
            cum += below.astype(np.int16)[:, None, :]
        else:
            below = np.zeros((k, self.n_boot), np.int16)
        rows = np.arange(k)[:, None]

        def order_stat(j: int) -> np.ndarray:
            idx = lo_rank + (cum <= j).sum(axis=1, dtype=np.int16)                                # (k, n_boot)
            bad = (below > j) | (cum[:, -1] <= j)                                   # outside the window
            if bad.any():
                b = np.unique(np.nonzero(bad)[1])
                idx[:, b] = (np.cumsum(counts[order][:, :, b], axis=1, dtype=np.int16) <= j).sum(axis=1)
            return ranked[rows, np.minimum(idx, n - 1)].T                           # (n_boot, k)

        out = []
        for p in pos:
            j = int(np.floor(p))
            v = order_stat(j)
            out.append(v + (p - j) * (order_stat(j + 1) - v) if p > j else v)
        return out

    def _episode_counts(self, scenario: str, n: int) -> np.ndarray:
        """How often each test episode is drawn in each replicate, (n, n_boot), shared by the scenario's cells."""
        if scenario not in self._counts:
            self._counts[scenario] = np.ascontiguousarray(self._rng("episodes", scenario).multinomial(
                n, np.full(n, 1 / n), size=self.n_boot).astype(np.int16).T)
        return self._counts[scenario]

    def _seed_pick(self, key, k: int) -> np.ndarray:
        """Which seeds each replicate takes, (n_boot, k): paired, one draw per set of training seeds
        (shared by every cell that has exactly those seeds); unpaired, per (agent, training, scenario)."""
        if "seeds" not in self.resample:
            return np.broadcast_to(np.arange(k), (self.n_boot, k))
        group = ("paired", *map(str, self.seeds[key])) if self.paired else key[:3]
        if (group, k) not in self._picks:
            self._picks[(group, k)] = self._rng("seeds", *group).integers(k, size=(self._n_all, k))[:self.n_boot]
        return self._picks[(group, k)]

    def seed_groups(self) -> dict:
        """{(agent, training): the key its seed resamples are drawn under} for the cells of more than one
        seed: paired, its training seeds (the same draw for every (agent, training) that has them);
        unpaired, itself.  `stability.seed_bootstrap` draws its outer resamples the same way."""
        return {key[:2]: (self.seeds[key] if self.paired else key[:2]) for key, d in self.data.items()
                if d.shape[0] > 1}

    def boot(self, key, q: float = 50) -> np.ndarray:
        """Bootstrap replicates of the cell statistic, (n_boot,)."""
        if (key, q) not in self._boot:
            m = self.per_seed(key, q)
            cols = self._columns.get(key[:2])
            if cols is not None:                                  # an outer resample of the seeds
                m = m[:, cols]
            self._boot[(key, q)] = np.median(np.take_along_axis(m, self._seed_pick(key, m.shape[1]), axis=1), axis=1)
        return self._boot[(key, q)]

    def with_seeds(self, columns: dict, n_boot: int | None = None) -> "Cells":
        """The same cells with the seeds of each (agent, training) replaced by `columns[(agent,
        training)]` (indices into its seeds, repeats allowed): a seed-bootstrap world that
        shares this object's episode resamples, so re-judging it costs no new episode medians;
        `n_boot`: use only the first n_boot replicates (a multiple of 40)."""
        view = object.__new__(Cells)
        view.__dict__.update(self.__dict__)
        view._boot, view._columns = {}, {**self._columns, **columns}
        if n_boot is not None and n_boot != self.n_boot:
            if n_boot % 40 or n_boot > self.n_boot:
                raise ValueError(f"n_boot must be a multiple of 40 up to {self.n_boot}, not {n_boot}")
            view.n_boot, view._picks = n_boot, {}
            view._per_seed = _FirstRows(self, n_boot)
        view.data = {k: (d[columns[k[:2]]] if k[:2] in columns else d) for k, d in self.data.items()}
        return view

    def spread(self, key) -> float:
        """Median over seeds of each seed's interquartile range over its test episodes (a paper box per seed)."""
        return float(np.median(np.subtract(*np.percentile(self.data[key], [75, 25], axis=1))))

    def boot_spread(self, key) -> np.ndarray:
        """Bootstrap replicates of `spread`, (n_boot,)."""
        if (key, 25) not in self._per_seed or (key, 75) not in self._per_seed:
            self._per_seed[(key, 25)], self._per_seed[(key, 75)] = self._percentiles(key, (25, 75))
        iqr = self._per_seed[(key, 75)] - self._per_seed[(key, 25)]
        cols = self._columns.get(key[:2])
        if cols is not None:
            iqr = iqr[:, cols]
        return np.median(np.take_along_axis(iqr, self._seed_pick(key, iqr.shape[1]), axis=1), axis=1)

    def between_seed_spread(self, key) -> float:
        """Interquartile range across seeds of the per-seed medians: training instability, its own quantity."""
        return float(np.subtract(*np.percentile(np.median(self.data[key], axis=1), [75, 25])))

    def interval(self, key) -> tuple | None:
        """95 % interval across seeds, or None for a single seed (no spread across seeds to show)."""
        if self.data[key].shape[0] < 2:
            return None
        lo, hi = np.percentile(self.boot(key), [100 * LEVEL / 2, 100 * (1 - LEVEL / 2)])
        return float(lo), float(hi)


# --------------------------------------------------------------------------- the comparisons of a claim

def rel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Relative difference (a - b) / min(a, b) of paired replicates: < 0 when a has less error."""
    return (a - b) / np.maximum(np.minimum(a, b), 1e-9)


def comparisons(cells: Cells, claim: Claim):
    """(kind, {rival: rel replicates}, numbers) of a claim, or None when runs are missing.
    Pairwise kinds give one comparison "A < B" under the name ""; best / worst / not_best give
    one per rival, rel(x, rival) for best and not_best, rel(rival, x) for worst."""
    kind, args, q = claim.kind, claim.args, claim.stat
    if kind in ("best", "worst", "not_best"):
        x, t, scenario, axis, group = args
        keys = {g: (g, t, scenario, axis) for g in group}
        if any(k not in cells for k in keys.values()):
            return None
        me = cells.boot(keys[x], q)
        rivals = {g: rel(cells.boot(k, q), me) if kind == "worst" else rel(me, cells.boot(k, q))
                  for g, k in keys.items() if g != x}
        ranked = sorted(group, key=lambda g: cells.point(keys[g], q))
        pick = ranked[-1] if kind == "worst" else ranked[0]
        numbers = f"{x}: {cells.point(keys[x], q):.2f}; {'worst' if kind == 'worst' else 'best'} " \
                  f"here: {pick} {cells.point(keys[pick], q):.2f}"
        return kind, rivals, numbers
    a, b = args
    if kind == "less":
        if a not in cells or b not in cells:
            return None
        return kind, {"": rel(cells.boot(a, q), cells.boot(b, q))}, f"{cells.point(a, q):.2f} vs {cells.point(b, q):.2f}"
    if any(k not in cells for k in a + b):
        return None
    if kind == "group_less":
        # Agent by agent: the geometric mean over the pairs of the ratios a_i / b_i, so that each agent
        # weighs the same whatever its cm (a mean of cm would be the noisy classical agents' verdict).
        if len(a) != len(b):
            raise ValueError(f"group_less pairs the cells of its two groups: {len(a)} against {len(b)}")
        log_ratio = lambda x, y: np.log(np.maximum(x, 1e-9)) - np.log(np.maximum(y, 1e-9))
        g = np.exp(np.mean([log_ratio(cells.boot(x, q), cells.boot(y, q)) for x, y in zip(a, b)], axis=0))
        each = np.array([cells.point(y, q) / cells.point(x, q) for x, y in zip(a, b)])     # b_i / a_i
        return kind, {"": rel(g, np.ones_like(g))}, (
            f"per-agent ratio {b[0][1]}/{a[0][1]}: geometric mean {np.exp(np.mean(np.log(each))):.2f} "
            f"({each.min():.2f}-{each.max():.2f} across the {len(each)})")
    if kind == "narrower":
        spread = lambda ks: np.mean([cells.boot_spread(k) for k in ks], axis=0)
        point = lambda ks: np.mean([cells.spread(k) for k in ks])
        between = lambda ks: np.mean([cells.between_seed_spread(k) for k in ks])
        return kind, {"": rel(spread(a), spread(b))}, (
            f"per-seed IQR {point(a):.2f} vs {point(b):.2f}; between-seed IQR of seed medians "
            f"{between(a):.2f} vs {between(b):.2f} (not the claim)")
    raise ValueError(kind)


def tails(r: np.ndarray, margin: float) -> dict:
    """Shares of replicates at or beyond 0 and +-margin (the one-sided bootstrap p-values)."""
    return {"ge0": float(np.mean(r >= 0)), "le0": float(np.mean(r <= 0)),
            "ge_m": float(np.mean(r >= margin)), "le_m": float(np.mean(r <= -margin))}


def order_stat(r: np.ndarray, alpha_side: float, upper: bool) -> float:
    """The replicate at one-sided level alpha_side from the top (upper) or the bottom: its side of
    a threshold t says whether at most floor(alpha_side * n) replicates lie at or beyond t."""
    j = int(np.floor(alpha_side * len(r) + 1e-9))
    s = np.partition(r, (j, len(r) - 1 - j))
    return float(s[len(r) - 1 - j] if upper else s[j])


def verdict(interval: tuple, margin: float = MARGIN) -> str:
    """The rule: holds iff the interval lies below 0, does not hold iff above 0, equivalent iff
    inside +-margin, else inconclusive (ordering first: an interval below 0 inside the margin holds)."""
    lo, hi = interval
    if hi < 0:
        return "holds"
    if lo > 0:
        return "does not hold"
    if -margin < lo and hi < margin:
        return "equivalent"
    return "inconclusive"


def judge(cells: Cells, claim: Claim, margin: float = MARGIN) -> Verdict | None:
    """The Verdict of a claim, or None when runs are missing (see the module docstring for the rule).
    Pairwise: the 95 % interval of rel; p-values 2 min(P(rel >= 0), P(rel <= 0)) for an ordering,
    2 max(P(rel <= -m), P(rel >= m)) for equivalence.  Best / worst (intersection-union):
    holds 2 max_r P(rel_r >= 0); does not hold 2 K min_r P(rel_r <= 0) (Bonferroni over the K
    rivals); equivalent 2 max(max_r P(rel_r >= m), K min_r P(rel_r <= -m)); not_best mirrors best."""
    got = comparisons(cells, claim)
    if got is None:
        return None
    kind, rivals, numbers = got
    side = LEVEL / 2
    t = {g: tails(r, margin) for g, r in rivals.items()}
    if kind in ("less", "group_less", "narrower"):
        (r,), (tt,) = rivals.values(), t.values()
        iv = (order_stat(r, side, False), order_stat(r, side, True))
        p_claim = float(np.mean(r < 0) + 0.5 * np.mean(r == 0))
        p_holds, p_fails, p_equiv = 2 * tt["ge0"], 2 * tt["le0"], 2 * max(tt["le_m"], tt["ge_m"])
        versus = ""
    else:
        k = len(rivals)
        his = {g: order_stat(r, side, True) for g, r in rivals.items()}          # each at 95 %
        los = {g: order_stat(r, side / k, False) for g, r in rivals.items()}     # each at 1 - LEVEL / K
        g_hi, g_lo = max(his, key=his.get), max(los, key=los.get)
        iv = (los[g_lo], his[g_hi])
        p_claim = min(float(np.mean(r < 0)) for r in rivals.values())
        p_holds = 2 * max(x["ge0"] for x in t.values())
        p_fails = 2 * k * min(x["le0"] for x in t.values())
        p_equiv = 2 * max(max(x["ge_m"] for x in t.values()), k * min(x["le_m"] for x in t.values()))
        versus = f"lower end vs {g_lo}, upper end vs {g_hi}"
        if kind == "not_best":                    # "some rival beats x": the negated interval of "x is best"
            iv, p_holds, p_fails = (-iv[1], -iv[0]), p_fails, p_holds
            p_claim = 1 - min(float(np.mean(r <= 0)) for r in rivals.values())
            versus = f"lower end vs {g_hi}, upper end vs {g_lo}"
    v = verdict(iv, margin)
    p_value = {"holds": p_holds, "does not hold": p_fails, "equivalent": p_equiv}.get(v, min(p_holds, p_fails, p_equiv))
    return Verdict(v, iv, p_claim, float(min(p_value, 1.0)), numbers, versus,
                   tuple(float(min(x, 1.0)) for x in (p_holds, p_fails, p_equiv)), len(next(iter(rivals.values()))),
                   len(rivals))


def holm(pvalues: list, alpha: float = LEVEL) -> list:
    """Holm-Bonferroni step-down: which of the p-values (None = no test) are rejected at family level alpha."""
    tested = sorted((p, i) for i, p in enumerate(pvalues) if p is not None)
    m, keep, out = len(tested), True, [None] * len(pvalues)
    for k, (p, i) in enumerate(tested):
        keep = keep and p <= alpha / (m - k)
        out[i] = keep
    return out


def judged_with_holm(cells: Cells, claims: list, margin: float = MARGIN) -> tuple:
    """([(claim, Verdict)] of the claims whose runs are present, [Holm: rejected?] for each): every
    judged claim is a test in the family."""
    judged = [(c, j) for c in claims if (j := judge(cells, c, margin)) is not None]
    return judged, holm([j.p_value for _, j in judged])
