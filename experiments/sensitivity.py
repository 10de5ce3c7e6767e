"""The sensitivity study: which verdicts hinge on a choice that the paper's lost tables forced on us.

Each arm is a folder under results/sensitivity/ made by run_experiments.py (the commands are in the
README, "Layout and how to run the studies"), with its results.csv, tables.md, curves.csv and figures:
  baseline       the current code and the README's decisions: 8 agents, F, 5 seeds
  weights_x100   penalty weights x100 (w_p, w_v, w_a = 100, 50, 25): penalties of the bonuses' order
  stale_buffer   the multistage agents without relabelling: stored rewards keep their own stage
  exit_10_steps  the classical agents with leaving the area priced as 10 steps of the worst reward
                 instead of for ever (the classical-reward conditioning question)
  exit_price_held  the achievement agents at penalty weights x100 with --exit-price-factor 0.01: the exit
                 price held at the baseline's ratio to the success value (does the x100 arm's reversal
                 come from the exit price or from the bonus/penalty ratio?)
  pd_gains       the paper's PD replaced by a sweep of gains (omega_n, zeta): evaluation only, made here
  scale_1        the achievement agents at reward scale 1 (penalty x1): with the baseline and weights_x100
                 the 2 x 2 design of reward scale x penalty scale (experiments.design)
An arm's grid is the baseline's with the cells the arm trained replaced by the arm's own runs, so
its verdicts differ from the baseline's only through the arm's change.

    python -m experiments.sensitivity    # writes results/sensitivity/summary.md, pd_gains/ and figures/
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from experiments import files, provenance
from experiments.design import design_effects, design_rows, render_design
import rewards as rw
import paper_tests
import training as trn
import uavtrack as ut
from scenarios import SCENARIOS
from experiments.claims import Claim, paper_claims
from experiments.verdicts import Cells, judge

ARMS = {  # folder: (column title, what changed)
    "weights_x100": ("weights ×100", "w_p, w_v, w_a ×100"),
    "stale_buffer": ("stale buffer", "multistage rewards not relabelled"),
    "exit_10_steps": ("exit 10 steps", "exit pays 10 steps of the worst reward"),
    "exit_price_held": ("weights ×100, exit held", "w ×100 with the exit price at the baseline's ratio to success"),
}
OMEGAS = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)     # rad/s: natural frequency of the y-z PD loop
ZETAS = (0.5, 0.7, 1.0, 1.4)                           # damping ratio
GUESS = (1.0, 0.5)                                     # our guess at the paper's PD: Kp = Kd = 1


def pd_gains(omega: float, zeta: float) -> ut.PDGains:
    """y-z gains of a PD loop a = Kp e + Kd de/dt with natural frequency omega and damping zeta
    (Kp = omega^2, Kd = 2 zeta omega; x and yaw keep the paper-PD guess, as in baselines.tune_pd)."""
    base = ut.PDGains()
    kp, kd = omega ** 2, 2 * zeta * omega
    return ut.PDGains(kp=(base.kp[0], kp, kp), kd=(base.kd[0], kd, kd), kp_yaw=base.kp_yaw)


def with_cells_of(base: list, arm: list) -> list:
    """The baseline's rows with every (agent, training) cell that `arm` trained replaced by the arm's rows."""
    trained = {(r["agent"], r["training"]) for r in arm if r["training"] != "-"}
    return [r for r in base if (r["agent"], r["training"]) not in trained] + \
        [r for r in arm if r["training"] != "-"]


def with_pd(base: list, pd_rows: list) -> list:
    return [r for r in base if r["agent"] != "PD"] + [{**r, "agent": "PD"} for r in pd_rows]


def claim_cells(claim: Claim) -> set:
    """The (agent, training) cells a claim reads."""
    k, a = claim.kind, claim.args
    if k in ("best", "worst", "not_best"):
        return {(g, a[1]) for g in a[4]}
    keys = [a[0], a[1]] if k == "less" else list(a[0]) + list(a[1])
    return {(key[0], key[1]) for key in keys}


def verdicts(rows: list, claims: list) -> dict:
    """{claim text: Verdict} for the claims whose cells are all present."""
    cells = Cells(rows)
    out = {}
    for c in claims:
        j = judge(cells, c)
        if j is not None:
            out[c.text] = j
    return out


def pd_sweep(n_test: int) -> dict:
    """{(omega, zeta): the PD's test rows} on the same seeded test episodes as every agent."""
    return {(w, z): paper_tests.score(ut.pd_policy(pd_gains(w, z)), n_test, "PD")
            for w in OMEGAS for z in ZETAS}


def swing(curve_rows: list, after_step: int) -> dict:
    """Validation instability per agent label: the median over runs of each run's median |log(E_k+1 / E_k)|
    between consecutive validations after `after_step` (0.69 = a factor of 2 from one evaluation to the next)."""
    runs = {}
    for r in curve_rows:
        if int(r["step"]) > after_step:
            runs.setdefault(r["run"], []).append(float(r["val_E_cm"]))
    per_agent = {}
    for run, e in runs.items():
        if len(e) > 1:
            per_agent.setdefault(run.rsplit("-", 2)[0] + "-" + run.rsplit("-", 2)[1], []).append(
                float(np.median(np.abs(np.diff(np.log(e))))))
    return {k: float(np.median(v)) for k, v in per_agent.items()}


def pd_figure(sweep_errors: dict, tuned: tuple, rl_best: dict, path: Path, command: str) -> None:
    """Median error of the PD against its gains, per scenario; the guess and the tuned PD marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    from experiments import figures
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharex=True)
    for ax, scenario in zip(axes, SCENARIOS):
        for z in ZETAS:
            ax.plot(OMEGAS, [sweep_errors[(w, z)][scenario] for w in OMEGAS], marker=".", label=f"ζ = {z}")
        ax.plot(GUESS[0], sweep_errors[GUESS][scenario], "kx", ms=10, mew=2, label="our guess (Kp = Kd = 1)")
        if tuned in sweep_errors:
            ax.plot(tuned[0], sweep_errors[tuned][scenario], "k*", ms=12, label="PD-tuned")
        if scenario in rl_best:
            ax.axhline(rl_best[scenario][1], color="gray", ls="--", lw=1, label=f"best RL ({rl_best[scenario][0]})")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(OMEGAS, [f"{w:g}" for w in OMEGAS])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.ScalarFormatter())
        ax.set_title(f"{scenario} target")
        ax.set_xlabel("ω_n (rad/s)")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("PD median E, mean of y and z (cm)")
    axes[0].legend(fontsize=7)
    fig.suptitle("The paper's PD baseline against its gains (Kp = ω_n², Kd = 2ζω_n), on the test episodes")
    fig.tight_layout(rect=(0, 0.03, 1, 0.95))
    figures.save(fig, path, command)


def arm_columns(root: Path, main_grid: Path, base: list, claims: list) -> tuple:
    """({column title: {claim text: Verdict}}, {arm title: texts of the claims it touches}): the main
    grid, the baseline, and each arm of ARMS present (the baseline with the arm's cells replaced)."""
    columns = {"grid": verdicts(files.read_csv(main_grid / "results.csv"), claims)
               if (main_grid / "results.csv").exists() else {}, "baseline": verdicts(base, claims)}
    affected = {}
    for arm, (title, _) in ARMS.items():
        path = root / arm / "results.csv"
        if not path.exists():
            continue
        arm_rows = files.read_csv(path)
        trained = {(r["agent"], r["training"]) for r in arm_rows if r["training"] != "-"}
        affected[title] = {c.text for c in claims if claim_cells(c) & trained}
        columns[title] = verdicts(with_cells_of(base, arm_rows), claims)
    return columns, affected


def pd_study(root: Path, base: list, claims: list, n_test: int, command: str) -> dict:
    """The PD-gains arm: flies the sweep, writes pd_gains/results.csv and figures/pd_gains.png, and
    returns the verdicts of every claim that reads the paper's PD under each gain set, the sweep's
    errors, the baseline's best F agent per scenario and the sweep's gain set equal to PD-tuned."""
    sweep = pd_sweep(n_test)
    pd_dir = root / "pd_gains"
    pd_dir.mkdir(parents=True, exist_ok=True)
    files.write_csv(pd_dir / "results.csv", [{**r, "agent": f"PD(omega={w},zeta={z})"} for (w, z), rows in sweep.items()
                                          for r in rows], files.RESULT_FIELDS)
    pd_claims = [c for c in claims if ("PD", "F") in claim_cells(c)]
    point = lambda rows, s: float(np.median([0.5 * (float(r["E_y"]) + float(r["E_z"])) for r in rows
                                             if r["scenario"] == s]))
    cells = Cells(base)
    agents = [a for a in rw.AGENTS if any(r["agent"] == a and r["training"] == "F" for r in base)]
    tuned_rows = [r for r in base if r["agent"] == "PD-tuned"]
    out = {"n": len(sweep), "claims": pd_claims,
           "verdicts": {g: verdicts(with_pd(base, rows), pd_claims) for g, rows in sweep.items()},
           "errors": {g: {s: point(rows, s) for s in SCENARIOS} for g, rows in sweep.items()},
           "rl_best": {s: min(((a, cells.point((a, "F", s, "mean"))) for a in agents), key=lambda x: x[1])
                       for s in SCENARIOS},
           "tuned": next((g for g, rows in sweep.items() if [r["E_y"] for r in rows] == [r["E_y"] for r in tuned_rows]),
                         None),
           "tuned_E": {s: cells.point(("PD-tuned", "F", s, "mean")) for s in SCENARIOS},
           "agents": agents}
    (root / "figures").mkdir(exist_ok=True)
    pd_figure(out["errors"], out["tuned"], out["rl_best"], root / "figures" / "pd_gains.png", command)
    return out


def instability(root: Path, agents: list) -> dict:
    """Per arm with curves: {agent-F: validation swing} and the F cells' fixed-target medians."""
    arm_dirs = ["baseline"] + [a for a in ARMS if (root / a / "curves.csv").exists()]
    out = {}
    for a in arm_dirs:
        cells = Cells(files.read_csv(root / a / "results.csv"))
        out[a] = {"swing": swing(files.read_csv(root / a / "curves.csv"), trn.TrainConfig().pd_explr_stps),
                  "fixed": {ag: cells.point((ag, "F", "fixed", "mean")) for ag in agents
                            if (ag, "F", "fixed", "mean") in cells}}
    return out


def summary_inputs(root: Path, main_grid: Path) -> list:
    """The files the summary is computed from (their hashes go in its inputs line)."""
    paths = [main_grid / "results.csv"] + [root / a / f for a in ["baseline", *ARMS, "scale_1"]
                                           for f in ("results.csv", "curves.csv")]
    return [p for p in paths if p.exists()]


def summary(root: Path, main_grid: Path, n_test: int, command: str) -> str:
    """results/sensitivity/summary.md: computes (arm verdicts, the PD study, the 2 x 2 design, the
    validation instability), then renders."""
    base = files.read_csv(root / "baseline" / "results.csv")
    files.check_unique_episodes(base, root / "baseline" / "results.csv")
    claims = paper_claims()
    columns, affected = arm_columns(root, main_grid, base, claims)
    pd = pd_study(root, base, claims, n_test, command)
    design, present = design_rows(root)
    effects = design_effects(design, present) if present else None
    inst = instability(root, pd["agents"])
    inputs = provenance.inputs_line(summary_inputs(root, main_grid), root)
    return render_summary(command, root, main_grid, claims, columns, affected, pd, effects, present, inst, inputs)


def render_summary(command: str, root: Path, main_grid: Path, claims: list, columns: dict, affected: dict,
                   pd: dict, effects: dict | None, present: list, inst: dict, inputs: str) -> str:
    """The markdown of `summary` from its computed parts."""
    titles = list(columns) + ["PD gains"]
    lines = [f"# Sensitivity of the verdicts to the lost choices\n\nProduced by `{command}` from "
             f"`{root}/*/results.csv`; verdicts by the rule at the top of any `tables.md` (`verdicts.py`). "
             f"*grid*: the committed `{main_grid}/` (`--main`); *baseline*: the current code with the README's "
             "decisions; each other arm: the baseline with the cells it trained replaced by its own runs "
             "(\"·\": the claim reads none of them). **Bold**: differs from the baseline. "
             f"*PD gains*: the verdict under each of the {pd['n']} gain sets of the sweep "
             f"(ω_n ∈ {{{', '.join(map(str, OMEGAS))}}} rad/s × ζ ∈ {{{', '.join(map(str, ZETAS))}}}), "
             f"the paper's PD replaced by each in turn.\n\n{inputs}\n",
             "| claim | " + " | ".join(titles) + " |", "|---|" + "---|" * len(titles)]
    changed = {t: 0 for t in titles}
    for c in claims:
        row = []
        base_v = columns["baseline"][c.text].verdict if c.text in columns["baseline"] else "–"
        for t in columns:
            v = columns[t].get(c.text)
            if v is None:
                row.append("–")
            elif t in affected and c.text not in affected[t]:
                row.append("·")
            else:
                differs = t != "baseline" and base_v != "–" and v.verdict != base_v
                changed[t] += differs and t in affected
                row.append(f"**{v.verdict}**" if differs else v.verdict)
        if c in pd["claims"]:
            got = [pd["verdicts"][g][c.text].verdict for g in pd["verdicts"] if c.text in pd["verdicts"][g]]
            counts = {v: got.count(v) for v in dict.fromkeys(got)}
            row.append(", ".join(f"{v} {n}/{len(got)}" for v, n in counts.items()))
            changed["PD gains"] += any(v != base_v for v in got)
        else:
            row.append("·")
        lines.append(f"| {c.text}{' *(ours)*' if c.ours else ''} | " + " | ".join(row) + " |")
    lines += ["", "Verdicts that differ from the baseline, per arm (among the claims the arm touches): " +
              ", ".join(f"{t} {changed[t]}" for t in titles[2:]) + "."]
    if effects is not None:
        lines += render_design(effects, present)

    # The paper's headline number against the PD's gains.
    errors, rl_best = pd["errors"], pd["rl_best"]
    rates = {s: [100 * (e[s] - rl_best[s][1]) / e[s] for e in errors.values()] for s in SCENARIOS}
    lines += ["", "### The paper's PD against its gains", "",
              f"`pd_gains/results.csv` has the PD's test rows for each gain set; `figures/pd_gains.png` plots them. "
              "Error reduction rate of the baseline's best F agent against the PD (the paper reports up to 86 %):", "",
              "| scenario | best F agent (cm) | PD, our guess (cm) | rate vs our guess | PD over the sweep (cm) | "
              "rate over the sweep | PD-tuned (cm) |", "|---|---|---|---|---|---|---|"]
    for s in SCENARIOS:
        errs = [e[s] for e in errors.values()]
        lines.append(f"| {s} | {rl_best[s][0]} {rl_best[s][1]:.2f} | {errors[GUESS][s]:.2f} | "
                     f"{100 * (errors[GUESS][s] - rl_best[s][1]) / errors[GUESS][s]:.0f} % | "
                     f"{min(errs):.2f} – {max(errs):.2f} | {min(rates[s]):.0f} % – {max(rates[s]):.0f} % | "
                     f"{pd['tuned_E'][s]:.2f} |")

    # The classical-reward conditioning question: how much validation swings, per arm.
    lines += ["", "### Validation instability", "",
              "Median over seeds of each run's median |log(E_k+1 / E_k)| between consecutive validations in the TD3 "
              "phase (0.69 = a factor of 2 from one evaluation to the next), and the F cell's test median on the "
              "fixed target (cm):", ""]
    head = ["baseline"] + [ARMS[a][0] for a in list(inst)[1:]]
    lines += ["| agent | " + " | ".join(f"{h}: swing | {h}: fixed E" for h in head) + " |",
              "|---|" + "---|---|" * len(head)]
    for agent in pd["agents"]:
        row = []
        for a, got in inst.items():
            sw, e = got["swing"].get(f"{agent}-F"), got["fixed"].get(agent)
            row += [f"{sw:.2f}" if sw is not None else "–", f"{e:.2f}" if e is not None else "–"]
        lines.append(f"| {agent}-F | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="The sensitivity study's summary (see the module docstring).")
    p.add_argument("--root", default="results/sensitivity", help="the arms' folders (default: %(default)s)")
    p.add_argument("--main", default="results/paper", help="the committed main grid (default: %(default)s)")
    p.add_argument("--test-episodes", type=int, default=paper_tests.N_TEST_EPISODES,
                   help="test episodes per scenario (default: %(default)s)")
    a = p.parse_args(argv)
    root = Path(a.root)
    if not (root / "baseline" / "results.csv").exists():
        print(f"error: {root}/baseline/results.csv is missing: make the baseline arm first (the README's study commands)",
              file=sys.stderr)
        return 2
    command = "python -m experiments.sensitivity" + (" " + " ".join(argv if argv is not None else sys.argv[1:])).rstrip()
    md = summary(root, Path(a.main), a.test_episodes, command)
    files.atomic_write(root / "summary.md", lambda tmp: Path(tmp).write_text(md))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
