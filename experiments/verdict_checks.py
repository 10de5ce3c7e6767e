"""The sections of tables.md that check the verdicts beyond their own intervals: the fresh seeds and an
independent grid (stability.fresh_seeds, independent_check), whether seeds pair across agents, the
margin, the verdicts that pass every check, and what more seeds or test episodes would buy.
"""
from __future__ import annotations

import numpy as np

import rewards as rw
from scenarios import SCENARIOS
from experiments.stability import (decide_probability, expected_null_reversals, mean_correlation, noise_split,
                                   seed_correlations)
from experiments.verdicts import MARGIN, SENSING_MARGIN_CM, VERDICTS, Cells, judge, judged_with_holm


def fresh_seeds_table(result: dict) -> str:
    """`stability.fresh_seeds` as markdown: the verdicts per claim of all seeds and of the two sets."""
    n1, n2 = result["seeds"]
    lines = ["### Fresh seeds", "",
             f"The verdicts of the first {n1} training seeds alone and of the other {n2} alone (fresh data for the "
             "first), and of all seeds (`stability.fresh_seeds`).", "",
             "| claim | all seeds | first seeds | fresh seeds |", "|---|---|---|---|"]
    for text, v in result["claims"].items():
        flag = " **(reversed)**" if text in result["reversals"] else ""
        lines.append(f"| {text} | {v['all']} | {v['first']} | {v['second']}{flag} |")
    n = len(result["claims"])
    lines += ["", f"Confirmation rate: of the {result['decided_first']} verdicts the first seeds decide, the fresh "
              f"seeds confirm {result['confirmed']} ({rate(result['confirmed'], result['decided_first'])}); the "
              f"others are undecided on them. Reversals between holds and does not hold: "
              f"{len(result['reversals'])}, where at most {expected_null_reversals(n):.2f} would be expected if every "
              f"one of the {n} claims were null (`stability.expected_null_reversals`): no reversal is weak evidence, "
              f"the confirmation rate is the check. The first seeds' projection (`stability.decide_probability`) "
              f"expected {result['predicted_decided_all']:.1f} claims decided at all {n1 + n2} seeds; all seeds "
              f"decide {result['decided_all']}."]
    return "\n".join(lines)


def rate(k: int, n: int) -> str:
    return f"{100 * k / n:.0f} %" if n else "n/a"


def independent_table(result: dict, name: str) -> str:
    """`stability.independent_check` as markdown."""
    seeds, n = result["seeds"], len(result["claims"])
    lines = ["### Independent seeds", "",
             f"The verdicts of all this grid's seeds against those of the training seeds {seeds[0]}-{seeds[-1]} of "
             f"`{name}` alone ({len(seeds)} seeds this grid lacks: other trained agents, flown on that grid's "
             f"{result['n_test']} test episodes with its own baselines). That grid's seeds that this grid has too are "
             "left out: they are the same trained agents re-tested, so a grid that pools them with more seeds "
             "repeats this grid's verdicts and is no independent check of them.", "",
             f"Confirmation rate: of the {result['decided']} verdicts this grid decides, the independent seeds "
             f"confirm {result['confirmed']} ({rate(result['confirmed'], result['decided'])}). Reversals: "
             f"{len(result['reversals'])} (at most {expected_null_reversals(n):.2f} expected if all {n} claims were "
             "null)" + (f": {'; '.join(result['reversals'])}." if result["reversals"] else "."), "",
             "| claim | this grid | independent seeds |", "|---|---|---|"]
    for text, (here, there) in result["claims"].items():
        if here != "inconclusive" or there != "inconclusive":
            flag = " **(reversed)**" if text in result["reversals"] else ""
            lines.append(f"| {text} | {here} | {there}{flag} |")
    lines += ["", "(Claims inconclusive on both sides are not listed.)"]
    return "\n".join(lines)


