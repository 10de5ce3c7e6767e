"""The range study's summary (decision 33): results/ranges/summary.md from the committed files: the rivals,
the arms and their learning curves, the answer, the levers side by side, the rewards under the range and
the claims table per held-out world, each claim judged by the grid's rule (experiments.verdicts.judge)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import scenarios as sc
from experiments import files, provenance
from experiments.range_design import (ANSWERED, ARMS, CHOSEN, EXPENSIVE, FROZEN, HELD_OUT, INSIDE, OUT, ROOT,
                                      arm_command, arm_runs, in_distribution)
from experiments.range_judged import SYMBOL, Judged, cell_median, claim_marks, scenario_wins
from experiments.range_regret_summary import (adaptation_section, ceilings_table, held_out_section, regret_section,
                                              specialists_section)


def curves(out: Path = OUT) -> dict:
    """{arm: (steps, validation E (seeds, points))} of every arm's learning curves (runs/*/curve.csv)."""
    got = {}
    for arm_dir in sorted((out / "arms").glob("*")):
        runs = sorted(arm_dir.glob("runs/*/curve.csv"))
        series = [files.read_csv(p) for p in runs]
        if not series:
            continue
        n = min(len(s) for s in series)
        steps = np.array([int(r["step"]) for r in series[0][:n]])
        got[arm_dir.name] = (steps, np.array([[float(r["val_E_cm"]) for r in s[:n]]
                                                                         for s in series]))
    return got


def flatness(steps: np.ndarray, val: np.ndarray) -> float:
    """The change of the seeds' mean validation error over the last fifth of training, relative to its
    value there (negative: still improving): (mean over the last tenth - mean over the tenth before) / the latter."""
    t = steps[-1]
    late, before = val[:, steps > 0.9 * t].mean(), val[:, (steps > 0.8 * t) & (steps <= 0.9 * t)].mean()
    return float((late - before) / before)


def plot_curves(got: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.5))
    colours = plt.get_cmap("tab20").colors                        # one colour an arm (the default cycle has 10)
    for i, (name, (steps, val)) in enumerate(got.items()):
        ax.plot(steps / 1000, np.median(val, axis=0), color=colours[i % len(colours)],
                linestyle="--" if "-pc" in name else "-", label=f"{name} ({len(val)} seeds)")
    ax.set_xlabel("env steps (thousands)")
    ax.set_ylabel("validation E over the range, median of seeds (cm)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Learning curves in the range (python -m experiments.range_study summary)")
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)



def answer(judged: Judged, arm: str = CHOSEN) -> list:
    """The answer to the user's question, from the chosen arm's verdicts: in how many of the held-out worlds
    inside the range it beats the range-tuned PID (both axes) on at least 2 of the 3 scenarios, and the
    ceiling PID likewise; where it falls short."""
    inside = {w: r for w, r in judged.rows_of.items() if w in INSIDE}
    if not inside:
        return []
    v = {w: judged.verdicts(w, arm) for w, r in inside.items() if any(x["agent"] == arm for x in r)}
    L = [f"### {arm}", "",
         f"Does `{arm}` (one policy, trained across the range) beat the PID tuned over the same range, and the PID "
         f"tuned for each world, on worlds it never saw? The goal: on at least 2 of the 3 scenarios (both axes "
         f"holding) in every held-out world inside the range. Flown so far: {len(v)} of the {len(INSIDE)} inside "
         "worlds.", "", "| rival | worlds where the goal is met | worlds where it is not (scenarios won) |",
         "| --- | --- | --- |"]
    for rival in ("PID-range", "PD-range", "PID-ceiling", f"{FROZEN}-frozen"):
        won = {w: scenario_wins(x, rival) for w, x in v.items()}
        met = [w for w, s in won.items() if len(s) >= 2]
        short = [f"{w} ({', '.join(s) or 'none'})" for w, s in won.items() if len(s) < 2]
        L.append(f"| {rival} | {len(met)} of {len(v)}: {', '.join(met) or '—'} | {'; '.join(short) or '—'} |")
    return L + [""]


