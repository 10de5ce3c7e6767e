"""Results -> the paper's Tables 5-7, the verdict on each of its claims, and what would decide
the undecided ones (tables.md); the statistics are in verdicts.py.
"""
from __future__ import annotations

import numpy as np

import rewards as rw
from paper_tests import BASELINES
from scenarios import SCENARIOS
from training import TRAININGS, parse_run_name, run_name
from experiments.claims import paper_claims
from experiments.verdicts import FAILS, HOLDS, MARGIN, MAX_SEEDS, Cells, holm, judge, noise_views, seeds_to_decide, split_halves

TABLE_NUMBER = {"fixed": 5, "square": 6, "blinking": 7}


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

def projection_table(views: dict, n_seeds: int, n_test: int, undecided: list, margin: float = MARGIN,
                     episode_factor: int = 4) -> str:
    """`seeds_to_decide` for the inconclusive claims, with the test episodes of now and `episode_factor`
    times as many, and the count still inconclusive at more seeds."""
    lines = ["### Seeds that would decide the inconclusive claims", "",
             "Projection (`verdicts.seeds_to_decide`): the seeds per cell at which the verdict rule would just "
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
    "Verdict rule (`verdicts.py`): a claim \"A < B\" (for \"x is best\": x against the least of the others) "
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
            "test episodes" + (", with a 95 % hierarchical-bootstrap interval (`verdicts.py`)." if n_seeds > 1 else ".")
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
    runs = sorted({run_name(r["agent"], r["training"], r["seed"]) for r in rows if r["training"] != "-"})
    if not runs:
        p.error("no runs left after --training / --seed")
    agents, trainings, n_seeds = labels_present(runs)
    n_test = sum(r["scenario"] == "fixed" and r["agent"] == "PD" for r in rows)
    command = "python -m experiments.report " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    print(tables_markdown(rows, agents, trainings, n_seeds, n_test, command, None)[0])


if __name__ == "__main__":
    main()