def seed_pairing_table(rows: list, cells: Cells, agents: list, trainings: list, claims: list) -> str:
    """Whether the runs of one training seed are paired: the correlation across seeds of the per-seed
    medians of every two agents (`stability.seed_correlations`), and the verdicts with and without
    pairing the seeds (`verdicts.PAIRED`)."""
    columns = [(t, s) for t in trainings for s in SCENARIOS]
    pairs = [(a, b) for i, a in enumerate(agents) for b in agents[i + 1:]]
    keyed = {(a, b, t, s): ((a, t, s, "mean"), (b, t, s, "mean")) for a, b in pairs for t, s in columns}
    same = {(a, s): ((a, "F", s, "mean"), (a, "FM", s, "mean")) for a in agents for s in SCENARIOS}
    corr = seed_correlations(cells, list(keyed.values()) + list(same.values()))
    if not corr:
        return ""
    fmt = lambda k: "–" if k not in corr else f"{corr[k][0]:+.2f} [{corr[k][1]:+.2f}, {corr[k][2]:+.2f}]"
    ach = set(rw.FAMILIES["achievement"])
    lines = ["### Paired seeds", "",
             "Spearman's correlation across training seeds between two agents' per-seed medians (each seed's "
             "median over the test episodes of the mean of E_y and E_z), with a 95 % interval from resampling the "
             "seeds (`stability.seed_correlations`). The runs of one seed share their initial weights and random "
             "streams; where two agents' seeds correlate positively, resampling each agent's seeds on its own "
             "overstates the noise of their difference (negatively: understates it). " + same_seeds(cells), "",
             "| agents | " + " | ".join(f"{t} {s}" for t, s in columns) + " |", "|---|" + "---|" * len(columns)]
    for a, b in pairs:
        lines.append(f"| {a} / {b} | " + " | ".join(fmt(keyed[(a, b, t, s)]) for t, s in columns) + " |")
    if len(trainings) == 2:
        lines += ["", "| agent, F / FM | " + " | ".join(SCENARIOS) + " |", "|---|" + "---|" * len(SCENARIOS)]
        lines += [f"| {a} | " + " | ".join(fmt(same[(a, s)]) for s in SCENARIOS) + " |" for a in agents]
    family = lambda a, b: ("achievement" if a in ach else "classical") if (a in ach) == (b in ach) else "across"
    summary = []
    for name in ("achievement", "classical", "across"):
        m = mean_correlation(corr, [keyed[(a, b, t, s)] for a, b in pairs for t, s in columns if family(a, b) == name])
        if m:
            summary.append(f"{name} pairs {m[0]:+.2f} [{m[1]:+.2f}, {m[2]:+.2f}]")
    m = mean_correlation(corr, list(same.values()))
    if m and len(trainings) == 2:
        summary.append(f"an agent's F and FM runs {m[0]:+.2f} [{m[1]:+.2f}, {m[2]:+.2f}]")
    excl = sum(lo > 0 or hi < 0 for _, lo, hi, _ in corr.values())
    other = Cells(rows, seed=cells.seed, n_boot=cells.n_boot, paired=not cells.paired)
    other._per_seed, other._counts = cells._per_seed, cells._counts          # the same episode resamples
    views = {cells.paired: cells, other.paired: other}
    got = {p: {c.text: j for c in claims if (j := judge(v, c)) is not None} for p, v in views.items()}
    counts = {p: ", ".join(f"{sum(j.verdict == v for j in g.values())} {v}" for v in VERDICTS) for p, g in got.items()}
    moved = [f"{t} ({got[False][t].verdict} → {got[True][t].verdict})" for t in got[True]
             if t in got[False] and got[True][t].verdict != got[False][t].verdict]
    width = lambda j: j.interval[1] - j.interval[0]
    ratios = [width(got[True][t]) / width(got[False][t]) for t in got[True] if t in got[False] and width(got[False][t]) > 0]
    lines += ["", "Mean correlation over the table's columns: " + "; ".join(summary) + f". {excl} of {len(corr)} "
              f"intervals exclude 0 (about {0.05 * len(corr):.0f} would by chance).", "",
              f"The verdicts with the seeds paired (one resample of seed indices shared by every cell of the same "
              f"training seeds, `verdicts.PAIRED`): {counts[True]}; unpaired (each agent's seeds on their own): "
              f"{counts[False]}. The median ratio of a claim's interval width, paired to unpaired: "
              f"{np.median(ratios):.2f} (from {min(ratios):.2f} to {max(ratios):.2f}). Claims whose verdict differs: "
              + ("; ".join(moved) if moved else "none") + f". This table's verdicts are the "
              f"{'paired' if cells.paired else 'unpaired'} ones."]
    return "\n".join(lines)


