"""Tests of the experiment machinery (experiments/): the run store, the claims and verdicts, the studies
and their summaries.  Conventions: test_uavtrack.py's.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import hashlib
import json
import math
import re
import shutil
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pytest
import torch

import checkpoints
import paper_tests
import protocols as pr
import rewards as rw
import run_experiments as rx
import scenarios as sc
import training as trn
import uavtrack as ut
from experiments import (benchmark, budget, calibration, claims, design, merge, provenance, report, pack,
                         protocol_search, reproduce, sensitivity, stability, store, verdict_checks, verdicts)
from experiments import files

from test_uavtrack import HERE, make_env, run_cli  # the shared helpers

torch.set_num_threads(1)


def synthetic_rows(errors: dict, n_episodes=20, seeds=(0, 1, 2)):
    """Rows of results.csv with E_y = E_z = the given value (+ small per-episode spread) per agent."""
    rng = np.random.default_rng(0)
    rows = []
    for agent, e in errors.items():
        trainings = ("-",) if agent in ("PD", "PD-tuned") else ("F", "FM")
        for t in trainings:
            for s in ((0,) if t == "-" else seeds):
                for sc in ("fixed", "square", "blinking"):
                    for i in range(n_episodes):
                        v = e + 0.1 * rng.standard_normal()
                        rows.append({"agent": agent, "training": t, "seed": s, "scenario": sc,
                                     "episode": i, "E_y": v, "E_z": v})
    return rows


def less_claim(a, b):
    return claims.Claim("t", "s", "less", ((a, "F", "fixed", "mean"), (b, "F", "fixed", "mean")))


# =============================================================================
# experiments.store
# =============================================================================

def test_store_merge_refuses_a_test_episode_twice():
    row = {"agent": "C", "training": "F", "seed": "0", "scenario": "fixed", "episode": "3"}
    files.check_unique_episodes([row, {**row, "episode": "4"}], "x")
    with pytest.raises(files.UsageError, match="C/F/0/fixed/3 .* appears twice"):
        files.check_unique_episodes([row, {**row, "E_y": "1"}, row], "results.csv")


# =============================================================================
# experiments.claims
# =============================================================================

def test_claims_verdicts_follow_the_data():
    errors = {a: 20.0 for a in rw.AGENTS}
    errors.update(MLAE=5.0, CE=40.0, PD=60.0, **{"PD-tuned": 20.0})
    cells = verdicts.Cells(synthetic_rows(errors))
    by_text = {c.text: verdicts.judge(cells, c).verdict for c in claims.paper_claims()}
    assert by_text["MLAE-F has the least Y error of the F agents on the fixed target"] == "holds"
    assert by_text["CE-F has the largest upper errors (90th percentile over test episodes) of the F agents on the "
                   "fixed target"] == "holds"
    assert by_text["PD has the most error on the square target (vs every F agent)"] == "holds"
    assert by_text["MLA has the least error of the FM agents on the fixed target"] == "does not hold"
    assert by_text["MLAE-F is not the best F agent on the blinking target"] == "does not hold"
    assert by_text["MLA-FM is not the best FM agent on the blinking target"] == "holds"       # MLAE-FM is better
    assert by_text["CA-F beats C on the fixed target"] == "equivalent"         # equal by construction
    assert by_text["MLAE-F beats the tuned PD on the fixed target"] == "holds"


def test_claims_cite_the_numbers_of_the_papers_tables():
    # every "Table N: ... a / b" pair a claim quotes is a cell of PAPER_TABLES (rounded as quoted)
    cells = {f"{v:.1f}" for pair in claims.PAPER_TABLES.values() for v in pair}
    quoted = re.findall(r"(\d+\.\d) / (\d+\.\d)", " ".join(c.source for c in claims.paper_claims()))
    assert len(quoted) >= 10 and all(a in cells and b in cells for a, b in quoted), quoted
    assert claims.PAPER_TABLES[("MLAE", "F", "fixed")] == (39.536, 51.4315)            # Table 5, as printed
    assert claims.PAPER_TABLES[("PD", "FM", "blinking")] == (63.443, 74.056)           # Table 7, the PD row
    assert len(claims.PAPER_TABLES) == 3 * 9 * 2


def test_claims_counted_once_cited_and_as_the_paper_states_them():
    all_claims = claims.paper_claims()
    texts = [c.text for c in all_claims]
    assert len(texts) == len(set(texts))
    assert sum("CA-F beats C" in t or "CA-F beats classical C-F on the fixed" in t for t in texts) == 1
    assert all(c.source.startswith("—") == c.ours for c in all_claims)      # every paper claim cites its source
    multistage = [c for c in all_claims if c.text.startswith("multistage")]
    assert {c.text.split()[1] for c in multistage if not c.ours} == {"MLA-F", "MLA-FM"}   # Sec. IV.E names MLA only
    by_text = {c.text: c for c in all_claims}
    # Sec. IV.D's "not the best on blinking" names MLAE (the best F agent) and MLA (the best FM agent)
    assert {(c.args[0], c.args[1]) for c in all_claims if c.kind == "not_best"} == {("MLAE", "F"), ("MLA", "FM")}
    # Table 7 has CA-F ahead of MLA-F on blinking (64.7 vs 75.7): stated that way round
    assert "multistage MLA-F beats combined CA-F on the blinking target" not in by_text
    assert by_text["combined CA-F beats multistage MLA-F on the blinking target"].args[0][0] == "CA"
    for sc in ("fixed", "square", "blinking"):                                # Sec. IV.E's pairs for FM too
        assert f"achievement CA-FM beats classical C-FM on the {sc} target" in by_text
    for sc in ("fixed", "square"):
        assert f"multistage MLA-FM beats combined CA-FM on the {sc} target" in by_text
    # Table 7 FM: CA (66.527 + 71.640) / 2 = 69.08 < MLA (61.153 + 77.516) / 2 = 69.33: CA-FM ahead, as for F
    assert "multistage MLA-FM beats combined CA-FM on the blinking target" not in by_text
    ca_fm = by_text["combined CA-FM beats multistage MLA-FM on the blinking target"]
    assert ca_fm.args[0][:2] == ("CA", "FM") and "mean 69.1" in ca_fm.source and "mean 69.3" in ca_fm.source
    fm_square = next(c for c in all_claims if c.kind == "group_less")
    assert "geometric mean" in fm_square.text and len(fm_square.args[0]) == len(fm_square.args[1]) == 8
    worst_ce = next(c for c in all_claims if c.kind == "worst" and c.args[:2] == ("CE", "F"))
    assert worst_ce.stat == 90 and "box maxima" in worst_ce.source           # the paper's evidence: box tops
    assert any(c.args == (("C", "F", "fixed", "mean"), ("CE", "F", "fixed", "mean")) for c in all_claims)
    assert any(c.args[:2] == ("CAE", "FM") and c.kind == "best" and c.args[3] == "mean" for c in all_claims)


# =============================================================================
# experiments.verdicts
# =============================================================================

def tie_rows(rng, n_agents=4, n_seeds=5, n_episodes=16):
    """Agents drawn from one distribution: seed effects and episode noise, the test episodes shared."""
    episode = rng.gamma(4, 1, n_episodes)                         # each test episode's difficulty, all agents
    rows = []
    for a in range(n_agents):
        for s in range(n_seeds):
            e = episode * np.exp(0.2 * rng.standard_normal()) + 0.5 * rng.standard_normal(n_episodes) ** 2
            rows += [{"agent": f"X{a}", "training": "F", "seed": s, "scenario": "fixed", "episode": i,
                      "E_y": v, "E_z": v} for i, v in enumerate(e)]
    return rows


def test_verdicts_equivalent_only_inside_the_margin_and_inconclusive_otherwise():
    cells = verdicts.Cells(synthetic_rows({"CA": 10.0, "C": 10.2, "CE": 10.0}, n_episodes=32, seeds=range(6)))
    v = verdicts.judge(cells, less_claim("C", "CE"))          # 2 % apart, well resolved: a real difference
    assert v.verdict == "does not hold" and v.interval[0] > 0
    assert v.p_value <= 0.05 and v.p_value == v.p_values[1]
    same = verdicts.judge(cells, less_claim("CA", "CE"))                      # same mean, other episode noise
    assert same.verdict == "equivalent" and same.p_value <= 0.05
    rows = synthetic_rows({"CA": 10.0}, n_episodes=32, seeds=range(6))
    twin = verdicts.Cells(rows + [{**r, "agent": "CE"} for r in rows])      # identical cells: ties count half
    v = verdicts.judge(twin, less_claim("CA", "CE"))
    assert abs(v.p - 0.5) < 0.05 and v.verdict == "equivalent" and v.interval[0] <= 0 <= v.interval[1]
    one_seed = synthetic_rows({"CA": 10.0}, n_episodes=32, seeds=(0,))                 # no seed resampling:
    twin = verdicts.Cells(one_seed + [{**r, "agent": "CE"} for r in one_seed])           # every replicate ties
    v = verdicts.judge(twin, less_claim("CA", "CE"))
    assert (v.p, v.interval, v.verdict) == (0.5, (0.0, 0.0), "equivalent")
    assert verdicts.judge(cells, less_claim("CA", "CE"), margin=0.001).verdict == "inconclusive"
    assert verdicts.verdict((-0.05, 0.08)) == "equivalent" and verdicts.verdict((-0.05, 0.12)) == "inconclusive"
    assert verdicts.verdict((-0.02, -0.01)) == "holds" and verdicts.verdict((0.01, 0.5)) == "does not hold"


def test_verdicts_one_level_holds_only_when_the_95_interval_excludes_zero():
    # Replicates of rel placed by hand: 4000, of which 100 (2.5 %) are >= 0 -> holds, 101 -> not.
    for n_ge0, expected in ((100, "holds"), (101, "inconclusive")):
        r = np.concatenate([np.full(4000 - n_ge0, -0.5), np.full(n_ge0, 0.3)])
        lo, hi = verdicts.order_stat(r, 0.025, False), verdicts.order_stat(r, 0.025, True)
        assert verdicts.verdict((lo, hi)) == expected
        assert (2 * np.mean(r >= 0) <= 0.05) == (expected == "holds")            # its p-value, same level


def test_verdicts_resampled_percentiles_equal_a_materialised_resample():
    rng = np.random.default_rng(3)
    rows = [{"agent": "A", "training": "F", "seed": s, "scenario": "fixed", "episode": i,
             "E_y": v, "E_z": v + 1} for s in range(3) for i, v in enumerate(rng.exponential(3, 128))]
    cells = verdicts.Cells(rows, n_boot=200)
    key = ("A", "F", "fixed", "y")
    counts = cells._episode_counts("fixed", 128).T                          # (replicates, episodes)
    for q in (50, 25, 90):
        by_hand = np.array([[np.percentile(np.repeat(cells.data[key][s], counts[b]), q) for s in range(3)]
                            for b in range(200)])
        assert np.array_equal(cells.per_seed(key, q), by_hand)


def test_verdicts_best_of_a_true_tie_errs_at_most_at_the_level():
    # A true four-way tie: "X0 is best" must neither hold nor fail more often than the level allows.
    rng = np.random.default_rng(11)
    agents = tuple(f"X{a}" for a in range(4))
    best = claims.Claim("X0 best", "s", "best", ("X0", "F", "fixed", "mean", agents))
    not_best = claims.Claim("X0 not best", "s", "not_best", ("X0", "F", "fixed", "mean", agents))
    n_rep, wrong, wrong_not = 300, 0, 0
    for i in range(n_rep):
        cells = verdicts.Cells(tie_rows(rng), seed=i, n_boot=400)
        v = verdicts.judge(cells, best)
        wrong += v.verdict in ("holds", "does not hold")
        w = verdicts.judge(cells, not_best)
        wrong_not += w.verdict in ("holds", "does not hold")
        assert (w.verdict, v.verdict) in {("holds", "does not hold"), ("does not hold", "holds")} or \
            w.verdict == v.verdict                                  # "not the best" mirrors "best"
    slack = 2.5 * (0.05 * 0.95 / n_rep) ** 0.5                      # Monte-Carlo slack of the simulation
    assert wrong / n_rep <= 0.05 + slack and wrong_not / n_rep <= 0.05 + slack


def test_verdicts_best_holds_when_x_beats_each_rival_and_fails_when_one_beats_x():
    rows = synthetic_rows({"A": 5.0, "B": 8.0, "C": 9.0}, n_episodes=32, seeds=range(5))
    cells = verdicts.Cells(rows)
    group = ("A", "B", "C")
    claim = lambda x, kind="best": claims.Claim("c", "s", kind, (x, "F", "fixed", "mean", group))
    assert verdicts.judge(cells, claim("A")).verdict == "holds"
    v = verdicts.judge(cells, claim("B"))
    assert v.verdict == "does not hold" and "vs A" in v.versus
    # theta = B against the best of the others (A at 5): (8 - 5) / 5 = +60 %, inside the interval
    assert v.interval[0] < 0.6 < v.interval[1]
    assert verdicts.judge(cells, claim("C", "worst")).verdict == "holds"
    assert verdicts.judge(cells, claim("B", "not_best")).verdict == "holds"


def test_verdicts_holm_rejects_in_step_down_order():
    # m = 4: thresholds 0.0125, 0.0167, 0.025, 0.05 for the sorted p-values
    assert verdicts.holm([0.01, 0.04, 0.015, None, 0.2]) == [True, False, True, None, False]
    assert verdicts.holm([0.02, 0.001]) == [True, True]          # 0.001 <= 0.025, then 0.02 <= 0.05
    assert verdicts.holm([0.03, 0.03]) == [False, False]         # 0.03 > 0.025 stops the procedure


def test_verdicts_spread_is_per_seed_not_pooled():
    # Agent W: each seed's episodes tight (spread 0.2) but the seeds far apart; agent N: every seed spread 2.
    rows = []
    for agent, seed_offsets, width in (("W", (0, 10, 20, 30), 0.2), ("N", (0, 0, 0, 0), 2.0)):
        for s, off in enumerate(seed_offsets):
            for i in range(20):
                v = 5 + off + width * (i / 19 - 0.5) * 2
                rows.append({"agent": agent, "training": "F", "seed": s, "scenario": "fixed", "episode": i,
                             "E_y": v, "E_z": v})
    cells = verdicts.Cells(rows)
    w, n = ("W", "F", "fixed", "y"), ("N", "F", "fixed", "y")
    assert cells.spread(w) < 0.25 < 1.5 < cells.spread(n)               # per seed: W is the narrow one
    assert cells.between_seed_spread(w) > 10 > cells.between_seed_spread(n) == 0
    pooled_iqr = lambda k: np.subtract(*np.percentile(cells.data[k], [75, 25]))
    assert pooled_iqr(w) > pooled_iqr(n)                               # pooling would say the opposite
    claim = claims.Claim("W narrower", "s", "narrower", ([w], [n]))
    assert verdicts.judge(cells, claim).verdict == "holds"


def per_seed_rows(values: dict, n_episodes: int = 4) -> list:
    """Rows whose every test episode of a seed has the seed's value: {agent: [value of seed 0, 1, ...]}."""
    return [{"agent": agent, "training": "F", "seed": s, "scenario": "fixed", "episode": i, "E_y": v, "E_z": v}
            for agent, vs in values.items() for s, v in enumerate(vs) for i in range(n_episodes)]


