"""Results -> the paper's Tables 5-7, the verdict on each of its claims, and what would decide
the undecided ones (tables.md); the statistics are in verdicts.py.
"""
from __future__ import annotations

import numpy as np

import rewards as rw
from paper_tests import BASELINES, N_TEST_EPISODES
from scenarios import SCENARIOS
from checkpoints import parse_run_name
from training import TRAININGS, run_name
from experiments.claims import TABLE as TABLE_NUMBER, paper_claims
from experiments.stability import (N_SEED_RESAMPLES, bootstrap_seed_check, fresh_seeds, independent_check, noise_views,
                                   seed_bootstrap)
from experiments.verdict_checks import (fresh_seeds_table, independent_table, margin_table, projection_table,
                                        robust_table, seed_pairing_table)
from experiments.verdicts import LEVEL, MARGIN, VERDICTS, Cells, judge, judged_with_holm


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
    for agent in agents + list(BASELINES):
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

def pct(x: float, margin: float = MARGIN) -> str:
    """A relative difference in %, rounded so that it never lands on the other side of 0 or +-margin
    than its value (more decimals where whole percent would)."""
    for digits in (0, 1, 2, 3):
        s = f"{100 * x:+.{digits}f}"
        v = float(s)
        if all((v < t) == (100 * x < t) and (v > t) == (100 * x > t) for t in (0, -100 * margin, 100 * margin)):
            return s + " %"
    return f"{100 * x:+.4f} %"


def claims_table(cells: Cells, n_seeds: int, margin: float = MARGIN, mc: dict | None = None,
                 stable: dict | None = None) -> str:
    """The claims with their verdicts (`verdicts.judge`), Holm across the table, and given `mc`
    ({claim: verdicts at several bootstrap random seeds}) and `stable` ({claim: share of seed
    resamples with the same verdict}) those columns; followed by the counts."""
    claims = paper_claims()
    judged, survives = judged_with_holm(cells, claims, margin)
    skipped = len(claims) - len(judged)
    decided = [j.verdict != "inconclusive" for _, j in judged]
    lines = ["### The paper's claims", "",
             "| claim | paper | here | rel. diff. [95 %] | verdict | p | Holm | bootstrap seeds | seed resamples |",
             "|---|---|---|---|---|---|---|---|---|"]
    counts, mc_changed = {}, []
    for (c, j), dp, ok in zip(judged, decided, survives):
        counts[j.verdict] = counts.get(j.verdict, 0) + 1
        holm_col = ("yes" if ok else "no") if dp else ""
        mc_col = ""
        if mc is not None and c.text in mc:
            seen = mc[c.text]
            mc_col = ("same" if len(seen) > 1 else "far") if len(set(seen)) == 1 else "**changes**: " + ", ".join(seen)
            if len(set(seen)) > 1:
                mc_changed.append(c.text)
        st_col = f"{100 * stable[c.text]:.0f} %" if stable and c.text in stable else ""
        text = c.text + (" *(ours)*" if c.ours else "")
        numbers = j.numbers + (f" ({j.versus})" if j.versus else "")
        lines.append(f"| {text} | {c.source} | {numbers} | {pct(j.interval[0], margin)}, {pct(j.interval[1], margin)} "
                     f"| {j.verdict}{' (1 seed)' if n_seeds < 2 else ''} | {j.p_value:.4f} | {holm_col} | {mc_col} "
                     f"| {st_col} |")
    n = len(judged)
    summary = ", ".join(f"{counts.get(v, 0)} {v}" for v in VERDICTS)
    n_decided, n_holm = sum(decided), sum(bool(ok) for ok, dp in zip(survives, decided) if dp)
    lines += ["", f"{n} claims: {summary} ({sum(not c.ours for c, _ in judged)} of them the paper's, the rest marked "
              f"*(ours)*). Of the {n_decided} decided (holds / does not hold / equivalent), {n_holm} survive Holm "
              f"at family level {LEVEL} across all {n} claims."]
    if mc is not None:
        n_seeds_mc = max((len(v) for v in mc.values()), default=0)
        n_near = sum(len(v) > 1 for v in mc.values())
        lines += ["", f"Monte-Carlo error: with {cells.n_boot} replicates, {len(mc_changed)} of {len(mc)} verdicts "
                  f"change across {n_seeds_mc} bootstrap random seeds (same data). Re-judged: the {n_near} claims with "
                  "a test's p-value within 5 Monte-Carlo standard errors of 0.05; the others (\"far\") cannot "
                  "plausibly change." + (f" The verdicts that change: {'; '.join(mc_changed)}." if mc_changed else "")]
    if stable:
        rec = lambda vs: [stable[c.text] for c, j in judged if j.verdict in vs and c.text in stable]
        parts = [f"{v} {100 * np.mean(x):.0f} % (of {len(x)})" for v in VERDICTS if (x := rec((v,)))]
        lines += ["", f"Seed resamples ({N_SEED_RESAMPLES}: the seeds of every agent and training drawn again with "
                  "replacement, re-judged): the mean share giving the same verdict, per verdict: " + ", ".join(parts)
                  + f". Decided verdicts recurring in ≥ 90 % of the resamples: "
                  f"{sum(s >= 0.9 for s in rec(VERDICTS[:3]))} of {len(rec(VERDICTS[:3]))}."]
    if skipped:
        lines += ["", f"{skipped} more claims need agents that this command did not run "
                  "(`--agent all` runs them all)."]
    return "\n".join(lines)