def same_seeds(cells: Cells) -> str:
    """Whether every cell of more than one seed has the same training seeds (what pairing pairs)."""
    sets = {cells.seeds[k] for k, d in cells.data.items() if d.shape[0] > 1}
    if len(sets) == 1:
        return (f"Every cell here has the same {len(next(iter(sets)))} training seeds, so one resample of seed "
                "indices pairs them all.")
    return (f"The cells here have {len(sets)} different sets of training seeds: each set draws its own resample, "
            "so cells of different sets are compared unpaired.")


def better_cell(cells: Cells, claim) -> float | None:
    """The cm of the better of the two cells a claim's relative difference divides by (best / worst: x and
    its nearest rival; group_less: the geometric mean of the better cell of each pair)."""
    kind, args, q = claim.kind, claim.args, claim.stat
    if kind in ("best", "worst", "not_best"):
        x, t, scenario, axis, group = args
        pts = {g: cells.point((g, t, scenario, axis), q) for g in group if (g, t, scenario, axis) in cells}
        rivals = [v for g, v in pts.items() if g != x]
        if x not in pts or not rivals:
            return None
        return min(pts[x], max(rivals)) if kind == "worst" else min(pts[x], min(rivals))
    a, b = args
    if kind == "less":
        return min(cells.point(a, q), cells.point(b, q)) if a in cells and b in cells else None
    if any(k not in cells for k in a + b):
        return None
    if kind == "group_less":
        return float(np.exp(np.mean([np.log(min(cells.point(x, q), cells.point(y, q))) for x, y in zip(a, b)])))
    return min(np.mean([cells.spread(k) for k in a]), np.mean([cells.spread(k) for k in b]))


def margin_table(cells: Cells, claims: list, margins=(0.05, 0.10, 0.15, 0.20)) -> str:
    """The verdict counts at other equivalence margins, and at the absolute sensing margin (SENSING_MARGIN_CM
    divided by each claim's better cell)."""
    lines = ["### The margin", "",
             f"The verdict counts at other equivalence margins (holds and does not hold do not depend on it), and at "
             f"the sensing margin, ±{SENSING_MARGIN_CM} cm (the tag detector's pose noise at the tracking distance; per claim "
             "divided by its better cell, so ±13 % at a 4 cm cell and ±4 % at 12 cm). The verdicts above use "
             f"±{100 * MARGIN:.0f} %.", "",
             "| margin | " + " | ".join(VERDICTS) + " |", "|---|" + "---|" * len(VERDICTS)]
    rows = [(f"±{100 * m:.0f} %" + (" (the rule)" if m == MARGIN else ""), lambda c, m=m: m) for m in margins]
    rows.append((f"±{SENSING_MARGIN_CM} cm (sensing)", lambda c: SENSING_MARGIN_CM / max(better_cell(cells, c) or np.inf, 1e-9)))
    for label, margin_of in rows:
        got = [j.verdict for c in claims if (j := judge(cells, c, margin_of(c))) is not None]
        lines.append(f"| {label} | " + " | ".join(str(got.count(v)) for v in VERDICTS) + " |")
    return "\n".join(lines)