def test_verdicts_paired_seeds_resample_the_same_seeds_for_every_agent():
    # B is A doubled seed by seed: paired, every replicate has rel(A, B) = (A - 2A) / A = -1 exactly;
    # unpaired, the medians of two seeds drawn with replacement are 1, 2, 3 (A) and 2, 4, 6 (B) with
    # probabilities 1/4, 1/2, 1/4, and rel >= 0 iff A >= B: P = 1/2 * 1/4 + 1/4 * 1/4 = 3/16.
    rows = per_seed_rows({"A": [1.0, 3.0], "B": [2.0, 6.0]})
    claim = less_claim("A", "B")
    paired = verdicts.judge(verdicts.Cells(rows, paired=True), claim)
    assert paired.interval == (-1.0, -1.0) and paired.verdict == "holds"
    unpaired = verdicts.Cells(rows, paired=False)
    r = verdicts.rel(unpaired.boot(("A", "F", "fixed", "mean")), unpaired.boot(("B", "F", "fixed", "mean")))
    assert abs(np.mean(r >= 0) - 3 / 16) < 0.03 and verdicts.judge(unpaired, claim).verdict == "inconclusive"
    # An agent lacking a seed draws on its own: its comparisons are unpaired
    cells = verdicts.Cells(per_seed_rows({"A": [1.0, 3.0, 2.0], "B": [2.0, 6.0, 4.0], "C": [1.0, 3.0]}))
    pick = lambda a, k: cells._seed_pick((a, "F", "fixed", "mean"), k)
    assert pick("A", 3) is pick("B", 3) and cells.seed_groups() == {("A", "F"): (0, 1, 2), ("B", "F"): (0, 1, 2),
                                                                    ("C", "F"): (0, 1)}
    assert np.array_equal(cells.boot(("B", "F", "fixed", "y")), 2 * cells.boot(("A", "F", "fixed", "y")))
    assert "2 different sets of training seeds" in verdict_checks.same_seeds(cells)      # what tables.md says of it


