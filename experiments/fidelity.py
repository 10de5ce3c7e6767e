"""The fidelity study: every actor of the given grids and the classical baselines re-tested on every
rung of the fidelity ladder (fidelity.RUNGS), and every claim judged again at each rung.

    python -m experiments.fidelity                        # results/paper20's actors, every rung
    python -m experiments.fidelity --grid results/paper20 --rungs nominal latency_100ms --out /tmp/f

For each rung: each run's selected actor (runs/<run>/actor.pt) flies the rung's test episodes
(paper_tests.score: N_TEST_EPISODES per scenario by default, the test seeds seeding the rung's
draws too, so every agent meets the same wind, bias and misses), and so do four baselines: the
paper's PD, the tuned PD of the grid (tuned in the nominal world), the PD re-tuned in the rung
(baselines.tune_pd(fidelity=), as an engineer would tune it on the real UAV) and a PID tuned in
the rung (baselines.tune_pid).
Written resumably, one file per rung x run (a finished file is skipped):
  <out>/<rung>/runs/<grid>__<run>.csv, <out>/<rung>/baselines.csv, <out>/<rung>/tuned.json
  (rows of results.csv, files.RESULT_FIELDS); a finished rung packs its run files into <out>/<rung>/runs.csv
  (experiments.pack: a leading `run` column, <grid>__<run>), and `rung_rows` reads both,
then <out>/summary.md (each claim's verdict at each rung; the baselines' and arms' cells)
and <out>/error_vs_level.png.  A run trained in another world (TrainConfig.fidelity, or
EnvConfig.action_history) is labelled agent@rung(+hK), so it never pools with the frozen agents.
"""
from __future__ import annotations

import argparse
import collections
import csv
import itertools
import sys
import time
from dataclasses import asdict
from pathlib import Path

import baselines
import checkpoints
import ladder
from ladder import detector
from ladder import fidelity as fd
import paper_tests
import rewards as rw
import uavtrack as ut
from experiments import claims, files, pack, provenance, store, verdicts
from experiments.stability import ORDERED
from experiments.files import RESULT_FIELDS
from experiments.store import RunDir

BASELINE_LABELS = (*paper_tests.BASELINES, "PD-retuned", "PID-tuned")
BATCH_RUNS = 64           # actors flown side by side (paper_tests.score_batch); a file per run is written after each batch


def actor_of(run: RunDir) -> tuple:
    """A stored run's selected actor as a policy (checkpoints.load_agent): (policy, (label, training,
    seed), its env_cfg); the label is checkpoints.arm_label's."""
    try:
        agent = checkpoints.load_agent(run.path)
    except checkpoints.CheckpointError as e:
        raise files.UsageError(str(e)) from None
    return agent.policy, (agent.agent, agent.training, agent.seed), agent.env_cfg


def spec(rung: str):
    """A rung's world (ladder.world: a fidelity.RUNGS name, or the real detector's, detector.RUNG_NAME, which
    needs the extras of requirements-real.txt); a bad name raises ValueError, a missing extra UsageError."""
    try:
        return ladder.world(rung)
    except ImportError as e:
        raise files.UsageError(str(e)) from None


def retest_runs(runs: list, rung: str, n_test: int) -> list:
    """Stored runs' selected actors flown on a rung's test episodes, side by side (paper_tests.score_batch,
    one batch per state layout): one list of results.csv rows per run, each what paper_tests.score gives."""
    actors = [actor_of(run) for run in runs]
    rows = [None] * len(runs)
    for cfg in {a[2] for a in actors}:
        idx = [i for i, a in enumerate(actors) if a[2] == cfg]
        batch = paper_tests.score_batch([actors[i][0] for i in idx], [actors[i][1] for i in idx], n_test,
                                        fidelity=spec(rung), env_cfg=cfg)
        for i, r in zip(idx, batch):
            rows[i] = r
    return rows


