"""The paper's test protocol identified from its PD: the one controller of Tables 5-7 that needs no
training is flown under every candidate reading of the test and a grid of its lost gains, and scored
against the paper's PD row (experiments.protocol_search); then every committed actor is re-tested under
the best readings, and the paper's RL cells (never used by the fit) check them out of sample.

    python -m experiments.calibration                     # search, re-test, summary
    python -m experiments.calibration --search-only       # the search alone (about a minute)
    python -m experiments.calibration --summary-only      # summary.md from the files there

Written to <out>/ (default results/calibration): the search's scenarios.csv and fit.csv, and
  retest/<protocol>.csv   every actor of the grids and the baselines under the chosen protocols
  summary.md      the best fits, the family, what the fit rules out, the out-of-sample check, the claims
"""
from __future__ import annotations

import argparse
import functools
import itertools
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

import paper_tests
import protocols as pr
import scenarios as sc
import uavtrack as ut
from experiments import claims, files, provenance, store
from experiments.protocol_search import (FAMILY, N_TEST, OPTIONS, PAPER_PD, RATIOS, RULES, SHARED, TOP_K, best_under,
                                         candidate, in_family, order_matches, parse_protocol, protocol_text,
                                         read_scenarios, scenario_options, search, shared_key)
from experiments.files import RESULT_FIELDS


# --------------------------------------------------------------------------- the re-test

GRIDS = ("results/paper20", "results/fidelity/arms/latency_100ms", "results/fidelity/arms/latency_100ms_h2",
         "results/fidelity/arms/randomised")
BATCH_RUNS = 64


def retest(protocol_names: list, out: Path, grids=GRIDS, n: int = N_TEST, log=print) -> None:
    """Every actor of `grids` and the paper's PD and the grid's tuned PD under each protocol (a name of
    protocols.PROTOCOLS): <out>/retest/<protocol>.csv, skipped when written."""
    from experiments.fidelity import actor_of, tuned_pd
    runs = [store.RunDir(p.parent) for g in grids for p in sorted((Path(g) / "runs").glob("*/actor.pt"))]
    if not runs:
        raise files.UsageError(f"no runs/*/actor.pt in {' '.join(map(str, grids))}: nothing to re-test")
    tuned = tuned_pd(Path(grids[0]))
    (out / "retest").mkdir(parents=True, exist_ok=True)
    for name in protocol_names:
        path, proto, t0 = out / "retest" / f"{name}.csv", pr.resolve(name), time.perf_counter()
        if path.exists():
            log(f"[{name}] re-tested earlier: skipped")
            continue
        rows = []
        for policy_gains, label in ((proto.pd_gains(), "PD"), (tuned, "PD-tuned")):
            rows += paper_tests.score(ut.pd_policy(policy_gains), n, label, "-", 0, protocol=proto)
        for i in range(0, len(runs), BATCH_RUNS):
            actors = [actor_of(run) for run in runs[i:i + BATCH_RUNS]]
            for cfg in sorted({a[2] for a in actors}, key=repr):
                idx = [j for j, a in enumerate(actors) if a[2] == cfg]
                for r in paper_tests.score_batch([actors[j][0] for j in idx], [actors[j][1] for j in idx], n,
                                                 env_cfg=cfg, protocol=proto):
                    rows += r
            log(f"[{name}] {min(i + BATCH_RUNS, len(runs))}/{len(runs)} actors, {time.perf_counter() - t0:.0f} s", flush=True)
        files.write_csv(path, [{"protocol": name, **r} for r in rows], ["protocol", *RESULT_FIELDS])


# --------------------------------------------------------------------------- the out-of-sample check

def kendall_tau(x: list, y: list) -> float:
    """Kendall's tau-a of two orderings of the same items (no ties expected): (concordant - discordant)
    pairs over all pairs."""
    n, s = len(x), 0
    for i in range(n):
        for j in range(i + 1, n):
            s += np.sign(x[i] - x[j]) * np.sign(y[i] - y[j])
    return float(s) / (n * (n - 1) / 2)