VERDICT_RULE = (
    "Verdict rule (`verdicts.py`), one level throughout: a claim \"A < B\" is judged by the two-sided 95 % "
    "bootstrap interval of its relative difference (A − B) / min(A, B): it *holds* if the interval lies below 0, "
    "*does not hold* if above 0 (each a one-sided test at 2.5 %), is *equivalent* if it lies inside ±{margin:.0f} % "
    "(two one-sided tests, each at 2.5 %), else *inconclusive*. The interval's ends are order statistics of the "
    "replicates, so the verdict and its printed interval cannot disagree. \"x is best\" is an intersection–union "
    "test on θ = x against the best of its K rivals: the interval's upper end is the largest of the rivals' 95 % "
    "upper ends (x beats *each* rival), its lower end the largest of their lower ends at 1 − 0.05/K (some rival "
    "beats x, Bonferroni over the rivals); equivalent = x within ±{margin:.0f} % of the best of the others. \"x is "
    "worst\" is the mirror image, \"x is not the best\" the negated interval of \"x is best\". *p*: the "
    "p-value of the verdict reached (decided iff p ≤ 0.05). *Holm*: whether a decided verdict survives Holm's "
    "step-down correction over all claims of the table at family level 0.05. The margin, fixed before the grid: "
    "±{margin:.0f} % of the better cell is about the test-episode noise of one agent's cell at the default {n_default} "
    "test episodes per scenario (the 95 % half-width of the paper's PD, a deterministic agent, from resampling "
    "its {n_test} test episodes: {noise}). An absolute margin can be argued instead: a tracking UAV cannot "
    "act on a difference below its tag detector's pose noise at the tracking distance, 0.5 cm per axis at 1.5 m "
    "(3 % of the 16 cm tag's side, a sixth of the 3 cm Algorithm 3 calls on target); ±{margin:.0f} % equals it at a "
    "5 cm cell, is stricter on the 2–4 cm cells of the achievement agents and looser on the 12–13 cm blinking "
    "cells. The rule keeps ±{margin:.0f} %; \"The margin\" below gives the counts at ±5–20 % and at ±0.5 cm "
    "(`verdicts.MARGIN`). {pairing}*bootstrap seeds*: the verdict again with other bootstrap random "
    "seeds (Monte-Carlo error). *seed resamples*: the share of seed resamples that repeat the verdict. "
    "Numbers: cell medians in cm (\"90th percentile\" claims: each seed's 90th percentile over its test "
    "episodes). \"(1 seed)\": the interval covers test-episode noise only, not training noise.")


def episode_noise(cells: Cells, agent: str = "PD") -> str:
    """The relative 95 % half-width of one deterministic agent's cells from test-episode resampling alone."""
    out = []
    for s in SCENARIOS:
        key = (agent, "F", s, "mean")
        if key in cells:
            lo, hi = np.percentile(cells.boot(key), [2.5, 97.5])
            half = 100 * (hi - lo) / 2 / cells.point(key)
            n = cells.data[key].shape[1]
            at_default = ("" if n == N_TEST_EPISODES
                          else f" (≈ ±{half * np.sqrt(n / N_TEST_EPISODES):.0f} % at {N_TEST_EPISODES})")
            out.append(f"{s} ±{half:.0f} %{at_default}")
    return ", ".join(out) or "n/a"


def first_seeds_of(seeds, fresh_from: int | None) -> set | None:
    """The training seeds whose verdicts the others check: those below `fresh_from` (None: the
    report's default, the lower half).  A `fresh_from` that leaves either side empty is refused."""
    seeds = sorted(set(seeds))
    if fresh_from is None:
        return None
    first = {s for s in seeds if s < fresh_from}
    if not first or len(first) == len(seeds):
        raise ValueError(f"--fresh-from {fresh_from} splits nothing: the training seeds are "
                         f"{seeds[0]}-{seeds[-1]}; give a seed above {seeds[0]} and at most {seeds[-1]}")
    return first