def baseline_rows(rung: str, n_test: int, tuned: ut.PDGains) -> tuple:
    """(rows, gains) of the four baselines on a rung: the paper's PD, the grid's tuned PD, and the PD
    and PID tuned in the rung's world without its real detector, if it has one (for detector_apriltag
    the nominal world: the gain searches would fly every gain through the detector)."""
    world = spec(rung)
    search = world.fidelity if world.detector is not None else world
    retuned, pid = baselines.tune_pd(fidelity=search), baselines.tune_pid(fidelity=search)
    policies = (ut.pd_policy(ut.PDGains()), ut.pd_policy(tuned), ut.pd_policy(retuned), baselines.PIDPolicy(pid))
    batch = paper_tests.score_batch(list(policies), [(label, "-", 0) for label in BASELINE_LABELS], n_test,
                                    fidelity=world)
    return [row for rows in batch for row in rows], {"PD-tuned": asdict(tuned), "PD-retuned": asdict(retuned), "PID-tuned": asdict(pid)}


def rung_rows(d: Path) -> list:
    """A rung's rows: its baselines' and every re-tested run's (each test episode once)."""
    rows = files.read_rows(d / "baselines.csv")
    for stem, lines in pack.rung_files(d).items():
        rows += files.checked_rows(list(csv.DictReader(ln.decode() for ln in lines)), f"{d}: the rows of {stem}",
                                   f"delete {d} and re-test the rung")
    files.check_unique_episodes(rows, d)
    return rows


def tuned_pd(grid: Path) -> ut.PDGains:
    """A grid's tuned PD (store.read_tuned_pd), or tuned anew if the grid has none."""
    tuned = store.read_tuned_pd(grid)
    return baselines.tune_pd() if tuned is None else tuned


def retest(grids: list, rungs: list, out: Path, n_test: int, runs: list | None = None) -> None:
    """Every rung x (run with an actor in `grids`) x baselines, skipping the files already written."""
    for rung in rungs:
        spec(rung)                                # a bad name or a missing extra stops before anything is flown
    found = [RunDir(p.parent) for g in grids for p in sorted((Path(g) / "runs").glob("*/actor.pt"))
             if runs is None or p.parent.name in runs]
    if not found:
        raise files.UsageError(f"no runs/*/actor.pt in {' '.join(map(str, grids))}: nothing to re-test "
                               "(train the grid first, or give --grid a results folder with actors)")
    tuned = tuned_pd(Path(grids[0]))
    for rung in rungs:
        d = out / rung
        (d / "runs").mkdir(parents=True, exist_ok=True)
        t0, done = time.perf_counter(), 0
        if not (d / "baselines.csv").exists():
            rows, gains = baseline_rows(rung, n_test, tuned)
            files.write_json(d / "tuned.json", gains)
            files.write_csv(d / "baselines.csv", rows, RESULT_FIELDS)
        earlier = pack.rung_files(d)
        todo = [(run, d / "runs" / f"{run.path.parent.parent.name}__{run.name}.csv") for run in found]
        todo = [(run, path) for run, path in todo if path.stem not in earlier]
        for i in range(0, len(todo), BATCH_RUNS):
            chunk = todo[i:i + BATCH_RUNS]
            for (run, path), rows in zip(chunk, retest_runs([run for run, _ in chunk], rung, n_test)):
                files.write_csv(path, rows, RESULT_FIELDS)
            done += len(chunk)
            print(f"[{rung}] {done}/{len(todo)} runs re-tested, {time.perf_counter() - t0:.0f} s", flush=True)
        rung_rows(d)                              # a run merged twice stops here, not in the summary
        pack.pack_rung(d)                         # the rung is finished: one file for its runs
        print(f"[{rung}] {done} run(s) re-tested, {len(found) - done} earlier, in {time.perf_counter() - t0:.1f} s",
              flush=True)


# --------------------------------------------------------------------------- summary

SHORT = {"holds": "H", "does not hold": "✗", "equivalent": "≈", "inconclusive": "?", "n/a": "–"}
ORDER_OF_COUNTS = ("holds", "does not hold", "equivalent", "inconclusive")     # a claim row's tally column
# The retrained arms' claims: the paper's central orderings and the control
# engineer's references, each for agents trained in the arm's world; and whether retraining in it helps.
ARM_PAIRS = (("MLAE", "C"), ("CA", "C"), ("MLAE", "PD"), ("MLAE", "PD-retuned"), ("MLAE", "PID-tuned"))


def verdict_of(cells: verdicts.Cells, claim) -> str:
    """A claim's verdict at one rung: the one place that reads verdicts.judge's answer."""
    judged = verdicts.judge(cells, claim)
    if judged is None:
        return "n/a"
    return judged.verdict


def arm_labels(cells: dict) -> list:
    """The retrained arms' agent labels ("X@rung[+hK]") in the rungs' Cells."""
    return sorted({k[0] for c in cells.values() for k in c.data if "@" in k[0]})