def tau_p_value(tau: float, n: int) -> float:
    """Two-sided exact p-value of Kendall's tau for n items without ties: the share of the n! orderings
    whose |tau| is at least |tau| (n <= 9)."""
    taus = null_taus(n)
    return sum(t >= abs(tau) - 1e-12 for t in taus) / len(taus)


@functools.cache
def null_taus(n: int) -> tuple:
    """|tau| of each of the n! orderings against the identity: tau's null distribution for n items."""
    ref = list(range(n))
    return tuple(abs(kendall_tau(ref, list(p))) for p in itertools.permutations(ref))


def rl_cells(cells) -> list:
    """(agent, training, scenario, axis, ours, paper) for the paper's 48 RL cells x 2 axes."""
    out = []
    for (agent, training, scenario), pv in claims.PAPER_TABLES.items():
        if agent == "PD":
            continue
        for i, ax in enumerate(("y", "z")):
            key = (agent, training, scenario, ax)
            if key in cells:
                out.append((agent, training, scenario, ax, cells.point(key), pv[i]))
    return out


def reduction_rates(cells) -> dict:
    """{(scenario, training): (y, z)}: the paper's error reduction rate, (PD - best RL agent) / PD."""
    import rewards as rw
    out = {}
    for scenario in sc.SCENARIOS:
        for training in ("F", "FM"):
            rates = []
            for ax in ("y", "z"):
                best = min(cells.point((a, training, scenario, ax)) for a in rw.AGENTS)
                pd = cells.point(("PD", training, scenario, ax))
                rates.append((pd - best) / pd)
            out[(scenario, training)] = tuple(rates)
    return out


def taus(cells) -> dict:
    """{(scenario, training): (tau, p)}: our ordering of the eight agents (mean cell of E_y, E_z) against the
    paper's (the mean of its two columns)."""
    import rewards as rw
    out = {}
    for scenario in sc.SCENARIOS:
        for training in ("F", "FM"):
            ours = [cells.point((a, training, scenario, "mean")) for a in rw.AGENTS]
            paper = [sum(claims.PAPER_TABLES[(a, training, scenario)]) / 2 for a in rw.AGENTS]
            t = kendall_tau(ours, paper)
            out[(scenario, training)] = (t, tau_p_value(t, len(ours)))
    return out


# --------------------------------------------------------------------------- summary.md

def family_count(rows: list) -> tuple:
    """(candidates within FAMILY on all six cells, of them ordering the scenarios as the paper does, the
    whole product's size), counted exactly from the scenario rows."""
    by = {}
    for r in rows:
        by.setdefault(shared_key(r), {}).setdefault(r["scenario"], []).append(r)
    total = fam = ordered = 0
    for per in by.values():
        total += math.prod(len(per[s]) for s in sc.SCENARIOS)
        ok = {s: [r for r in per[s] if in_family(r)] for s in sc.SCENARIOS}
        fam += math.prod(len(v) for v in ok.values())
        for combo in itertools.product(*ok.values()):
            ratios = {f"ratio_{s}_{ax}": r[f"ratio_{ax}"] for s, r in zip(sc.SCENARIOS, combo) for ax in ("y", "z")}
            ordered += order_matches(ratios)
    return fam, ordered, total


def family(rows: list) -> list:
    """Every candidate with all six cells within FAMILY, as Protocols."""
    by = {}
    for r in rows:
        if in_family(r):
            by.setdefault(shared_key(r), {}).setdefault(r["scenario"], []).append(r)
    out = []
    for key, per in by.items():
        if len(per) == len(sc.SCENARIOS):
            for combo in itertools.product(*(per[s] for s in sc.SCENARIOS)):
                out.append(candidate(dict(zip(SHARED, key)), dict(zip(sc.SCENARIOS, combo)))["_protocol"])
    return out