def test_verdicts_group_less_compares_per_agent_ratios():
    # F cells 2 and 10 cm, FM cells 4 and 10: per-agent FM/F ratios 2 and 1, geometric mean sqrt 2, so
    # rel(F, FM) = 1 - sqrt 2 = -0.414; a mean of cm (6 vs 7) would give -1/6 and let the 10 cm agent dominate.
    rows = [{**r, "training": t} for t, vals in (("F", {"A": [2.0] * 3, "B": [10.0] * 3}),
                                                 ("FM", {"A": [4.0] * 3, "B": [10.0] * 3})) for r in per_seed_rows(vals)]
    cells = verdicts.Cells(rows)
    claim = claims.Claim("F < FM", "s", "group_less", ([("A", "F", "fixed", "mean"), ("B", "F", "fixed", "mean")],
                                                       [("A", "FM", "fixed", "mean"), ("B", "FM", "fixed", "mean")]))
    v = verdicts.judge(cells, claim)
    assert np.allclose(v.interval, 1 - np.sqrt(2)) and v.verdict == "holds"
    assert "geometric mean 1.41 (1.00-2.00 across the 2)" in v.numbers
    with pytest.raises(ValueError, match="2 against 1"):
        verdicts.judge(cells, claims.Claim("x", "s", "group_less", (claim.args[0], claim.args[1][:1])))


# =============================================================================
# experiments.stability
# =============================================================================

def quantile_grid(n_seeds, means=(10.0, 12.0), seed_sd=2.0, episode_sd=0.3, n_episodes=32):
    """Agents A and B whose seeds and test episodes sit at normal quantiles: every grid size has the
    same centre and spread, so a projection made on a few seeds can be checked on more."""
    z = lambda n: np.array([NormalDist().inv_cdf((k + 0.5) / n) for k in range(n)])
    rows = []
    for i, (agent, mean) in enumerate(zip("ABCDEF", means)):
        order = 1 if i % 2 == 0 else -1
        for s, zs in enumerate(z(n_seeds)[::order]):
            values = mean + seed_sd * zs + episode_sd * z(n_episodes)[::order]
            rows += [{"agent": agent, "training": "F", "seed": s, "scenario": "fixed", "episode": i,
                      "E_y": v, "E_z": v} for i, v in enumerate(values)]
    return rows


def test_stability_projection_splits_the_noises_and_predicts_a_larger_grid():
    claim = claims.Claim("A beats B", "s", "less", (("A", "F", "fixed", "mean"), ("B", "F", "fixed", "mean")))
    key = ("A", "F", "fixed", "y")
    views = stability.noise_views(quantile_grid(4))
    assert np.ptp(views["seeds"].boot(key)) > 5 * np.ptp(views["episodes"].boot(key)) > 0
    assert np.ptp(stability.noise_views(quantile_grid(4, seed_sd=0))["seeds"].boot(key)) == 0
    assert verdicts.judge(views["both"], claim).verdict == "inconclusive"     # 20 % apart, 4 seeds of sd 2 cm
    p = [stability.decide_probability(views, claim, 4, n) for n in (4, 8, 40, 400)]
    assert p[0] < 0.05 and p[0] < p[1] < p[2] < p[3]            # today: undecided; more seeds: more likely
    assert p[3] > 0.8 and verdicts.judge(verdicts.Cells(quantile_grid(40)), claim).verdict == "holds"
    # Test-episode noise alone in the way: seeds do not help, more test episodes do.
    noisy = stability.noise_views(quantile_grid(4, means=(50.0, 60.0), seed_sd=0.0, episode_sd=40.0))
    assert stability.decide_probability(noisy, claim, 4, 400) < 0.05
    assert stability.decide_probability(noisy, claim, 4, 4, episode_factor=16) > 0.3
    # The report's table projects to 40 seeds while there are fewer, and to twice and four times today's.
    header = lambda n: verdict_checks.projection_table(views, n, 32, [claim]).splitlines()[4]
    assert [int(w) for w in re.findall(r"P\(decided\), (\d+) seeds", header(34))] == [40, 68, 136]
    assert [int(w) for w in re.findall(r"P\(decided\), (\d+) seeds", header(4))] == [20, 40]
    assert [int(w) for w in re.findall(r"P\(decided\), (\d+) seeds", header(50))] == [100, 200]
    with pytest.raises(ValueError):
        verdicts.Cells([], resample=("runs",))


def test_stability_fresh_seeds_count_reversals_and_confirmations():
    # A beats B on seeds 0-3, B beats A on seeds 4-7 (a reversal on fresh seeds); C = D throughout.
    rows = []
    for s in range(8):
        for agent, e in (("A", 5.0 if s < 4 else 9.0), ("B", 7.0), ("C", 6.0), ("D", 6.0)):
            rows += [{"agent": agent, "training": "F", "seed": s, "scenario": "fixed", "episode": i,
                      "E_y": e + 0.01 * i, "E_z": e + 0.01 * i} for i in range(16)]
    cs = [less_claim("A", "B"), claims.Claim("C<D", "s", "less", (("C", "F", "fixed", "mean"), ("D", "F", "fixed", "mean")))]
    got = stability.fresh_seeds(rows, cs, set(range(4)))
    assert got["claims"]["t"]["first"] == "holds" and got["claims"]["t"]["second"] == "does not hold"
    assert got["reversals"] == ["t"] and got["decided_first"] == 2 and got["confirmed"] == 1     # C = D confirmed
    assert got["seeds"] == (4, 4)
    same = stability.seed_bootstrap(verdicts.Cells(rows), cs, n_resamples=10)
    assert same["C<D"] == 1.0                                     # identical agents: equivalent in every resample
    table = verdict_checks.fresh_seeds_table(got)
    assert "Confirmation rate: of the 2 verdicts the first seeds decide, the fresh seeds confirm 1 (50 %)" in table
    assert "Reversals between holds and does not hold: 1, where at most 0.00 would be expected" in table
    assert stability.expected_null_reversals(54) == pytest.approx(54 * 2 * 0.025 ** 2)       # 0.0675
    # Another grid's seeds 4-7 as the independent check of a grid of seeds 0-3 (its seeds 0-3 left out)
    low, high = stability.split_by_seed(rows, set(range(4)))
    check = stability.independent_check(low, rows, cs, verdicts.Cells(low))
    assert check["seeds"] == [4, 5, 6, 7] and check["reversals"] == ["t"]
    assert (check["decided"], check["confirmed"]) == (2, 1) and check["n_test"] == 0      # no baselines in these rows
    with pytest.raises(ValueError, match="no training seeds that this grid lacks"):
        stability.independent_check(rows, low, cs, verdicts.Cells(rows))


def test_stability_seed_correlations_are_spearmans_with_a_seed_bootstrap_interval():
    # x = 1..5, y = 2 1 4 3 5: rank differences -1 1 -1 1 0, rho = 1 - 6 * 4 / (5 * 24) = 0.8
    cells = verdicts.Cells(per_seed_rows({"X": [1.0, 2, 3, 4, 5], "Y": [2.0, 1, 4, 3, 5], "Z": [10.0, 20, 30, 40, 50]}))
    key = lambda a: (a, "F", "fixed", "mean")
    got = stability.seed_correlations(cells, [(key("X"), key("Y")), (key("X"), key("Z"))], n_boot=400)
    r, lo, hi, _ = got[(key("X"), key("Y"))]
    assert r == pytest.approx(0.8) and lo < 0.8 < hi
    assert got[(key("X"), key("Z"))][:3] == (1.0, 1.0, 1.0)     # monotone: 1 in every resample (ties share ranks)
    assert stability.mean_correlation(got, list(got))[0] == pytest.approx(0.9)
    assert stability.spearman(np.array([3.0, 1, 2]), np.array([30.0, 10, 20])) == pytest.approx(1.0)


# =============================================================================
# experiments.report
# =============================================================================

def test_report_error_reduction_rate_and_cell_medians():
    # best RL agent at ~4 cm against a PD at ~10 cm: the paper's error reduction rate is 60 %
    md, cells = report.tables_markdown(synthetic_rows({"MLAE": 4.0, "PD": 10.0, "PD-tuned": 3.0}),
                                       ["MLAE"], ["F", "FM"], 3, 20, "cmd", 60.0)
    assert abs(cells.point(("MLAE", "F", "fixed", "y")) - 4.0) < 0.1
    lo, hi = cells.interval(("MLAE", "F", "fixed", "y"))
    assert lo < 4.0 < hi and hi - lo < 0.3
    assert "| Error reduction rate (best RL vs PD) | 60 % | 60 % | 60 % | 60 % |" in md