def levers(judged: Judged) -> list:
    """Every arm against the rivals in the inside worlds every arm flies (the cheap ones): in how many the goal
    is met (2 of 3 scenarios, both axes), and how many of their scenarios it wins: the levers side by side."""
    cheap = [w for w in judged.rows_of if w in INSIDE and w not in EXPENSIVE]
    if not cheap:
        return []
    rows = {w: judged.rows_of[w] for w in cheap}
    rivals = ("PID-range", "PD-range", "PID-ceiling", f"{FROZEN}-frozen")
    L = ["## The levers side by side", "",
         f"Every arm in the {len(cheap)} inside worlds every arm is flown in ({', '.join(cheap)}) that its training "
         "distribution does not hold: the worlds where it meets the goal against each rival (at least 2 of the 3 "
         "scenarios, both axes holding), and the scenarios it wins.", "",
         "| arm | seeds | " + " | ".join(f"vs {r}: worlds, scenarios" for r in rivals) + " |",
         "| --- | --- | " + " | ".join("---" for _ in rivals) + " |"]
    marked = []
    for arm in ARMS:
        if not all(any(r["agent"] == arm for r in rows[w]) for w in cheap):
            continue
        held = [w for w in cheap if w not in in_distribution(arm)]     # judged only where it never trained
        v = {w: judged.verdicts(w, arm) for w in held}
        seeds = len({r["seed"] for r in rows[cheap[0]] if r["agent"] == arm})
        cells = []
        for rival in rivals:
            won = [scenario_wins(v[w], rival) for w in held]
            cells.append(f"{sum(len(s) >= 2 for s in won)} of {len(held)}, {sum(map(len, won))} of {3 * len(held)}")
        if len(held) < len(cheap):
            marked.append(f"`{arm}` trained on {', '.join(sorted(in_distribution(arm)))} (its pick among rungs holds "
                          "them): its rows there are in its training distribution, not held out, and are not counted")
        L.append(f"| {arm} | {seeds} | " + " | ".join(cells) + " |")
    return L + [""] + ([f"{'; '.join(marked)}.", ""] if marked else [])



REWARD_PAIRS = (("CA-F-h16s16", "C-F-h16s16"), ("MLAE-F-h16s16", "C-F-h16s16"), ("MLAE-F-h16s16", "CA-F-h16s16"))


def reward_claims(judged: Judged) -> list:
    """The paper's reward lessons under the range: "achievement beats classical" (CA against C), and MLAE against
    both, judged by the grid's rule per world, scenario and axis in every world both arms fly."""
    L = ["## The rewards under the range", "",
         "Each verdict cell: fixed Y Z, square Y Z, blinking Y Z, of the claim \"the first arm has less error\".", "",
         "| world | " + " | ".join(f"{a} vs {b}" for a, b in REWARD_PAIRS) + " |",
         "| --- | " + " | ".join("---" for _ in REWARD_PAIRS) + " |"]
    any_world = False
    for world, rows in judged.rows_of.items():
        have = {r["agent"] for r in rows}
        if not all(a in have and b in have for a, b in REWARD_PAIRS):
            continue
        any_world, cells = True, judged.cells(world)
        row = []
        for a, b in REWARD_PAIRS:
            row.append(claim_marks(cells, a, b))
        L.append(f"| {world} | " + " | ".join(row) + " |")
    return L + [""] if any_world else []