def tables_markdown(rows: list, agents: list, trainings: list, n_seeds: int, n_test: int,
                    command: str, wall_s: float, reused: int = 0, compute: str = "", inputs: str = "",
                    fresh_from: int | None = None, mc_seeds: int = 5, independent: tuple | None = None) -> tuple:
    """The whole tables.md, and the Cells it was computed from.  `inputs`: the provenance line
    (`provenance.inputs_line`); `fresh_from`: the training seeds from this one on check the verdicts of
    those below it (`first_seeds_of`; default: the upper half checks the lower; none below 4 seeds);
    `mc_seeds`: bootstrap random seeds for the Monte-Carlo check (1: none); `independent`: (name, rows) of
    another grid whose training seeds that this one lacks check its verdicts (`stability.independent_check`)."""
    rl_seeds = sorted({int(r["seed"]) for r in rows if r["training"] != "-"})
    first_seeds = first_seeds_of(rl_seeds, fresh_from)      # a bad split stops before the bootstraps
    if first_seeds is None and len(rl_seeds) >= 4:
        first_seeds = set(rl_seeds[:len(rl_seeds) // 2])
    cells = Cells(rows)
    took = ("" if wall_s is None else f"(this command: {wall_s / 60:.1f} min before writing its outputs"
            + (f", reusing {reused} runs finished earlier)" if reused else ")"))
    head = (f"# uavtrack results\n\nProduced by `{command}`{' ' + took if took else ''}. {n_seeds} seed(s) per "
            f"agent, {n_test} test episodes per scenario, the same episodes for every agent; E = RMS of the true "
            "tracking error over the episode, in cm. A cell is the median over seeds of the per-seed median over "
            "test episodes" + (", with a 95 % hierarchical-bootstrap interval (`verdicts.py`)." if n_seeds > 1 else ".")
            + (f" {compute}" if compute else "") + (f"\n\n{inputs}" if inputs else "") + "\n")
    pairing = ("Seeds are resampled paired: one draw of seed indices for every cell of the same training seeds, "
               "which share initial weights and random streams (\"Paired seeds\" below). ") if cells.paired else ""
    parts = [head, VERDICT_RULE.format(margin=100 * MARGIN, n_default=N_TEST_EPISODES, n_test=n_test,
                                       noise=episode_noise(cells), pairing=pairing) + "\n"]
    parts += [scenario_table(cells, s, agents, trainings) + "\n" for s in SCENARIOS]
    claims = paper_claims()
    mc = bootstrap_seed_check(rows, claims, tuple(range(mc_seeds)), first=cells) if mc_seeds > 1 else None
    stable = seed_bootstrap(cells, claims) if n_seeds > 1 else None
    parts.append(claims_table(cells, n_seeds, mc=mc, stable=stable) + "\n")
    parts.append(margin_table(cells, claims) + "\n")
    if n_seeds > 1 and (pairing := seed_pairing_table(rows, cells, agents, trainings, claims)):
        parts.append(pairing + "\n")
    if first_seeds and set(rl_seeds) - set(first_seeds):
        fresh = fresh_seeds(rows, claims, set(first_seeds), cells)
        parts.append(fresh_seeds_table(fresh) + "\n")
    if independent is not None:
        parts.append(independent_table(independent_check(rows, independent[1], claims, cells), independent[0]) + "\n")
    if first_seeds and set(rl_seeds) - set(first_seeds):
        if stable:
            parts.append(robust_table(cells, claims, stable, mc, fresh) + "\n")
    if n_seeds > 1:
        undecided = [c for c in claims if (j := judge(cells, c)) is not None and j.verdict == "inconclusive"]
        parts.append(projection_table(noise_views(rows, cells), n_seeds, n_test, undecided) + "\n")
    return "\n".join(parts), cells


def labels_present(runs: list) -> tuple:
    """(agents in Table 4 order, trainings, number of seeds) of a list of run names."""
    parsed = [parse_run_name(r) for r in runs]
    agents = [a for a in rw.AGENTS if any(p[0] == a for p in parsed)]
    trainings = [t for t in TRAININGS if any(p[1] == t for p in parsed)]
    return agents, trainings, len({p[2] for p in parsed})


# --------------------------------------------------------------------------- two versions of the code

def p_less(cells: Cells, a, b) -> float:
    return float(np.mean(cells.boot(a) < cells.boot(b)))


def versions_table(before: list, after: list, labels=("before", "after")) -> str:
    """Markdown: every agent x training x scenario cell (E = (E_y + E_z) / 2) of two results.csv row
    lists made by two versions of the code on the same test episodes, with P(after < before).

    The rows are pooled as agents "A|before" and "A|after": seeds are resampled per version
    (unpaired: a change of the code makes each seed's run another draw, not the same run again),
    test episodes jointly (paired).  If the versions learn alike, about 5 % of the cells fall
    outside [0.025, 0.975] by chance."""
    tag = lambda rows, label: [{**r, "agent": f"{r['agent']}|{label}"} for r in rows if r["training"] != "-"]
    cells = Cells(tag(before, labels[0]) + tag(after, labels[1]), paired=False)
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
    from pathlib import Path
    from experiments import provenance
    p = argparse.ArgumentParser(description="Compare two results.csv cell by cell; or (--pooled) report them as "
                                            "one grid of more seeds; or report one results.csv, optionally a "
                                            "subset of its trainings and seeds (tables.md to stdout).")
    p.add_argument("results", nargs="+", help="one or two results.csv files")
    p.add_argument("--pooled", action="store_true", help="two grids reported as one of more seeds")
    p.add_argument("--training", nargs="+", choices=TRAININGS, help="one file: keep these trainings")
    p.add_argument("--seed", nargs="+", type=int, help="one file: keep these training seeds")
    p.add_argument("--add", nargs="+", default=[], metavar="CSV",
                   help="one file: more rows of other training seeds on the same test episodes (e.g. runs/*/episodes.csv)")
    p.add_argument("--fresh-from", type=int, metavar="SEED",
                   help="seeds >= SEED are the fresh ones checked against the others (default: the upper half)")
    p.add_argument("--mc-seeds", type=int, default=5, help="bootstrap random seeds of the Monte-Carlo check (default 5)")
    p.add_argument("--independent-check", metavar="CSV",
                   help="one file: check its verdicts against the training seeds of CSV that it lacks")
    a = p.parse_args(argv)
    if len(a.results) not in (1, 2) or (len(a.results) == 1) == a.pooled:
        p.error("give two files (or --pooled and two files), or one file to report")
    if len(a.results) == 2 and (a.training or a.seed or a.add):
        p.error("--training, --seed and --add go with one file")
    read = lambda f: list(csv.DictReader(open(f, newline="")))
    files = [read(f) for f in a.results]
    if len(files) == 2 and not a.pooled:
        print(versions_table(*files))
        return
    if a.pooled:
        rows = pooled_rows(*files)
    else:
        rows = files[0]
        have = {(r["agent"], r["training"], r["seed"]) for r in rows if r["training"] != "-"}
        for f in a.add:
            extra = [r for r in read(f) if r["training"] != "-"]
            if {(r["agent"], r["training"], r["seed"]) for r in extra} & have:
                p.error(f"{f} repeats a run of {a.results[0]}")
            have |= {(r["agent"], r["training"], r["seed"]) for r in extra}
            rows = rows + extra
        rows = [r for r in rows if r["training"] == "-" or ((a.training is None or r["training"] in a.training)
                                                           and (a.seed is None or int(r["seed"]) in a.seed))]
    runs = sorted({run_name(r["agent"], r["training"], r["seed"]) for r in rows if r["training"] != "-"})
    if not runs:
        p.error("no runs left after --training / --seed")
    agents, trainings, n_seeds = labels_present(runs)
    n_test = sum(r["scenario"] == "fixed" and r["agent"] == BASELINES[0] for r in rows)
    command = "python -m experiments.report " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    try:
        first_seeds_of({int(r["seed"]) for r in rows if r["training"] != "-"}, a.fresh_from)
    except ValueError as e:
        p.error(str(e))
    independent = None
    if a.independent_check:
        independent = (a.independent_check, read(a.independent_check))
        if not {r["seed"] for r in independent[1] if r["training"] != "-"} - {r["seed"] for r in rows}:
            p.error(f"--independent-check {a.independent_check} has no training seeds that {a.results[0]} lacks")
    inputs = provenance.inputs_line(a.results + a.add + ([a.independent_check] if independent else []),
                                    Path(a.results[0]).parent)
    print(tables_markdown(rows, agents, trainings, n_seeds, n_test, command, None, inputs=inputs,
                          fresh_from=a.fresh_from, mc_seeds=a.mc_seeds, independent=independent)[0])


if __name__ == "__main__":
    main()