def test_report_lists_only_the_verdicts_that_pass_every_check():
    # CA beats C on seeds 0-2 and on the fresh seeds 3-5; CAE beats C only on 0-2 (fresh: C wins)
    first = synthetic_rows({"C": 10.0, "CA": 4.0, "CAE": 4.0, "PD": 6.0, "PD-tuned": 3.0}, 12, seeds=(0, 1, 2))
    fresh = synthetic_rows({"C": 8.0, "CA": 3.0, "CAE": 12.0}, 12, seeds=(3, 4, 5))
    md, _ = report.tables_markdown(first + fresh, ["C", "CA", "CAE"], ["F", "FM"], 6, 12, "cmd", None,
                                   fresh_from=3, mc_seeds=1)
    robust = md.split("### Verdicts that pass every check")[1].split("###")[0]
    assert "| CA-F beats C on the fixed target | holds |" in robust
    assert "CAE-F beats C on the fixed target" not in robust          # the fresh seeds reverse it
    assert "CAE-F beats C on the fixed target | inconclusive | holds | does not hold **(reversed)**" in md


def test_report_no_verdict_contradicts_its_printed_interval():
    errors = {a: 10.0 + i for i, a in enumerate(rw.AGENTS)}
    errors.update(PD=14.0, **{"PD-tuned": 10.5})
    md = report.claims_table(verdicts.Cells(synthetic_rows(errors, n_episodes=24, seeds=range(4))), 4)
    table = md.split("\n\n")[1].splitlines()[2:]
    seen = set()
    for line in table:
        cols = [c.strip() for c in line.strip("|").split("|")]
        lo, hi = (float(x.replace("%", "")) for x in cols[3].split(","))
        v = cols[4]
        seen.add(v)
        assert {"holds": hi < 0, "does not hold": lo > 0, "equivalent": -10 < lo and hi < 10,
                "inconclusive": lo <= 0 <= hi and not (-10 < lo and hi < 10)}[v], line
        assert (float(cols[5]) <= 0.05) == (v != "inconclusive"), line             # its p-value, same level
    assert {"holds", "does not hold"} <= seen
    assert report.pct(-0.004) == "-0.4 %" and report.pct(0.0996) == "+9.96 %" and report.pct(0.25) == "+25 %"


def test_report_margin_table_counts_the_verdicts_at_each_margin_and_at_the_sensing_cm():
    # Paired seeds: A = 1.0, 1.1 cm and B = 1.1, 1.0 give rel -0.1 (1/4), 0 (1/2), +0.1 (1/4): the interval
    # is [-10 %, +10 %], equivalent only at a margin above 10 %; the sensing margin's 0.5 cm over the better cell
    # (1.05 cm) is +-48 %: equivalent.
    cells = verdicts.Cells(per_seed_rows({"A": [1.0, 1.1], "B": [1.1, 1.0]}))
    claim = less_claim("A", "B")
    assert verdicts.judge(cells, claim).interval == pytest.approx((-0.1 / 1.0, 0.1 / 1.0), abs=1e-9)
    assert verdict_checks.better_cell(cells, claim) == pytest.approx(1.05)
    table = verdict_checks.margin_table(cells, [claim])
    assert "| ±5 % | 0 | 0 | 0 | 1 |" in table and "| ±10 % (the rule) | 0 | 0 | 0 | 1 |" in table
    assert "| ±15 % | 0 | 0 | 1 | 0 |" in table and "| ±0.5 cm (sensing) | 0 | 0 | 1 | 0 |" in table
    worst = claims.Claim("w", "s", "worst", ("A", "F", "fixed", "mean", ("A", "B")))
    assert verdict_checks.better_cell(verdicts.Cells(per_seed_rows({"A": [9.0], "B": [3.0], "C": [5.0]})),
                              claims.Claim("w", "s", "worst", ("A", "F", "fixed", "mean", ("A", "B", "C")))) == 5.0
    assert verdict_checks.better_cell(cells, worst) == pytest.approx(1.05)


def test_report_cli_reports_a_subset_of_trainings_and_seeds(tmp_path, capsys):
    path = tmp_path / "results.csv"
    rows = synthetic_rows({"MLAE": 4.0, "C": 10.0, "PD": 8.0, "PD-tuned": 3.0}, seeds=range(4))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    report.main([str(path), "--training", "F", "--seed", "0", "2"])
    out = capsys.readouterr().out
    assert "2 seed(s) per agent" in out and "| F E_y | F E_z |" in out and "FM E_y" not in out
    assert "| MLAE-F beats the tuned PD on the fixed target *(ours)* |" in out
    with pytest.raises(SystemExit):
        report.main([str(path), "--seed", "7"])                    # nothing left to report
    with pytest.raises(SystemExit):
        report.main([str(path), "--pooled"])                       # --pooled needs two files
    with pytest.raises(SystemExit):
        report.main([str(path), str(path), "--seed", "0"])         # a subset is of one file
    with pytest.raises(SystemExit):
        report.main([str(path), "--fresh-from", "4"])              # seeds 0-3: nothing from 4 on


def test_fresh_from_sets_which_seeds_check_the_others():
    assert report.first_seeds_of(range(14, 34), None) is None                  # the default: the lower half
    assert report.first_seeds_of(range(34), 14) == set(range(14))
    for bad in (0, 34, 99):
        with pytest.raises(ValueError, match="splits nothing"):
            report.first_seeds_of(range(34), bad)
    rows = synthetic_rows({"MLAE": 4.0, "C": 10.0, "PD": 8.0, "PD-tuned": 3.0}, seeds=range(6))
    agents, trainings, n = report.labels_present(sorted({f"{r['agent']}-{r['training']}-s{r['seed']}"
                                                         for r in rows if r["training"] != "-"}))
    md = lambda **kw: report.tables_markdown(rows, agents, trainings, n, 4, "c", None, mc_seeds=1, **kw)[0]
    assert "The verdicts of the first 3 training seeds alone and of the other 3" in md()
    assert "The verdicts of the first 2 training seeds alone and of the other 4" in md(fresh_from=2)


def test_report_versions_table_flags_a_real_change_only():
    before = synthetic_rows({"MLAE": 4.0, "C": 10.0})
    same = report.versions_table(before, synthetic_rows({"MLAE": 4.0, "C": 10.0}))
    assert "\n0 of 12 cells outside" in same
    better = report.versions_table(before, synthetic_rows({"MLAE": 3.0, "C": 10.0}))
    assert "| MLAE-F | fixed | 4.0" in better and "| 1.00 |" in better
    assert "\n6 of 12 cells outside" in better                 # the six MLAE cells moved, the six C cells did not


def test_report_pooled_rows_renumber_the_second_grid_and_keep_one_baseline():
    a, b = synthetic_rows({"MLAE": 4.0, "PD": 10.0}), synthetic_rows({"MLAE": 5.0, "PD": 10.0})
    pooled = report.pooled_rows(a, b)
    assert {int(r["seed"]) for r in pooled if r["agent"] == "MLAE"} == {0, 1, 2, 3, 4, 5}
    assert sum(r["agent"] == "PD" for r in pooled) == sum(r["agent"] == "PD" for r in a)
    assert abs(verdicts.Cells(pooled).point(("MLAE", "F", "fixed", "y")) - 4.5) < 0.6     # between the two grids


# =============================================================================
# experiments.sensitivity
# =============================================================================

def test_sensitivity_arm_replaces_only_the_cells_it_trained():
    base = synthetic_rows({"C": 10.0, "CA": 4.0, "PD": 6.0}, n_episodes=4)
    arm = [r for r in synthetic_rows({"CA": 9.0}, n_episodes=4) if r["training"] == "F"]
    mixed = sensitivity.with_cells_of(base, arm)
    cells = verdicts.Cells(mixed)
    assert abs(cells.point(("CA", "F", "fixed", "y")) - 9.0) < 0.3          # the arm's CA-F
    assert abs(cells.point(("CA", "FM", "fixed", "y")) - 4.0) < 0.3         # the baseline's CA-FM
    assert abs(cells.point(("C", "F", "fixed", "y")) - 10.0) < 0.3 and len(mixed) == len(base)
    claim_of = {c.text: c for c in claims.paper_claims()}
    assert sensitivity.claim_cells(claim_of["CA-F beats PD on the fixed target"]) == {("CA", "F"), ("PD", "F")}
    assert len(sensitivity.claim_cells(claim_of["MLA has the least error of the FM agents on the fixed target"])) == 8
    gains = sensitivity.pd_gains(2.0, 0.5)                                  # Kp = omega^2, Kd = 2 zeta omega
    assert gains.kp[1:] == (4.0, 4.0) and gains.kd[1:] == (2.0, 2.0) and sensitivity.pd_gains(*sensitivity.GUESS) == ut.PDGains()