def arm_claims(labels: list) -> list:
    """Claims about the retrained arms whose agent labels ("X@rung[+hK]") are `labels`."""
    arms = sorted({a.split("@", 1)[1] for a in labels})
    out = []
    for arm in arms:
        lab = lambda a: f"{a}@{arm}" if a in rw.AGENTS else a
        pairs = [(lab(x), lab(y)) for x, y in ARM_PAIRS] + [(lab("MLAE"), "MLAE")]
        for x, y in pairs:
            for sc in paper_tests.SCENARIOS:
                out.append(claims.Claim(f"{x}-F beats {y}{'-F' if y in rw.AGENTS or '@' in y else ''} "
                                        f"on the {sc} target", "retrained arm (beyond the paper)", "less",
                                        ((x, "F", sc, "mean"), (y, "F", sc, "mean")), ours=True))
    return out


def engineer_claims() -> list:
    """The frozen agents against the baselines tuned in each rung: what a control
    engineer on the perturbed UAV would compare them with."""
    return [claims.Claim(f"{a}-F beats the {b} on the {sc} target", "a baseline tuned in the rung (beyond the paper)",
                         "less", ((a, "F", sc, "mean"), (b, "F", sc, "mean")), ours=True)
            for a in ("MLAE", "CA", "C") for b in ("PD-retuned", "PID-tuned") for sc in paper_tests.SCENARIOS]


def verdict_change(before: str, after: str) -> str:
    """What became of a verdict: same, decided (inconclusive -> decided), lost (-> inconclusive), reversed
    (holds <-> does not hold) or other."""
    if after == before:
        return "same"
    if before == "inconclusive" and after not in ("inconclusive", "n/a"):
        return "decided"
    if after == "inconclusive":
        return "lost"
    return "reversed" if {before, after} == set(ORDERED) else "other"


def survival(at: dict, rungs: list) -> list:
    """Per rung, what became of the verdicts decided in the nominal world: lines of a markdown table."""
    base = at["nominal"]
    decided = [t for t, b in base.items() if b not in ("inconclusive", "n/a")]
    lines = ["| rung | decided at nominal | same verdict | now inconclusive | reversed (holds ↔ does not hold) | "
             "other change | newly decided |", "|---|---|---|---|---|---|---|"]
    for r in rungs:
        got = collections.Counter(verdict_change(base[t], at[r][t]) for t in decided)
        new = sum(verdict_change(base[t], at[r][t]) == "decided" for t in base)
        lines.append(f"| {r} | {len(decided)} | {got['same']} | {got['lost']} | {got['reversed']} | {got['other']} | "
                     f"{new} |")
    return lines


def verdict_table(claim_list: list, cells: dict, rungs: list) -> list:
    """One row per claim, one short verdict per rung (bold where it differs from the nominal one) and
    its count of each verdict over the rungs, then the counts over the table's claim x rung cells."""
    tally = "/".join(SHORT[v] for v in ORDER_OF_COUNTS)
    lines = ["| claim | " + " | ".join(rungs) + f" | rungs {tally} |", "|---|" + "---|" * (len(rungs) + 1)]
    counts = {}
    for claim in claim_list:
        vs = [verdict_of(cells[r], claim) for r in rungs]
        if all(v == "n/a" for v in vs):
            continue
        for v in vs:
            counts[v] = counts.get(v, 0) + 1
        ref = vs[rungs.index("nominal")] if "nominal" in rungs else None
        cell = lambda v: SHORT[v] if ref is None or v == ref else f"**{SHORT[v]}**"
        lines.append(f"| {claim.text} | " + " | ".join(cell(v) for v in vs) + " | "
                     + "/".join(str(vs.count(v)) for v in ORDER_OF_COUNTS) + " |")
    lines += ["", f"Over its {sum(counts.values())} claim × rung cells: "
              + ", ".join(f"{v} {counts[v]}" for v in SHORT if v in counts) + "."]
    return lines


def cell_text(cells: verdicts.Cells, agent: str, training: str, scenario: str) -> str:
    keys = [(agent, training, scenario, ax) for ax in ("y", "z")]
    return " / ".join(f"{cells.point(k):.1f}" if k in cells else "-" for k in keys)