def _arms_section(out: Path) -> list:
    """The arms: their settings, seeds, cost (TD3 updates, training time) and command; then the learning curves."""
    L, arms = [], [a for a in ARMS if arm_runs(a, out)]
    if arms:
        L += ["## The arms", "",
              "Each arm is 64-unit networks (`--hidden 64`) trained in its world; seeds 0 and 1 of every arm are the "
              "pilot that chose the design. UAVs x K: UAVs flown in lockstep, a TD3 update every K transitions "
              "(`--vehicles`, `--update-every`; 1 x 1 is Algorithm 1), B the minibatch. Critic: what the critics "
              "see, the state or also the drawn world (`--privileged-critic`, `ladder.worlds.PRIVILEGED`; the actor "
              "sees the state only). Training time: the median over "
              "seeds of `train_wall_s` (meta.json), one core each, two or three runs at once on this machine's two "
              "cores (`python run_experiments.py --bench`, section (e), times settings alone). The teacher's actor also sees "
              "the drawn world; the student is trained by DAgger on its own rollouts, labelled with the teacher's "
              "actions (`experiments.adaptation`): its updates are imitation steps (Adam on the squared action error), "
              "not TD3's, and its time excludes the teacher's.", "",
              "| arm | training | world | steps | UAVs x K, B | critic | updates | seeds | training time (min) "
              "| command |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for a in arms:
            metas = [json.loads((r / "meta.json").read_text()) for r in arm_runs(a, out)]
            walls = [m["train_wall_s"] for m in metas if m.get("train_wall_s") is not None]
            wall = np.median(walls) / 60 if walls else float("nan")
            tc, s = metas[0]["settings"]["train_cfg"], metas[0]["settings"]
            setting = f"{tc.get('vehicles', 1)} x {tc.get('update_every', 1)}, {s.get('batch_size', 256)}"
            critic = ("state + world (the actor's too)" if "teacher" in s else "none: imitates the teacher"
                      if "student" in s else "state + world" if tc.get("privileged_critic") else "state")
            updates = int(np.median([sum(m["updates_per_stage"]) for m in metas]))
            training, world, steps, _ = ARMS[a]
            L.append(f"| {a} | {training} | {world} | {steps} | {setting} | {critic} | {updates} | {len(metas)} | "
                     f"{wall:.1f} | `{arm_command(a)}` |")
        L.append("")
    got = curves(out)
    if got:
        plot_curves(got, out / "curves.png")
        L += ["## Learning curves", "", "![learning curves](curves.png)", "",
              "| arm | seeds | steps | final validation E (cm, median of seeds) | change over the last fifth |",
              "| --- | --- | --- | --- | --- |"]
        for name, (steps, val) in got.items():
            L.append(f"| {name} | {len(val)} | {steps[-1]} | {np.median(val[:, -1]):.2f} | "
                     f"{100 * flatness(steps, val):+.1f} % |")
        L.append("")
    return L


def _claims_section(judged: Judged) -> list:
    """Per arm, the claims table over the held-out worlds flown so far."""
    L = ["## Claims over the held-out worlds", ""]
    missing = [w for w in HELD_OUT if w not in judged.rows_of]
    for arm in sorted(ARMS):
        table, any_rows = [], False
        for world, rows in judged.rows_of.items():
            if not any(r["agent"] == arm for r in rows):
                continue
            any_rows = True
            v = judged.verdicts(world, arm)
            cells = []
            for rival in ("PID-range", "PD-range", "PID-ceiling", f"{FROZEN}-frozen"):
                cells.append(" ".join(SYMBOL[v[(rival, s, a)].verdict] if v[(rival, s, a)] else "·"
                                      for s in sc.SCENARIOS for a in ("y", "z")))
            med = lambda label, s: "/".join(f"{cell_median(rows, label, s, a):.1f}" for a in ("y", "z"))
            where = ("inside" if world in INSIDE else "outside") + \
                ("; in its training distribution" if world in in_distribution(arm) else "")
            table.append(f"| {world} ({where}) | " + " | ".join(cells) + " | " +
                         " | ".join(f"{med(arm, s)} vs {med('PID-range', s)} vs {med('PID-ceiling', s)}"
                                    for s in sc.SCENARIOS) + " |")
        if not any_rows:
            continue
        L += [f"### {arm}", "",
              "Each verdict cell: fixed Y Z, square Y Z, blinking Y Z. Errors: the arm vs PID-range vs PID-ceiling, "
              "E_y/E_z cells (median of seeds of each seed's median, cm).", "",
              "| world | vs PID-range | vs PD-range | vs PID-ceiling | vs frozen | fixed | square | blinking |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"] + table + [""]
    if missing:
        L += [f"Not yet flown: {', '.join(missing)} (`python -m experiments.range_study retest {' '.join(missing)}`).", ""]
    return L


def summary(out: Path = OUT) -> str:
    """summary.md from the committed files: the arms, the learning curves, the claims table per held-out world."""
    worlds = [w for w in HELD_OUT if (out / "worlds" / f"{w}.csv").exists()]
    rows_of = {w: files.read_csv(out / "worlds" / f"{w}.csv") for w in worlds}    # each world's rows, read once
    inputs = [Path(__file__), *(Path(__file__).with_name(f"{m}.py") for m in
                                ("range_design", "range_judged", "range_regret", "range_regret_summary")),
              ROOT / "ladder" / "ranges.py",
              out / "tuned.json"] + [p for p in [out / "imitation_gap.json"] if p.exists()] + \
        [out / "worlds" / f"{w}.csv" for w in worlds]
    L = ["# A tracker for a UAV known only as a range", "",
         provenance.inputs_line(inputs, out / "summary.md"), "",
         "Made by `python -m experiments.range_study summary` (experiments/range_summary.py; decision 33). "
         "Training distribution: `ladder.ranges.RANGES[\"ranges\"]` (docs/fidelity.md, \"Known only as a range\"). "
         "Rivals: the PD and the PID tuned over the same range on the same validation draws (PD-range, PID-range), "
         "the PID tuned in each held-out world (PID-ceiling), the frozen agent MLAE-F of results/paper20 "
         "(trained in the nominal world). Verdicts: experiments.verdicts.judge, the grid's rule; "
         "H holds (less error), ✗ does not hold, ≈ equivalent (±10 %), ? inconclusive.", ""]
    tuned = json.loads((out / "tuned.json").read_text()) if (out / "tuned.json").exists() else {}
    if tuned:
        fmt = lambda g: ", ".join(f"{k} {v[-1] if isinstance(v, list) else v}" for k, v in g.items()
                                  if k in ("kp", "ki", "kd"))
        L += ["## The rivals tuned over the range", "",
              f"PD-range: {fmt(tuned['PD-range']['gains'])} (objective: median episode error "
              f"{tuned['PD-range']['objective_cm']:.2f} cm); PID-range: {fmt(tuned['PID-range']['gains'])} "
              f"({tuned['PID-range']['objective_cm']:.2f} cm), over the 32 validation episodes each in its drawn world.", ""]
        L += ceilings_table(tuned, fmt)
    L += _arms_section(out)
    judged = Judged(rows_of)
    L += held_out_section()
    flown = lambda arm: any(r["agent"] == arm for rows in rows_of.values() for r in rows)
    L += ["## The answer", ""] + [line for arm in ANSWERED if flown(arm) for line in answer(judged, arm)]
    L += regret_section(judged, out)
    L += adaptation_section(out)
    L += specialists_section(judged)
    L += levers(judged)
    L += reward_claims(judged)
    L += _claims_section(judged)
    text = "\n".join(L)
    (out / "summary.md").write_text(text)
    return text