def test_sensitivity_exit_price_factor_scales_only_the_exit_and_its_default_keeps_old_runs_reusable():
    # x100 penalties with the exit price held at the baseline's ratio to success: factor 1/100
    rc = dataclasses.replace(rw.RewardConfig(), w_p=100.0, w0_v=50.0, w0_a=25.0, exit_price_factor=0.01)
    env = make_env([0, 0.95, 1.0], agent="CA", reward_cfg=rc)
    env.reset(seed=0)
    for _ in range(20):
        s, r, terminated, truncated, info = env.step(np.array([[1.0, 0.0]]))
        if terminated[0]:
            break
    assert info["area_exceeded"][0]
    # worst step reward -(100 + 50 + 25) = -175, for ever at gamma 0.99: -17 500, times 0.01 (factor), times 0.01 (scale)
    np.testing.assert_allclose(r[0], -175 / 0.01 * 0.01 * 0.01, rtol=1e-6)
    # a run stored before the field existed (its settings lack it) is reusable by today's default job,
    # and refused, naming the field, by a job that sets it (store.normalise_settings fills the default)
    today = rx.run_settings(rx.parse_args(["--agent", "CA"]), trn.TrainConfig())
    old = copy.deepcopy(today)
    del old["reward_cfg"]["exit_price_factor"]
    old["reward_cfg"]["stage_fractions"] = old["train_cfg"].pop("stage_fractions")   # and the older layout
    store.refuse_reuse(Path("run"), store.RESULTS_VERSION, old, today, "fix")
    held = rx.run_settings(rx.parse_args(["--agent", "CA", "--penalty-scale", "100", "--exit-price-factor", "0.01"]),
                           trn.TrainConfig())
    assert held["reward_cfg"]["exit_price_factor"] == 0.01
    with pytest.raises(files.UsageError, match=r"reward_cfg.exit_price_factor: 1.0 -> 0.01"):
        store.refuse_reuse(Path("run"), store.RESULTS_VERSION, old, held, "fix")


# =============================================================================
# experiments.design
# =============================================================================