def summary(out: Path, rungs: list, command: str) -> str:
    """summary.md: what survives each rung, the claims at each rung (frozen agents, then the retrained
    arms), the baselines, the figure (the cells beside the paper's: experiments.calibration)."""
    cells = {r: verdicts.Cells(rung_rows(out / r)) for r in rungs if (out / r / "baselines.csv").exists()}
    rungs = list(cells)
    paper = claims.paper_claims()
    at = {r: {c.text: verdict_of(cells[r], c) for c in paper} for r in rungs}
    first = cells[rungs[0]].data if rungs else {}
    n_seeds = sorted({d.shape[0] for k, d in first.items() if k[0] not in BASELINE_LABELS})
    lines = [f"# Fidelity ladder: verdicts at each rung\n\nMade by `{command}` (experiments/fidelity.py). "
             "Rungs: fidelity.RUNGS; verdicts: experiments.verdicts.judge on each rung's rows, the rule of "
             f"the grid's tables.md. Seeds per agent: {', '.join(map(str, n_seeds))}. "
             "H holds, ✗ does not hold, ≈ equivalent, ? inconclusive; bold: not the nominal verdict.\n",
             provenance.inputs_line([p for r in rungs for p in (out / r / "baselines.csv", out / r / pack.RUNG_ROWS,
                                                                *sorted((out / r).glob("runs/*.csv"))) if p.exists()],
                                    out) + "\n",
             "## What becomes of the nominal verdicts (the paper's claims and ours, frozen agents)\n"]
    if "nominal" in at:
        lines += survival(at, rungs)
    lines += ["", "## The claims at each rung, frozen agents (trained in the nominal world)", ""]
    lines += verdict_table(paper, cells, rungs)
    lines += ["", "## Frozen agents against the PD and the PID tuned in each rung", ""]
    lines += verdict_table(engineer_claims(), cells, rungs)
    arms = arm_labels(cells)
    arm = arm_claims(arms)
    if arm:
        lines += ["", "## Retrained arms (agent@rung: trained and selected in that rung; +hK: the last K actions "
                  "in the state)", ""] + verdict_table(arm, cells, rungs)
    lines += ["", "Our cells beside the paper's Tables 5-7, and the test protocol behind them: "
              "results/calibration/summary.md (python -m experiments.calibration)."]
    lines += ["", "## Baselines and arms (E_y / E_z cells, cm)", "",
              "| agent, scenario | " + " | ".join(rungs) + " |", "|---|" + "---|" * len(rungs)]
    for b in (*BASELINE_LABELS, "C", "CA", "MLAE", *arms):
        for scenario in paper_tests.SCENARIOS:
            name = b if b in BASELINE_LABELS else f"{b}-F"
            lines.append(f"| {name}, {scenario} | " + " | ".join(cell_text(cells[r], b, "F", scenario) for r in rungs)
                         + " |")
    lines += ["", f"Figure: `error_vs_level.png` (mean E over the three scenarios, per agent family and "
              "baseline, against each perturbation's level)."]
    md = "\n".join(lines) + "\n"
    files.atomic_write(out / "summary.md", lambda tmp: Path(tmp).write_text(md))
    figure(cells, out / "error_vs_level.png", command)
    return md


FAMILIES = {f: rw.FAMILIES[f] for f in ("classical", "achievement")}     # the figure's order


def curves(cells: dict, rungs: list) -> dict:
    """{line label: mean E per rung} for the figure: each reward family (the mean of its agents' cells,
    F and FM apart), each baseline, each retrained arm; mean E = the mean of the three scenarios'
    cells of (E_y + E_z) / 2; NaN where a rung lacks a cell."""
    def mean_e(c, agent, training):
        keys = [(agent, training, s, "mean") for s in paper_tests.SCENARIOS]
        return sum(c.point(k) for k in keys) / 3 if all(k in c for k in keys) else float("nan")
    out = {}
    for family, agents in FAMILIES.items():
        for training in ("F", "FM"):
            per_agent = {a: [mean_e(cells[r], a, training) for r in rungs] for a in agents}
            have = [a for a, ys in per_agent.items() if all(y == y for y in ys)]
            label = f"{family} {training}" + ("" if len(have) == len(agents) else f" ({', '.join(have)})")
            if have:
                out[label] = [sum(per_agent[a][i] for a in have) / len(have) for i in range(len(rungs))]
    for label in (*BASELINE_LABELS, *arm_labels(cells)):
        out[label if label in BASELINE_LABELS else f"{label}-F"] = [mean_e(cells[r], label, "F") for r in rungs]
    return {k: v for k, v in out.items() if any(x == x for x in v)}