def ruled_out(rows: list) -> list:
    """Lines of a table: each reading's value and the best max |log ratio| any candidate with it reaches."""
    lines = ["| reading | value | best max \\|log ratio\\| | best ratio (worst cell) | within 25 %? |", "|---|---|---|---|---|"]
    fields = {k: (None, v) for k, v in SHARED.items()}
    for s in sc.SCENARIOS:
        for k, vals in OPTIONS[s].items():
            if k == "blink_jump_scale":
                fields["blink_jump_m"] = (s, tuple(tuple(x * j for j in sc.BLINK_JUMP_M) for x in vals))
            else:
                fields[k] = (s, vals)
    for k, (s, vals) in fields.items():
        for v in vals:
            keep = (lambda r, k=k, v=v: r[k] == v) if s is None else \
                (lambda r, k=k, v=v, s=s: r["scenario"] != s or r["_option"][k] == v)
            best = best_under(rows, keep)
            if best is None:
                continue
            worst = max(RATIOS, key=lambda r: abs(math.log(best[r])))
            vt = "/".join(f"{x:g}" for x in v) if isinstance(v, tuple) else v
            lines.append(f"| {k} | {vt} | {best['max_abs_log_ratio']:.3f} | {best[worst]:.2f} "
                         f"({worst.removeprefix('ratio_')}) | {'yes' if best['max_abs_log_ratio'] <= math.log(FAMILY) else '**no**'} |")
    return lines


def retest_cells(out: Path, names: list) -> dict:
    from experiments.verdicts import Cells
    return {n: Cells(files.read_csv(out / "retest" / f"{n}.csv")) for n in names if (out / "retest" / f"{n}.csv").exists()}


def machine_check(nominal_csv: Path, fidelity_nominal: Path) -> str:
    """How many rows of the nominal re-test are byte for byte the fidelity study's nominal rung (the same
    actors, episodes and world; a row differs only where the arithmetic took another instruction-set path)."""
    from experiments.fidelity import rung_rows
    if not (nominal_csv.exists() and (fidelity_nominal / "baselines.csv").exists()):
        return ""
    key = lambda r: (r["agent"], r["training"], r["seed"], r["scenario"], r["episode"])
    theirs = {key(r): [r[c] for c in RESULT_FIELDS] for r in rung_rows(fidelity_nominal)}
    ours = [r for r in files.read_csv(nominal_csv) if key(r) in theirs]
    same = sum([r[c] for c in RESULT_FIELDS] == theirs[key(r)] for r in ours)
    return (f"The nominal re-test gives {same} of the {len(ours)} rows it shares with the fidelity study's nominal "
            f"rung (results/fidelity/nominal) byte for byte ({provenance.machine()['torch_cpu_capability']} here; a row "
            "differs where its actor's arithmetic took another instruction-set path, docs/results.md, \"Machines\").")


def summary(out: Path, command: str) -> str:
    """results/calibration/summary.md: the search and its best fits, the protocols re-tested, and (with
    the nominal re-test) the out-of-sample check on the paper's RL cells and the claims under each protocol."""
    rows = read_scenarios(out / "scenarios.csv")
    fit = files.read_csv(out / "fit.csv")
    names = ["nominal", *RULES]
    cells = retest_cells(out, names)
    inputs = [out / "scenarios.csv", out / "fit.csv", *sorted((out / "retest").glob("*.csv"))]
    L = [f"# The test protocol, calibrated on the paper's PD\n",
         f"Made by `{command}` (experiments/calibration.py; the readings: protocols.py).",
         provenance.inputs_line(inputs, out), "",
         "The paper's PD row (Tables 5-7: fixed 194.8 / 208.1, square 299.6 / 318.6, blinking 63.4 / 74.1; the PD needs "
         "no training) is the calibration target; the paper's 48 RL cells are not used by the fit and check it out "
         "of sample. A ratio is ours / the paper's, our cell the median over the 32 test episodes.", ""]
    L += _search_sections(rows, fit)
    L += _retested_table(cells, names)
    if "nominal" in cells:                      # every section below sets a protocol against the nominal test
        have = [n for n in names if n in cells]
        L += _out_of_sample_sections(cells, have) + _claims_sections(out, cells, have)
    elif cells:
        L += ["", "The sections beside the nominal test need its re-test: "
              "`python -m experiments.calibration --protocols nominal`."]
    md = "\n".join(L) + "\n"
    files.atomic_write(out / "summary.md", lambda tmp: Path(tmp).write_text(md))
    return md