def robust_table(cells: Cells, claims: list, stable: dict, mc: dict | None, fresh: dict,
                 recur: float = 0.9) -> str:
    """The verdicts a conclusion may rest on: decided at all seeds, surviving Holm across the table,
    repeated by >= `recur` of the seed resamples, the same on the first and on the fresh seeds
    alone, and not changed by the bootstrap's random seed."""
    judged, rejected = judged_with_holm(cells, claims)
    survives = dict(zip([c.text for c, _ in judged], rejected))
    checks = {"decided": lambda c, j: j.verdict != "inconclusive",
              "Holm": lambda c, j: bool(survives[c.text]),
              f"≥ {100 * recur:.0f} % of seed resamples": lambda c, j: stable.get(c.text, 0) >= recur,
              "first and fresh seeds agree": lambda c, j: c.text in fresh["claims"]
              and fresh["claims"][c.text]["first"] == fresh["claims"][c.text]["second"] == j.verdict,
              "Monte-Carlo stable": lambda c, j: mc is None or len(set(mc.get(c.text, [j.verdict]))) == 1}
    counts, remaining = [], judged
    for name, check in checks.items():
        remaining = [(c, j) for c, j in remaining if check(c, j)]
        counts.append(f"{name}: {len(remaining)}")
    lines = ["### Verdicts that pass every check", "",
             "What a conclusion may rest on. Claims left after each check in turn: " + "; ".join(counts) + ".", "",
             "| claim | verdict | here | seed resamples |", "|---|---|---|---|"]
    for c, j in remaining:
        lines.append(f"| {c.text}{' *(ours)*' if c.ours else ''} | {j.verdict} | {j.numbers} | "
                     f"{100 * stable[c.text]:.0f} % |")
    return "\n".join(lines)


def projection_table(views: dict, n_seeds: int, n_test: int, claims: list, margin: float = MARGIN,
                     plan=None, episode_factor: int = 4) -> str:
    """`stability.decide_probability` for the undecided claims: the chance each is decided at the
    seed counts of `plan` (default 20 and 40, or twice and four times today's seeds if more, and 40 while
    today's are fewer; with today's and `episode_factor` times the test episodes), and the expected number decided."""
    plan = plan or tuple(sorted({n for n in (max(20, 2 * n_seeds), max(40, 4 * n_seeds), 40) if n > n_seeds}))
    lines = ["### What more seeds would buy", "",
             "Per undecided claim, the predictive probability that it is decided (`stability.decide_probability`): "
             "today's relative difference d, its variance split into training noise (bootstrap over seeds alone, "
             "shrinks as 1/seeds) and test-episode noise (over episodes alone, shrinks only with more test "
             "episodes), the new seeds' share of the noise drawn afresh, the verdict rule applied to the result. "
             "Checked against fresh seeds in the section above when there are any.", "",
             "| claim | d | se (training) | se (test episodes) | "
             + " | ".join(f"P(decided), {n} seeds" for n in plan) + f" | … {plan[-1]} seeds, {episode_factor * n_test} "
             "test episodes |", "|---|---|---|---|" + "---|" * (len(plan) + 1)]
    expected = {n: 0.0 for n in plan}
    expected_more = 0.0
    shown = 0
    for c in claims:
        s = noise_split(views, c)
        if s is None:
            continue
        probs = [decide_probability(views, c, n_seeds, max(n, n_seeds), 1.0, margin) for n in plan]
        more = decide_probability(views, c, n_seeds, max(plan[-1], n_seeds), episode_factor, margin)
        for n, p in zip(plan, probs):
            expected[n] += p
        expected_more += more
        shown += 1
        lines.append(f"| {c.text}{' *(ours)*' if c.ours else ''} | {100 * s['d']:+.0f} % | {100 * s['var_s'] ** 0.5:.0f} % "
                     f"| {100 * s['var_e'] ** 0.5:.0f} % | " + " | ".join(f"{p:.2f}" for p in probs) + f" | {more:.2f} |")
    lines += ["", f"Of these {shown} undecided claims, expected decided: " + ", ".join(
        f"{expected[n]:.1f} at {n} seeds" for n in plan) + f" ({n_test} test episodes); {expected_more:.1f} at "
        f"{plan[-1]} seeds with {episode_factor * n_test} test episodes."]
    return "\n".join(lines)