def figure(cells: dict, path: Path, command: str) -> None:
    """Mean E against the level of each perturbation (fidelity.LADDER), per family, baseline and arm."""
    from experiments.figures import plt, save
    ladders = {name: [r for r in rungs if r in cells] for name, rungs in fd.LADDER.items()}
    ladders = {k: v for k, v in ladders.items() if len(v) > 1}
    if not ladders:
        return
    cols = min(4, len(ladders))
    rows = -(-len(ladders) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.2 * rows), squeeze=False)
    arm_colour = dict(zip(sorted({a.split("@")[0] for a in arm_labels(cells)}),
                          itertools.cycle(("tab:olive", "tab:cyan", "k", "y"))))
    arm_world = dict(zip(sorted({a.split("@")[1] for a in arm_labels(cells)}),
                         itertools.cycle(zip((":", "-.", (0, (5, 1)), (0, (1, 1))), "v^sD"))))
    for ax, (name, rungs) in zip(axes.flat, ladders.items()):
        for i, (label, ys) in enumerate(curves(cells, rungs).items()):
            if "@" in label:           # a retrained arm: colour = agent, line and marker = training world
                agent, world = label.removesuffix("-F").split("@")
                ls, marker = arm_world[world]
                ax.plot(range(len(rungs)), ys, marker=marker, ms=3, ls=ls, color=arm_colour[agent], label=label)
            else:
                ax.plot(range(len(rungs)), ys, marker="o", ms=3, ls="--" if label in BASELINE_LABELS else "-",
                        color=f"C{i}", label=label)
        ax.set_xticks(range(len(rungs)), [r.replace(f"{name}_", "") for r in rungs], rotation=30, fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_yscale("log")
        ax.set_ylabel("mean E, cm", fontsize=8)
    for ax in list(axes.flat)[len(ladders):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    spare = list(axes.flat)[len(ladders):]
    (spare[0].legend(handles, labels, loc="center", fontsize=7) if spare
     else fig.legend(handles, labels, loc="lower right", fontsize=7, ncol=2))
    fig.suptitle("Error against the level of each perturbation (frozen agents by reward family; "
                 "baselines dashed; retrained arms: colour = agent, line and marker = training world)", fontsize=9)
    fig.tight_layout(rect=(0, 0.04, 1, 0.96))
    save(fig, path, command)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--grid", nargs="+", default=["results/paper20"], help="results folders whose runs/*/actor.pt to re-test (default: %(default)s)")
    p.add_argument("--rungs", nargs="+", default=list(fd.STUDY_RUNGS),
                   help=f"rungs (fidelity.RUNGS, or {detector.RUNG_NAME}: the real detector, the extras; default: fidelity.STUDY_RUNGS, every rung but the two beyond the range study's range)")
    p.add_argument("--runs", nargs="+", help="only these runs (e.g. MLAE-F-s0)")
    p.add_argument("--n-test", type=int, default=paper_tests.N_TEST_EPISODES,
                   help="test episodes per scenario (default: %(default)s)")
    p.add_argument("--out", default="results/fidelity")
    p.add_argument("--summary-only", action="store_true", help="write summary.md and the figure from the files there")
    p.add_argument("--no-summary", action="store_true",
                   help="re-test only, no summary.md (a spot re-test, one seed an agent: too few for verdicts)")
    a = p.parse_args(argv)
    out = Path(a.out)
    command = "python -m experiments.fidelity " + " ".join(argv if argv is not None else sys.argv[1:])

    def body():
        for r in a.rungs:                     # a bad name stops here; a missing extra before anything is flown
            if r != detector.RUNG_NAME:
                try:
                    ladder.world(r)
                except ImportError as e:
                    raise files.UsageError(str(e)) from None
        if a.n_test < 1:
            raise ValueError(f"--n-test must be positive, got {a.n_test}")
        import torch
        torch.set_num_threads(1)              # small matmuls: one thread is fastest, and leaves a core free
        if not a.summary_only:
            retest(a.grid, a.rungs, out, a.n_test, a.runs)
        if not a.no_summary:
            print(summary(out, a.rungs, command))
    return files.run_command(body, (ValueError,))


if __name__ == "__main__":
    sys.exit(main())
