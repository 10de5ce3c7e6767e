"""The sensitivity study: which verdicts hinge on a choice that the paper's lost tables forced on us.

Each arm is a folder under results/sensitivity/ made by run_experiments.py (the commands are in the
README, "Sensitivity"), with its results.csv, tables.md, curves.csv and figures:
  baseline       the current code and the README's decisions: 8 agents, F and FM, 5 seeds
  weights_x100   penalty weights x100 (w_p, w_v, w_a = 100, 50, 25): penalties of the bonuses' order
  stale_buffer   the multistage agents without relabelling: stored rewards keep their own stage
  exit_10_steps  the classical agents with leaving the area priced as 10 steps of the worst reward
                 instead of for ever (the classical-reward conditioning question)
  pd_gains       the paper's PD replaced by a sweep of gains (omega_n, zeta): evaluation only, made here
An arm's grid is the baseline's with the cells the arm trained replaced by the arm's own runs, so
its verdicts differ from the baseline's only through the arm's change.

    python -m experiments.sensitivity    # writes results/sensitivity/summary.md, pd_gains/ and figures/
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from experiments import report, store
import rewards as rw
import paper_tests
import training as trn
import uavtrack as ut
from experiments.claims import Claim, paper_claims
from scenarios import SCENARIOS
from experiments.verdicts import Cells, judge

ARMS = {  # folder: (column title, what changed)
    "weights_x100": ("weights ×100", "w_p, w_v, w_a ×100"),
    "stale_buffer": ("stale buffer", "multistage rewards not relabelled"),
    "exit_10_steps": ("exit 10 steps", "exit pays 10 steps of the worst reward"),
}
OMEGAS = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)     # rad/s: natural frequency of the y-z PD loop
ZETAS = (0.5, 0.7, 1.0, 1.4)                           # damping ratio
GUESS = (1.0, 0.5)                                     # our guess at the paper's PD: Kp = Kd = 1


def pd_gains(omega: float, zeta: float) -> ut.PDGains:
    """y-z gains of a PD loop a = Kp e + Kd de/dt with natural frequency omega and damping zeta
    (Kp = omega^2, Kd = 2 zeta omega; x and yaw keep the paper-PD guess, as in tune_pd)."""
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
    """{claim text: (verdict, P)} for the claims whose cells are all present."""
    cells = Cells(rows)
    out = {}
    for c in claims:
        j = judge(cells, c)
        if j is not None:
            out[c.text] = (j[2], j[0])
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


def summary(root: Path, main_grid: Path, n_test: int, command: str) -> str:
    base = store.read_csv(root / "baseline" / "results.csv")
    store.check_unique_episodes(base, root / "baseline" / "results.csv")
    claims = paper_claims()
    columns = {"main grid": verdicts(store.read_csv(main_grid / "results.csv"), claims) if main_grid.exists() else {},
               "baseline": verdicts(base, claims)}
    affected = {}
    for arm, (title, _) in ARMS.items():
        path = root / arm / "results.csv"
        if not path.exists():
            continue
        arm_rows = store.read_csv(path)
        trained = {(r["agent"], r["training"]) for r in arm_rows if r["training"] != "-"}
        affected[title] = {c.text for c in claims if claim_cells(c) & trained}
        columns[title] = verdicts(with_cells_of(base, arm_rows), claims)

    # The PD-gains arm: every claim that reads the paper's PD, under each gain set of the sweep.
    sweep = pd_sweep(n_test)
    pd_dir = root / "pd_gains"
    pd_dir.mkdir(parents=True, exist_ok=True)
    store.write_csv(pd_dir / "results.csv", [{**r, "agent": f"PD(omega={w},zeta={z})"} for (w, z), rows in sweep.items()
                                          for r in rows], store.RESULT_FIELDS)
    pd_claims = [c for c in claims if ("PD", "F") in claim_cells(c)]
    pd_verdicts = {g: verdicts(with_pd(base, rows), pd_claims) for g, rows in sweep.items()}
    point = lambda rows, s: float(np.median([0.5 * (float(r["E_y"]) + float(r["E_z"])) for r in rows
                                             if r["scenario"] == s]))
    sweep_errors = {g: {s: point(rows, s) for s in SCENARIOS} for g, rows in sweep.items()}

    cells = Cells(base)
    agents = [a for a in rw.AGENTS if any(r["agent"] == a and r["training"] == "F" for r in base)]
    rl_best = {s: min(((a, cells.point((a, "F", s, "mean"))) for a in agents), key=lambda x: x[1])
               for s in SCENARIOS}
    tuned_rows = [r for r in base if r["agent"] == "PD-tuned"]
    tuned = next((g for g, rows in sweep.items() if [r["E_y"] for r in rows] == [r["E_y"] for r in tuned_rows]), None)
    (root / "figures").mkdir(exist_ok=True)
    pd_figure(sweep_errors, tuned, rl_best, root / "figures" / "pd_gains.png", command)

    titles = list(columns) + ["PD gains"]
    lines = [f"# Sensitivity of the verdicts to the lost choices\n\nProduced by `{command}` from "
             f"`{root}/*/results.csv`; verdicts by the rule at the top of any `tables.md` (`verdicts.py`). "
             "*main grid*: the committed `results/paper/` (made by older code: see the README); *baseline*: the "
             "current code with the README's decisions; each other arm: the baseline with the cells it trained "
             "replaced by its own runs (\"·\": the claim reads none of them). **Bold**: differs from the baseline. "
             f"*PD gains*: the verdict under each of the {len(sweep)} gain sets of the sweep "
             f"(ω_n ∈ {{{', '.join(map(str, OMEGAS))}}} rad/s × ζ ∈ {{{', '.join(map(str, ZETAS))}}}), "
             "the paper's PD replaced by each in turn.\n",
             "| claim | " + " | ".join(titles) + " |", "|---|" + "---|" * len(titles)]
    changed = {t: 0 for t in titles}
    for c in claims:
        row = []
        base_v = columns["baseline"].get(c.text, ("–",))[0]
        for t in list(columns):
            v = columns[t].get(c.text)
            if v is None:
                row.append("–")
            elif t in affected and c.text not in affected[t]:
                row.append("·")
            else:
                differs = t != "baseline" and base_v != "–" and v[0] != base_v
                changed[t] += differs and t in affected
                row.append(f"**{v[0]}**" if differs else v[0])
        if c in pd_claims:
            got = [pd_verdicts[g][c.text][0] for g in sweep if c.text in pd_verdicts[g]]
            counts = {v: got.count(v) for v in dict.fromkeys(got)}
            row.append(", ".join(f"{v} {n}/{len(got)}" for v, n in counts.items()))
            changed["PD gains"] += any(v != base_v for v in got)
        else:
            row.append("·")
        lines.append(f"| {c.text}{' *(ours)*' if c.ours else ''} | " + " | ".join(row) + " |")
    lines += ["", "Verdicts that differ from the baseline, per arm (among the claims the arm touches): " +
              ", ".join(f"{t} {changed[t]}" for t in titles[2:]) + "."]

    # The paper's headline number against the PD's gains.
    rates = {s: [100 * (e[s] - rl_best[s][1]) / e[s] for e in sweep_errors.values()] for s in SCENARIOS}
    lines += ["", "### The paper's PD against its gains", "",
              f"`pd_gains/results.csv` has the PD's test rows for each gain set; `figures/pd_gains.png` plots them. "
              "Error reduction rate of the baseline's best F agent against the PD (the paper reports up to 86 %):", "",
              "| scenario | best F agent (cm) | PD, our guess (cm) | rate vs our guess | PD over the sweep (cm) | "
              "rate over the sweep | PD-tuned (cm) |", "|---|---|---|---|---|---|---|"]
    for s in SCENARIOS:
        errs = [e[s] for e in sweep_errors.values()]
        tuned_e = cells.point(("PD-tuned", "F", s, "mean"))
        lines.append(f"| {s} | {rl_best[s][0]} {rl_best[s][1]:.2f} | {sweep_errors[GUESS][s]:.2f} | "
                     f"{100 * (sweep_errors[GUESS][s] - rl_best[s][1]) / sweep_errors[GUESS][s]:.0f} % | "
                     f"{min(errs):.2f} – {max(errs):.2f} | {min(rates[s]):.0f} % – {max(rates[s]):.0f} % | {tuned_e:.2f} |")

    # The classical-reward conditioning question: how much validation swings, per arm.
    lines += ["", "### Validation instability", "",
              "Median over seeds of each run's median |log(E_k+1 / E_k)| between consecutive validations in the TD3 "
              "phase (0.69 = a factor of 2 from one evaluation to the next), and the F cell's test median on the "
              "fixed target (cm):", ""]
    arm_dirs = ["baseline"] + [a for a in ARMS if (root / a / "curves.csv").exists()]
    head = ["baseline"] + [ARMS[a][0] for a in arm_dirs[1:]]
    lines += ["| agent | " + " | ".join(f"{h}: swing | {h}: fixed E" for h in head) + " |",
              "|---|" + "---|---|" * len(head)]
    swings = {a: swing(store.read_csv(root / a / "curves.csv"), trn.TrainConfig().pd_explr_stps) for a in arm_dirs}
    arm_cells = {a: Cells(store.read_csv(root / a / "results.csv")) for a in arm_dirs}
    for agent in agents:
        row = []
        for a in arm_dirs:
            key = (agent, "F", "fixed", "mean")
            sw = swings[a].get(f"{agent}-F")
            row += [f"{sw:.2f}" if sw is not None else "–",
                    f"{arm_cells[a].point(key):.2f}" if key in arm_cells[a] else "–"]
        lines.append(f"| {agent}-F | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="The sensitivity study's summary (see the module docstring).")
    p.add_argument("--root", default="results/sensitivity", help="the arms' folders (default: %(default)s)")
    p.add_argument("--main", default="results/paper", help="the committed main grid (default: %(default)s)")
    p.add_argument("--test-episodes", type=int, default=32, help="test episodes per scenario (default: 32)")
    a = p.parse_args(argv)
    root = Path(a.root)
    if not (root / "baseline" / "results.csv").exists():
        print(f"error: {root}/baseline/results.csv is missing: make the baseline arm first (README, Sensitivity)",
              file=sys.stderr)
        return 2
    command = "python -m experiments.sensitivity" + (" " + " ".join(argv if argv is not None else sys.argv[1:])).rstrip()
    md = summary(root, Path(a.main), a.test_episodes, command)
    store.atomic_write(root / "summary.md", lambda tmp: Path(tmp).write_text(md))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