def design_arm(folder: Path, effects: dict, seeds=range(5)):
    """A results.csv of F runs with E = effects[agent] (small episode noise) for every agent given."""
    rows = [{**r, "E_y_meas": 0, "E_z_meas": 0, "exited": 0}
            for r in synthetic_rows(effects, n_episodes=16, seeds=seeds) if r["training"] != "FM"]
    folder.mkdir(parents=True)
    with open(folder / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_design_effects_and_difference_in_differences(tmp_path):
    ach, cls = rw.FAMILIES["achievement"], rw.FAMILIES["classical"]
    # baseline: achievement 4 cm, classical 8 cm (effect 4 / 8 - 1 = -50 %); x100: achievement 10, classical 5
    # (+100 %); scale 1: achievement 2.5 (against the x100 classical runs, 5: -50 %).
    design_arm(tmp_path / "baseline", {**{a: 4.0 for a in ach}, **{a: 8.0 for a in cls}, "PD": 9.0})
    design_arm(tmp_path / "weights_x100", {**{a: 10.0 for a in ach}, **{a: 5.0 for a in cls}, "PD": 9.0})
    rows, present = design.design_rows(tmp_path)
    assert present == [(0.01, 1), (0.01, 100)]                          # the scale-1 cell is missing
    design_arm(tmp_path / "scale_1", {a: 2.5 for a in ach})
    rows, present = design.design_rows(tmp_path)
    assert present == list(design.DESIGN)
    assert sum(r["agent"].endswith("@weights_x100") and r["agent"].startswith("C@") for r in rows) == 5 * 3 * 16
    e = design.design_effects(rows, present)
    got = lambda cell: e["cells"][(cell, "fixed")]
    assert abs(got((0.01, 1))["d"] + 0.5) < 0.02 and got((0.01, 1))["verdict"] == "holds"
    assert abs(got((0.01, 100))["d"] - 1.0) < 0.05 and got((0.01, 100))["verdict"] == "does not hold"
    assert abs(got((1, 1))["d"] + 0.5) < 0.02
    # ratio x1 -> x100 at scale 0.01: (1 + 1.0) / (1 - 0.5) - 1 = +300 %; x100 -> x1 (classical fixed): 2.5 / 10 - 1
    did = {n: v for (n, sc), v in e["did"].items() if sc == "fixed"}
    assert abs(did["penalty x1 -> x100 at scale 0.01 (bonus/penalty ratio / 100)"]["d"] - 3.0) < 0.2
    assert abs(did["(0.01, x100) -> (1, x1): bonus/penalty ratio x 100, the classical runs the same"]["d"] + 0.75) < 0.02
    own = e["own_scale"]["fixed"]                # achievement best at scale 1 (2.5), classical at product 1 (5)
    assert own["achievement_cell"] == (1, 1) and own["classical_cell"] == (1, 1) and abs(own["d"] + 0.5) < 0.02
    # the scale's own effect at penalty x1: achievement 4 -> 2.5 (-37.5 %), classical 8 -> 5 (-37.5 %), every agent alike
    assert abs(e["scale"][("achievement family", "fixed")]["d"] + 0.375) < 0.02
    assert abs(e["scale"][("C", "fixed")]["d"] + 0.375) < 0.03 and e["scale"][("C", "fixed")]["verdict"] == "holds"
    assert {n for n, sc in e["scale"] if sc == "fixed"} == {"achievement family", "classical family", *ach, *cls}
    md = "\n".join(design.render_design(e, present))
    assert "fixed: (0.01, ×1) achievement beats classical; (0.01, ×100) classical beats achievement" in md
    assert "exit price held" not in md                                      # the variant's arm is missing
    # the exit-price variant of (0.01, x100): achievement 4 against the x100 classical runs (5): -20 %,
    # against that cell's +100 %: (1 - 0.2) / (1 + 1.0) - 1 = -60 %
    design_arm(tmp_path / "exit_price_held", {a: 4.0 for a in ach})
    e = design.design_effects(*design.design_rows(tmp_path))
    assert abs(e["variants"][("0.01, ×100, exit price held", "fixed")]["d"] + 0.2) < 0.02
    assert abs(e["did"][("(0.01, x100) -> 0.01, ×100, exit price held", "fixed")]["d"] + 0.6) < 0.02
    md = "\n".join(design.render_design(e, present))
    assert "| 0.01, ×100, exit price held | exit_price_held / weights_x100 |" in md
    assert "(0.01, ×100, exit price held) achievement beats classical" in md
    assert "scale 0.01 -> 1 at penalty ×1: classical better (-38 %), achievement better (-38 %)" in md


# =============================================================================
# experiments.budget
# =============================================================================

def test_budget_rule_picks_the_first_budget_within_5_percent_of_the_longest():
    best = {20_000: 10.0, 25_000: 6.0, 30_000: 5.1, 40_000: 5.0, 50_000: 4.95, 60_000: 4.9}
    rows = [{"run": f"CA-F-s{s}", "step": step, "val_E_cm": e + 0.01 * s} for s in range(3)
            for step, e in best.items()]
    rows += [{"run": "CA-F-s0", "step": 27_500, "val_E_cm": 50.0}]           # a bad evaluation: selection ignores it
    md, chosen = budget.summary(rows, "cmd")
    assert chosen == 30_000, md                                             # 5.1 -> 4.9 is 4 %; 6.0 -> 4.9 is 18 %
    still_learning = [{**r, "val_E_cm": r["val_E_cm"] * (0.5 if r["step"] == 60_000 else 1)} for r in rows]
    assert budget.summary(still_learning, "cmd")[1] is None                 # the longest budget has not converged


# =============================================================================
# experiments.provenance
# =============================================================================

def test_provenance_committed_summaries_match_their_committed_inputs():
    # end to end: each run's rows -> results.csv (unmerged_rows; a packed grid's: the next test) -> tables.md
    # (the hash it records); a fidelity rung's rows -> the study's summary.md
    root = HERE / "results"
    must = [root / "sensitivity" / "summary.md", root / "budget" / "summary.md", root / "calibration" / "summary.md",
            root / "paper20" / "tables.md", root / "paper" / "tables.md",
            root / "fidelity" / "arms" / "latency_100ms" / "tables.md", root / "fidelity" / "summary.md",
            root / "realparts" / "engine_summary.md", root / "realparts" / "detector_summary.md",
            root / "realparts" / "summary.md"]
    for summary in must:
        assert provenance.recorded_inputs(summary.read_text()), f"{summary} records no inputs"
    for summary in sorted({*must, *root.rglob("tables.md")}):
        stale = provenance.stale_inputs(summary)
        assert not stale, f"{summary} no longer matches its inputs ({'; '.join(stale)}): regenerate it"
    merged = {p.parent: provenance.unmerged_rows(p.parent) for p in root.rglob("results.csv")}
    assert not {d: why for d, why in merged.items() if why}, "a results.csv is not the merge of its runs: merge again"
    assert sum(why == [] for why in merged.values()) >= 5       # the grids kept per run (paper20, the retrained arms)
    assert {d for d, why in merged.items() if why is None and not pack.is_packed(d)} == {root / "bf16",
                                                                                         root / "sensitivity" / "pd_gains"}


def test_provenance_unmerged_rows_name_the_run_whose_rows_changed(tmp_path):
    header, row = "agent,E_y", ["C,1.0", "C,2.0", "PD,3.0"]
    for run, lines in (("C-F-s0", row[:2]), ("baselines", row[2:])):
        (tmp_path / "runs" / run).mkdir(parents=True)
        (tmp_path / "runs" / run / "episodes.csv").write_text("\r\n".join([header, *lines]) + "\r\n")
    (tmp_path / "results.csv").write_text("\r\n".join([header, row[2], row[1], row[0]]) + "\r\n")
    assert provenance.unmerged_rows(tmp_path) == []                               # any order
    (tmp_path / "runs" / "C-F-s0" / "episodes.csv").write_text("\r\n".join([header, "C,1.5", row[1]]) + "\r\n")
    assert provenance.unmerged_rows(tmp_path) == ["runs/C-F-s0/episodes.csv: 1 of its 2 rows not in results.csv",
                                                  "results.csv: 1 rows from no run"]
    (tmp_path / "results.csv").write_text("\r\n".join([header, row[2], row[1], "C,1.5", row[1]]) + "\r\n")
    assert provenance.unmerged_rows(tmp_path) == ["results.csv: 1 rows from no run"]     # a row merged twice
    assert provenance.unmerged_rows(tmp_path / "runs") is None


def test_provenance_line_names_each_input_and_notices_a_change(tmp_path):
    (tmp_path / "a.csv").write_text("x\n1\n")
    (tmp_path / "out").mkdir()
    line = provenance.inputs_line([tmp_path / "a.csv"], tmp_path / "out")
    # sha256 of b"x\n1\n", worked out with hashlib here
    assert f"`../a.csv` {hashlib.sha256(b'x' + bytes([10]) + b'1' + bytes([10])).hexdigest()}" in line
    (tmp_path / "out" / "summary.md").write_text("# s\n\n" + line + "\n")
    assert provenance.stale_inputs(tmp_path / "out" / "summary.md") == []
    (tmp_path / "a.csv").write_text("x\n2\n")
    assert provenance.stale_inputs(tmp_path / "out" / "summary.md") == ["../a.csv: changed"]
    assert provenance.stale_inputs(tmp_path / "a.csv") is None


# =============================================================================
# experiments.pack
# =============================================================================

def _grid(folder: Path, runs: dict, source: Path | None = None) -> None:
    """A finished grid by hand: runs/<run>/ with episodes.csv, meta.json, curve.csv, actor.pt (a borrowed
    one also under `source`), and results.csv / curves.csv as experiments.merge.write_outputs merges them."""
    base = folder / "runs" / "baselines"
    base.mkdir(parents=True)
    files.write_csv(base / "episodes.csv", [dict(zip(files.RESULT_FIELDS, ["PD", "-", 0, "fixed", 0, 9.5, 9, 9, 9, 0]))],
                    files.RESULT_FIELDS)
    files.write_json(base / "meta.json", {"results_version": 3})
    (base / "tuned_pd.json").write_text('{"kp": [1.0, 2.0, 2.0]}')      # not as write_json writes: it stays
    for name, (e_y, borrowed) in runs.items():
        run = folder / "runs" / name
        run.mkdir()
        agent, training, seed = checkpoints.parse_run_name(name)
        files.write_csv(run / "episodes.csv", [dict(zip(files.RESULT_FIELDS, [agent, training, seed, "fixed", i, e, 1.5,
                                                                              e, 1.5, 0])) for i, e in enumerate(e_y)],
                        files.RESULT_FIELDS)
        files.write_csv(run / "curve.csv", [{"step": 2500 * (i + 1), "phase": "F", "stage": 1, "E": e} for i, e in
                                            enumerate(e_y)], ["step", "phase", "stage", "E"])
        files.write_json(run / "meta.json", {"run": name, "settings": {"lr": 0.001}, "best_step": 2500})
        (run / "actor.pt").write_bytes(f"weights of {name}".encode())
        if borrowed:
            (source / "runs" / name).mkdir(parents=True)
            (source / "runs" / name / "actor.pt").write_bytes(f"weights of {name}".encode())
    names = list(runs)
    files.write_csv(folder / "results.csv", merge.merged_rows(folder, names), files.RESULT_FIELDS)
    files.write_csv(folder / "curves.csv", merge.merged_curves(folder, names), ["run", "step", "phase", "stage", "E"])


def _files(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_pack_grid_keeps_one_file_per_grid_and_unpacks_byte_for_byte(tmp_path):
    grid, src = tmp_path / "grid", tmp_path / "src"
    _grid(grid, {"MLAE-F-s1": ([3.25, 4.0], True), "C-F-s0": ([1.0, 2.0], False)}, src)   # results.csv: not in name order
    before = _files(grid)
    assert pack.pack_grid(grid, actors_from=src) == 9      # 2 + 4 + 3 files: tuned_pd.json and the owned actor stay
    assert sorted(_files(grid)) == ["curves.csv", "results.csv", "runs.json", "runs/C-F-s0/actor.pt",
                                    "runs/baselines/tuned_pd.json"]
    index = json.loads((grid / "runs.json").read_text())["runs"]
    assert index["MLAE-F-s1"]["episodes.csv"] == [1, 3] and index["C-F-s0"]["episodes.csv"] == [3, 5]
    assert index["MLAE-F-s1"]["actor.pt"] == {"from": "../src/runs/MLAE-F-s1/actor.pt", "sha256":
                                              hashlib.sha256(b"weights of MLAE-F-s1").hexdigest()}
    assert pack.problems(grid) == []
    rows = pack.run_rows(grid)
    assert [r["E_y"] for r in rows["MLAE-F-s1"]] == ["3.25", "4.0"] and list(rows) == ["C-F-s0", "MLAE-F-s1", "baselines"]
    assert pack.run_metas(grid)["C-F-s0"]["best_step"] == 2500
    with pytest.raises(files.UsageError, match="is packed"):
        pack.refuse_packed(grid, "--out ")
    pack.unpack_grid(grid)
    assert _files(grid) == before                          # every file back, the borrowed actor copied from src
    # what problems catches: a row given to another run, a changed borrowed actor
    pack.pack_grid(grid, actors_from=src)
    text = (grid / "results.csv").read_text()
    (grid / "results.csv").write_text(text.replace("MLAE,F,1,fixed,1", "MLAE,F,2,fixed,1"))
    (src / "runs" / "MLAE-F-s1" / "actor.pt").write_bytes(b"retrained")
    assert pack.problems(grid) == ["MLAE-F-s1: its rows in results.csv are [('MLAE', 'F', '1'), ('MLAE', 'F', '2')]",
                                   "MLAE-F-s1: its actor ../src/runs/MLAE-F-s1/actor.pt is missing or changed"]


def test_pack_committed_packed_grids_are_whole_and_their_runs_merge_to_their_results_byte_for_byte(tmp_path):
    # a packed grid's tables regenerate from it: its runs unpacked and merged again by run_experiments'
    # merge give its results.csv and curves.csv byte for byte (and tables.md records results.csv's hash)
    root = HERE / "results"
    packed = sorted(p.parent for p in root.rglob(pack.INDEX))
    assert {root / "paper", root / "paper_128ep", root / "sensitivity" / "baseline"} <= set(packed)
    for grid in packed:
        assert pack.problems(grid) == [], grid
        index = json.loads((grid / pack.INDEX).read_text())
        dest = tmp_path / grid.relative_to(root)
        pack.unpack_runs(grid, index, dest, actors=False)
        runs = sorted((n for n in index["runs"] if n != "baselines"), key=lambda n: index["runs"][n]["episodes.csv"])
        files.write_csv(dest / "results.csv", merge.merged_rows(dest, runs), files.RESULT_FIELDS)
        files.write_csv(dest / "curves.csv", merge.merged_curves(dest, runs), ["run", *merge.CURVE_FIELDS])
        for f in ("results.csv", "curves.csv"):
            assert (dest / f).read_bytes() == (grid / f).read_bytes(), f"{grid / f} is not the merge of its runs"


def test_pack_grid_refuses_a_grid_whose_runs_are_not_merged_and_removes_nothing(tmp_path):
    grid = tmp_path / "grid"
    _grid(grid, {"C-F-s0": ([1.0, 2.0], False)})
    files.write_csv(grid / "runs" / "C-F-s0" / "episodes.csv", [dict(zip(files.RESULT_FIELDS, ["C", "F", 0, "fixed", 0,
                                                                                         7, 1.5, 7, 1.5, 0]))],
                    files.RESULT_FIELDS)                    # edited after the merge
    before = _files(grid)
    with pytest.raises(files.UsageError, match="not a block of the merged file"):
        pack.pack_grid(grid)
    assert _files(grid) == before


def test_pack_cli_bad_folders_are_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "unmerged" / "runs").mkdir(parents=True)
    for args, word in ((["nowhere"], "nowhere has no runs/ folder"), ([str(tmp_path / "unmerged")], "has no results.csv"),
                       (["--unpack", str(tmp_path / "unmerged")], "is not packed")):
        assert pack.main(args) == 2
        err = capsys.readouterr().err
        assert word in err and len(err.strip().splitlines()) == 1


def test_pack_rung_merges_its_run_files_and_the_study_reads_both_layouts(tmp_path):
    from experiments import fidelity as xf
    d = tmp_path / "nominal"
    (d / "runs").mkdir(parents=True)
    row = lambda agent, seed, e: dict(zip(files.RESULT_FIELDS, [agent, "F", seed, "fixed", 0, e, e, e, e, 0]))
    files.write_csv(d / "baselines.csv", [row("PD", 0, 9.0)], files.RESULT_FIELDS)
    files.write_csv(d / "runs" / "paper20__C-F-s1.csv", [row("C", 1, 1.5)], files.RESULT_FIELDS)
    files.write_csv(d / "runs" / "arm__C-F-s0.csv", [row("C@arm", 0, 2.5)], files.RESULT_FIELDS)
    before, rows = _files(d), xf.rung_rows(d)
    assert pack.pack_rung(d) == 2
    assert sorted(_files(d)) == ["baselines.csv", "runs.csv"]
    assert (d / "runs.csv").read_text().splitlines()[1:] == ["arm__C-F-s0,C@arm,F,0,fixed,0,2.5,2.5,2.5,2.5,0",
                                                             "paper20__C-F-s1,C,F,1,fixed,0,1.5,1.5,1.5,1.5,0"]
    assert xf.rung_rows(d) == rows
    files.write_csv((d / "runs").mkdir() or d / "runs" / "paper20__C-F-s1.csv", [row("C", 1, 1.5)], files.RESULT_FIELDS)
    with pytest.raises(files.UsageError, match="also in"):  # a run re-tested again beside its packed rows
        xf.rung_rows(d)
    (d / "runs" / "paper20__C-F-s1.csv").unlink()
    pack.unpack_rung(d)
    assert _files(d) == before


def _fake_run(folder: Path, name: str, e_y: list, machine=None) -> None:
    run = folder / "runs" / name
    run.mkdir(parents=True)
    rows = [dict(zip(files.RESULT_FIELDS, ["C", "F", 0, scenario, i, e, 2 * e, e, 2 * e, 0]))
            for scenario in ("fixed", "square") for i, e in enumerate(e_y)]
    files.write_csv(run / "episodes.csv", rows, files.RESULT_FIELDS)
    (run / "meta.json").write_text(json.dumps({"machine": machine} if machine else {}))


def test_reproduce_counts_identical_rows_and_each_runs_median_shift(tmp_path):
    a, b = tmp_path / "committed", tmp_path / "here"
    m = {"cpu": "X", "numpy": "2", "numpy_simd": ["X86_V2", "X86_V3"], "torch_cpu_capability": "AVX2"}
    _fake_run(a, "C-F-s0", [1.0, 2.0, 4.0])
    _fake_run(b, "C-F-s0", [1.0, 2.2, 4.0], machine=m)     # one episode differs: the median 2.0 -> 2.2
    _fake_run(a, "C-F-s1", [3.0])                          # only in one folder: not compared
    got = reproduce.compare(a, b)
    assert got["runs"] == ["C-F-s0"]
    fixed = got["scenarios"]["fixed"]
    assert (fixed["runs"], fixed["rows"], fixed["identical"]) == (1, 3, 2)
    assert fixed["shifts"] == pytest.approx([0.1, 0.1])     # E_y and E_z (= 2 E_y) both +10 %
    text = reproduce.render(got, a, b)
    assert "| fixed | 1 | 3 | 2 (67%) | 10.00% | 2 of 2 |" in text
    assert "not recorded (1)" in text and "X, numpy 2 X86_V2+X86_V3, torch AVX2 (1)" in text
    with pytest.raises(files.UsageError, match="nowhere has no runs/ folder"):
        reproduce.compare(a, tmp_path / "nowhere")
    _fake_run(tmp_path / "other", "C-F-s9", [1.0])
    with pytest.raises(files.UsageError, match="no finished run in common"):
        reproduce.compare(a, tmp_path / "other")
    _fake_run(tmp_path / "short", "C-F-s0", [1.0, 2.0])
    with pytest.raises(files.UsageError, match="6 test rows in .* 4 in"):
        reproduce.compare(a, tmp_path / "short")


# =============================================================================
# experiments.benchmark
# =============================================================================

def test_benchmark_quick_writes_the_table(tmp_path):
    p = run_cli("--bench", "--quick", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    table = json.loads((tmp_path / "bench.json").read_text())
    for key, _, _ in benchmark.TARGETS:
        assert math.isfinite(table[key]) and table[key] > 0, key
        assert key in p.stdout
    assert p.stdout.count("target ") == len(benchmark.TARGETS)
    assert 0 < table["one_run_update_share"] < 1 and 0 < table["bf16_one_run_update_share"] < 1
    # each section announced before the table, the bf16 one flown by --quick on any CPU
    assert p.stdout.index("(a) simulator") < p.stdout.index("(d) end to end") < p.stdout.index("td3_vs_plain")
    assert "bf16 section: run" in p.stdout


def test_benchmark_native_bf16_reads_the_cpu_flags(tmp_path):
    flags = {"epyc_avx2": "flags\t\t: fpu sse2 avx avx2 fma\n", "sapphire_rapids": "flags\t: avx2 avx512f amx_bf16 amx_tile\n",
             "zen4": "flags : avx512f avx512_bf16\n", "neoverse_v1": "Features\t: fp asimd sve bf16\n",
             "avx512_only": "flags : avx512f avx512bw avx512_vnni\n"}
    for name, text in flags.items():
        (tmp_path / name).write_text("processor\t: 0\n" + text)
    assert {n: benchmark.native_bf16(str(tmp_path / n)) for n in flags} == {
        "epyc_avx2": False, "sapphire_rapids": True, "zen4": True, "neoverse_v1": True, "avx512_only": False}
    assert benchmark.native_bf16(str(tmp_path / "none")) is False


# =============================================================================
# experiments.calibration
# =============================================================================

def test_calibration_kendall_tau_and_its_exact_p_value():
    # (1, 2, 3, 4) against (1, 3, 2, 4): 5 concordant pairs, 1 discordant -> tau = 4/6
    assert calibration.kendall_tau([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(4 / 6)
    assert calibration.kendall_tau([1, 2, 3], [3, 2, 1]) == -1.0
    # n = 4: |tau| = 1 for 2 of the 24 orderings; |tau| >= 4/6 for 2 + 2 * 3 = 8 (one swap of neighbours: 3 each way)
    assert calibration.tau_p_value(1.0, 4) == pytest.approx(2 / 24)
    assert calibration.tau_p_value(4 / 6, 4) == pytest.approx(8 / 24)


def _cal_row(scenario, kp, ry, rz, **option):
    return {"scenario": scenario, "metric": "root_sum_sq", "error": "true", "pd_kp": kp, "pd_kd": 1.0,
            "ratio_y": ry, "ratio_z": rz, "option": protocol_search.option_text(option), "_option": option}


def test_calibration_summary_without_the_nominal_retest_says_what_to_run(tmp_path):
    # every section after the protocols' table sets a protocol against the nominal test: without its
    # re-test the summary stops there, saying which command gives it
    for f in ("fit.csv", "scenarios.csv"):
        shutil.copy(HERE / "results" / "calibration" / f, tmp_path / f)
    (tmp_path / "retest").mkdir()
    shutil.copy(HERE / "results" / "calibration" / "retest" / "pd_fit.csv", tmp_path / "retest" / "pd_fit.csv")
    md = calibration.summary(tmp_path, "python -m experiments.calibration --protocols pd_fit")
    assert "| pd_fit | the best fit |" in md and "## Out of sample" not in md
    assert md.rstrip().endswith("`python -m experiments.calibration --protocols nominal`.")
    assert (tmp_path / "summary.md").read_text() == md


def test_calibration_best_under_finds_the_least_max_log_ratio_of_the_whole_product():
    # Two shared readings (kp 0.5, 1).  kp = 1: the square's best option is 2x off, so its best max is
    # log 2; kp = 0.5: every scenario has an option within 10 %, but the fixed one only with RP starts.
    rows = [_cal_row("fixed", 0.5, 1.1, 1.0, fixed_starts="rp"), _cal_row("fixed", 0.5, 3.0, 1.0, fixed_starts="offset"),
            _cal_row("square", 0.5, 1.0, 0.95, square_side_m=0.5), _cal_row("square", 0.5, 1.05, 1.0, square_side_m=1.0),
            _cal_row("blinking", 0.5, 1.0, 1.0, blink_period_s=1.5),
            _cal_row("fixed", 1.0, 1.0, 1.0, fixed_starts="offset"), _cal_row("square", 1.0, 2.0, 1.0, square_side_m=0.5),
            _cal_row("blinking", 1.0, 1.0, 1.0, blink_period_s=3.0)]
    best = protocol_search.best_under(rows, lambda r: True)
    assert best["max_abs_log_ratio"] == pytest.approx(math.log(1.1))
    p = best["_protocol"]
    assert (p.pd_kp, p.fixed_starts, p.blink_period_s) == (0.5, "rp", 1.5)
    # within the binding max (log 1.1), the square takes its option of least squared log ratios: side 1 m
    # (log 1.05^2 = 0.0024 < log 0.95^2 = 0.0026)
    assert p.square_side_m == 1.0
    offset = protocol_search.best_under(rows, lambda r: r["scenario"] != "fixed" or r["_option"]["fixed_starts"] == "offset")
    assert offset["max_abs_log_ratio"] == pytest.approx(math.log(2.0)) and offset["_protocol"].pd_kp == 1.0
    fam, ordered, total = calibration.family_count(rows)
    assert total == 2 * 1 * 2 * 1 + 1 * 1 * 1 and fam == 2          # kp 0.5 with RP starts, either square


def test_calibration_order_and_text_support_of_a_candidate():
    pd = protocol_search.PAPER_PD
    same = {f"ratio_{s}_{ax}": 1.0 for s in sc.SCENARIOS for ax in ("y", "z")}
    assert protocol_search.order_matches(same)                  # the paper's own row: blinking < fixed < square
    flipped = dict(same, ratio_blinking_y=pd["fixed"][0] / pd["blinking"][0] * 1.01)   # blinking above fixed in y
    assert not protocol_search.order_matches(flipped)
    text = pr.Protocol(metric="root_sum_sq", fixed_starts="rp", square_side_m=0.5, blink_jump_m=(0.1, 0.075))
    assert protocol_search.text_supported(text)
    assert not protocol_search.text_supported(dataclasses.replace(text, metric="rms"))
    assert not protocol_search.text_supported(dataclasses.replace(text, blink_jump_m=(0.0, 0.0), blink_camera_off_s=1.0))
    assert not protocol_search.text_supported(dataclasses.replace(text, fixed_starts="offset"))


def test_calibration_protocol_text_round_trips_every_named_protocol():
    for name, p in pr.PROTOCOLS.items():
        assert protocol_search.parse_protocol(protocol_search.protocol_text(p)) == p, name
    assert protocol_search.protocol_text(pr.NOMINAL) == "nominal"


def test_calibration_named_protocols_are_the_committed_searchs_best_fits():
    rows = protocol_search.read_scenarios(HERE / "results" / "calibration" / "scenarios.csv")
    for name, rule in protocol_search.RULES.items():
        assert protocol_search.best_under(rows, rule)["_protocol"] == pr.PROTOCOLS[name], name
    # and the search's PD cell at the nominal readings is the nominal test's PD (the same flight)
    nominal = [r for r in rows if r["option"] in ("fixed_starts=offset fixed_steps=200 fixed_ends_on_success=False",)
               and r["metric"] == "rms" and r["error"] == "true" and r["pd_kp"] == 1.0 and r["pd_kd"] == 1.0]
    rows32 = [r for r in paper_tests.score(ut.pd_policy(ut.PDGains()), 32, "PD") if r["scenario"] == "fixed"]
    assert nominal and nominal[0]["E_y"] == pytest.approx(np.median([float(r["E_y"]) for r in rows32]), abs=1e-4)


# =============================================================================
# experiments.range_design, range_summary
# =============================================================================

def test_range_study_flatness_is_the_last_tenths_relative_change():
    from experiments import range_summary
    steps = np.arange(1, 11) * 1000                          # 1 000 ... 10 000: the last fifth is 9 000 and 10 000
    val = np.array([[9, 8, 7, 6, 5, 4, 3, 2, 2.0, 1.5], [9, 8, 7, 6, 5, 4, 3, 2, 2.0, 2.5]])
    assert range_summary.flatness(steps, val) == pytest.approx((2.0 - 2.0) / 2.0)    # (mean 2.0) vs (mean 2.0)
    val[:, -1] = 1.0
    assert range_summary.flatness(steps, val) == pytest.approx(-0.5)                 # still falling: -50 %


def test_range_study_summary_judges_the_arm_against_each_rival_per_world(tmp_path):
    from experiments import range_design, range_judged, range_summary
    arm = range_design.CHOSEN
    assert len(range_judged.claims_of(arm)) == 4 * 3 * 2      # four rivals x three scenarios x two axes
    rows, rng = [], np.random.default_rng(0)
    errors = {arm: 4.0, "PID-range": 8.0, "PD-range": 8.0, "PID-ceiling": 4.0, "MLAE-frozen": 30.0}
    for label, e in errors.items():
        training, seeds = ("-", (0,)) if label in range_design.BASELINES else ("F", range(5))
        label = f"{range_design.FROZEN}-frozen" if label == "MLAE-frozen" else label
        for s in seeds:
            for scenario in sc.SCENARIOS:
                for i in range(16):
                    v = e * (1 + 0.05 * rng.standard_normal())
                    rows.append({"agent": label, "training": training, "seed": s, "scenario": scenario, "episode": i,
                                 "E_y": v, "E_z": v, "E_y_meas": v, "E_z_meas": v, "exited": 0})
    (tmp_path / "worlds").mkdir()
    files.write_csv(tmp_path / "worlds" / "nominal.csv", rows, files.RESULT_FIELDS)
    files.write_json(tmp_path / "tuned.json", {k: {"gains": {"kp": [1.0, 1.0], "kd": [1.0, 1.0]}, "objective_cm": 1.0}
                                               for k in ("PD-range", "PID-range")})
    for s in range(2):
        run = tmp_path / "arms" / arm / "runs" / f"MLAE-F-s{s}"
        run.mkdir(parents=True)
        files.write_csv(run / "curve.csv", [{"step": k * 1000, "phase": "F", "stage": 3, "val_E_cm": 10.0 / k}
                                            for k in range(1, 11)], ["step", "phase", "stage", "val_E_cm"])
    text = range_summary.summary(tmp_path)
    line = next(l for l in text.splitlines() if l.startswith("| nominal (inside)"))
    cells = [c.strip() for c in line.split("|")[2:6]]
    assert cells[0] == cells[1] == "H H H H H H"              # beats the range-tuned PID and PD everywhere
    assert cells[2] == "≈ ≈ ≈ ≈ ≈ ≈"                          # equivalent to the ceiling it equals
    assert cells[3] == "H H H H H H"                          # beats the frozen agent
    assert "| PID-range | 1 of 1: nominal | — |" in text                # the answer, from the verdicts
    assert "| PID-ceiling | 0 of 1: — | nominal (none) |" in text         # a tie is no win
    assert "Not yet flown: latency_100ms" in text and (tmp_path / "curves.png").exists()
    assert f"| {arm} | 2 | 10000 | 1.00 |" in text