def _search_sections(rows: list, fit: list) -> list:
    """The search, its best fits, the family within 25 % and what the fit rules out."""
    fam, ordered, total = family_count(rows)
    n_opts = {s: len(scenario_options(s)) * (2 if s == "fixed" else 1) for s in sc.SCENARIOS}
    n_shared = math.prod(len(v) for v in SHARED.values())
    best = best_under(rows, RULES["pd_fit"])
    L = [
         "## The search", "",
         f"Shared readings: metric {', '.join(SHARED['metric'])}; error {', '.join(SHARED['error'])}; the PD's y-z gains "
         f"Kp in {SHARED['pd_kp']}, Kd in {SHARED['pd_kd']} ({n_shared} combinations). Each scenario's own: "
         + "; ".join(f"{s} {n_opts[s]} options ({', '.join(OPTIONS[s])})" for s in sc.SCENARIOS)
         + f". The product: {total} candidates; `scenarios.csv` holds every scenario option under every shared "
         f"reading ({len(rows)} rows), `fit.csv` the {len(fit)} combinations of each shared reading's {TOP_K} best options "
         "per scenario and those within 25 %, best first (the best candidate of the whole product is among them).", "",
         "## Best fits", "",
         f"The best: max |log ratio| **{best['max_abs_log_ratio']:.3f}** (every cell within "
         f"{100 * (math.exp(best['max_abs_log_ratio']) - 1):.0f} %), RMS {best['rms_log_ratio']:.3f}, scenario order "
         f"{'as the paper' if best['order_matches'] else 'not as the paper'}: `{best['protocol']}`.", "",
         "| max \\|log r\\| | RMS | fixed y | fixed z | square y | square z | blinking y | blinking z | order | text | "
         "candidates with these six ratios (first shown) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    seen = {}
    for c in fit:        # candidates whose six ratios print alike are one line
        key = tuple(f"{float(c[r]):.2f}" for r in RATIOS) + (f"{float(c['max_abs_log_ratio']):.3f}",)
        seen.setdefault(key, []).append(c)
    for key, group in list(seen.items())[:12]:
        c = group[0]
        L.append(f"| {float(c['max_abs_log_ratio']):.3f} | {float(c['rms_log_ratio']):.3f} | "
                 + " | ".join(key[:6]) + f" | {c['order_matches']} | {c['text_supported']} | "
                 f"{len(group)}: `{c['protocol']}` |")
    ties = [asdict(parse_protocol(c["protocol"])) for c in fit
            if float(c["max_abs_log_ratio"]) <= best["max_abs_log_ratio"] + 0.01]
    varied = {k: sorted({str(t[k]) for t in ties}) for k in ties[0] if len({str(t[k]) for t in ties}) > 1}
    members = family(rows)
    spans = {k: sorted({str(asdict(m)[k]) for m in members}) for k in asdict(pr.NOMINAL)} if members else {}
    L += ["", f"{len(ties)} candidates of fit.csv fit within 0.01 of the best max |log ratio|; they differ in "
          + "; ".join(f"{k} ({', '.join(v)})" for k, v in varied.items())
          + ". The PD row cannot tell these apart, and none of them is preferred here.", "",
          "## The family within 25 % on every cell", "",
          f"{fam} of the {total} candidates have all six cells within 25 % of the paper's ({ordered} of them order the "
          "scenarios as the paper: blinking least, square most, on both axes)." if fam else
          f"No candidate has all six cells within 25 %; the closest is the best fit above.", ""]
    if spans:
        L += ["The readings the family spans (every value some member holds):", "",
              "| reading | values in the family |", "|---|---|"]
        L += [f"| {k} | {', '.join(v)} |" for k, v in spans.items()]
        L += [""]
    L += [
          
          "## What the fit rules out", "",
          "Each reading's value, with the best fit any candidate holding it reaches (the rest of the readings free):", ""]
    L += ruled_out(rows)
    return L


def _retested_table(cells: dict, names: list) -> list:
    """The best candidate under each rule, with the PD's ratios under it."""
    L = []
    L += ["", "## The protocols re-tested", "",
          "The best candidate of the whole product under each rule (experiments.protocol_search.RULES), named in "
          "protocols.PROTOCOLS; every committed actor (results/paper20's 320 and the 45 of the retrained arms, in the "
          "nominal world) and the paper's and the tuned PD flown under each on 32 test episodes per scenario:", "",
          "| protocol | rule | max \\|log r\\| | fixed y | fixed z | square y | square z | blinking y | blinking z | readings |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    rule_text = {"nominal": "today's test (decisions 19-23)", "pd_fit": "the best fit",
                 "pd_fit_text": "the best the text supports", "pd_fit_sum_abs_dt": "the best accumulating |e| dt",
                 "pd_fit_offset": "the best with the nominal fixed starts"}
    for n in names:
        p = pr.PROTOCOLS[n]
        pd = [cells[n].point(("PD", "F", s, ax)) / PAPER_PD[s][i] for s in sc.SCENARIOS
              for i, ax in enumerate(("y", "z"))] if n in cells else [float("nan")] * 6
        L.append(f"| {n} | {rule_text[n]} | {max(abs(math.log(v)) for v in pd):.3f} | "
                 + " | ".join(f"{v:.2f}" for v in pd) + f" | `{protocol_text(p)}` |")
    return L


def _out_of_sample_sections(cells: dict, have: list) -> list:
    """The paper's 48 RL cells, which the fit never saw: ratios, reduction rates, Kendall's tau, every cell."""
    L = []
    L += ["", "## Out of sample: the paper's RL cells", "",
          "Our cell (median over seeds of per-seed medians, 32 episodes) over the paper's, for the 48 RL cells x 2 "
          "axes of Tables 5-7. A protocol fits them if, like the PD row, the median ratio of each scenario is within "
          "25 % and our ordering of the agents agrees with the paper's (Kendall's tau > 0) in every scenario x training:",
          "", "| protocol | median ratio | IQR of ratios | cells within 25 % | within 2x | median fixed | median square "
          "| median blinking | tau > 0 in | fits the RL cells |", "|---|---|---|---|---|---|---|---|---|---|"]
    tt = {n: taus(cells[n]) for n in have}
    for n in have:
        cs = rl_cells(cells[n])
        r = np.array([o / p for *_, o, p in cs])
        q1, q2, q3 = np.percentile(r, [25, 50, 75])
        per = {s: float(np.median([o / p for _, _, sc_, _, o, p in cs if sc_ == s])) for s in sc.SCENARIOS}
        pos = sum(t > 0 for t, _ in tt[n].values())
        fits = all(abs(math.log(v)) <= math.log(FAMILY) for v in per.values()) and pos == len(tt[n])
        L.append(f"| {n} | {q2:.2f} | {q1:.2f}-{q3:.2f} | {np.mean(np.abs(np.log(r)) <= math.log(FAMILY)):.0%} "
                 f"| {np.mean(np.abs(np.log(r)) <= math.log(2)):.0%} | " + " | ".join(f"{per[s]:.2f}" for s in sc.SCENARIOS)
                 + f" | {pos} of {len(tt[n])} | {'**yes**' if fits else 'no'} |")
    L += ["", "Error reduction rate, (PD - best RL agent) / PD, Y / Z, beside the paper's (Tables 5-6):", "",
          "| scenario, training | paper | " + " | ".join(have) + " |", "|---|---|" + "---|" * len(have)]
    rates = {n: reduction_rates(cells[n]) for n in have}
    for key in rates[have[0]]:
        paper = claims.PAPER_REDUCTION.get(key)
        L.append(f"| {key[0]}, {key[1]} | " + (" / ".join(f"{100 * v:.0f} %" for v in paper) if paper else "–") + " | "
                 + " | ".join(" / ".join(f"{100 * v:.0f} %" for v in rates[n][key]) for n in have) + " |")
    L += ["", "Kendall's tau between our ordering of the eight agents and the paper's (mean of the Y and Z cells; "
          "exact two-sided p over the 8! orderings):", "",
          "| scenario, training | " + " | ".join(have) + " |", "|---|" + "---|" * len(have)]
    for key in tt[have[0]]:
        L.append(f"| {key[0]}, {key[1]} | " + " | ".join(f"{tt[n][key][0]:+.2f} (p {tt[n][key][1]:.2f})" for n in have) + " |")
    L += ["", "Each cell beside the paper's (ours Y / Z):", "", "| cell | paper | " + " | ".join(have) + " |",
          "|---|---|" + "---|" * len(have)]
    for (agent, training, scenario), pv in claims.PAPER_TABLES.items():
        if agent == "PD" and training == "FM":
            continue
        keys = [(agent, training, scenario, ax) for ax in ("y", "z")]
        L.append(f"| {agent}{'' if agent == 'PD' else '-' + training} {scenario} | {pv[0]:.1f} / {pv[1]:.1f} | "
                 + " | ".join(" / ".join(f"{cells[n].point(k):.1f}" for k in keys) for n in have) + " |")
    return L


def _claims_sections(out: Path, cells: dict, have: list) -> list:
    """This machine against the committed rows, and every claim's verdict under each protocol."""
    from experiments.fidelity import verdict_of, verdict_table
    L = []
    L += ["", machine_check(out / "retest" / "nominal.csv", Path("results/fidelity/nominal"))]
    paper = claims.paper_claims()
    L += ["", "## The claims under each protocol", "",
          "Each claim judged by the grid's rule (experiments.verdicts.judge) on the re-tested rows of results/paper20 "
          "(20 seeds, 32 episodes); bold: not the nominal verdict. H holds, ✗ does not hold, ≈ equivalent, "
          "? inconclusive.", ""]
    L += verdict_table(paper, cells, have)
    at = {n: {c.text: verdict_of(cells[n], c) for c in paper} for n in have}
    texts = [c.text for c in paper if any(at[n][c.text] != "n/a" for n in have)]
    same = [t for t in texts if len({at[n][t] for n in have}) == 1]
    decided_same = [t for t in same if at["nominal"][t] not in ("inconclusive", "n/a")]
    L += ["", f"Protocol-robust: {len(same)} of {len(texts)} claims have the same verdict under all {len(have)} "
          f"protocols, {len(decided_same)} of them decided (holds, does not hold or equivalent)."]
    for n in have[1:]:
        changed = [t for t in texts if at[n][t] != at["nominal"][t]]
        rev = [t for t in changed if {at[n][t], at["nominal"][t]} == {"holds", "does not hold"}]
        L.append(f"- {n}: {len(changed)} verdicts differ from nominal ({len(rev)} reversed between holds and does "
                 "not hold)" + (": " + "; ".join(rev) if rev else "."))
    return L


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="results/calibration")
    p.add_argument("--protocols", nargs="+", default=["nominal", *RULES], help="protocols to re-test (protocols.PROTOCOLS)")
    p.add_argument("--grid", nargs="+", default=list(GRIDS), help="results folders whose actors to re-test")
    p.add_argument("--n-test", type=int, default=N_TEST, help="test episodes per scenario (default: %(default)s)")
    p.add_argument("--search-only", action="store_true", help="the search alone: scenarios.csv and fit.csv")
    p.add_argument("--summary-only", action="store_true", help="summary.md from the files there")
    a = p.parse_args(argv)
    try:
        for name in a.protocols:
            pr.resolve(name)
        if a.n_test < 1:
            raise ValueError(f"--n-test must be positive, got {a.n_test}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import torch
    torch.set_num_threads(1)
    out = Path(a.out)
    command = "python -m experiments.calibration " + " ".join(argv if argv is not None else sys.argv[1:])
    if not a.summary_only:
        if not (out / "fit.csv").exists():
            search(out, a.n_test)
        if a.search_only:
            return 0
        try:
            retest(a.protocols, out, a.grid, a.n_test)
        except files.UsageError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    print(summary(out, command.replace(" --summary-only", "").strip()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
