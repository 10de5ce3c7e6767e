"""The range study's summary (decision 33): results/ranges/summary.md from the committed files: the rivals,
the arms and their learning curves, the answer, the levers side by side, the rewards under the range and
the claims table per held-out world, each claim judged by the grid's rule (experiments.verdicts.judge)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import baselines
import scenarios as sc
from experiments import claims, files, provenance, range_regret, verdicts
from experiments.range_design import (ANSWERED, ARMS, CHOSEN, EXPENSIVE, FROZEN, HELD_OUT, INSIDE, OUT, ROOT,
                                      SPECIALISTS, STUDENT, TEACHER, WORLD_WORDS, arm_command, arm_runs,
                                      in_distribution)


def less_claim(a: tuple, b: tuple, scenario: str, axis: str, words: str) -> claims.Claim:
    """Ours (decision 33): "a has less error than b (`words`)" on one scenario and axis; a, b (label, training)."""
    return claims.Claim(f"{a[0]} has less {axis.upper()} error than {words} on the {scenario} test", "(ours) decision 33",
                        "less", ((*a, scenario, axis), (*b, scenario, axis)), ours=True)


def claims_of(arm: str) -> list:
    """The range agent against each rival, per scenario and axis: "`arm` has less error than ..."."""
    rivals = {"PID-range": "the PID tuned over the range", "PD-range": "the PD tuned over the range",
              "PID-ceiling": "the PID tuned in the world (the ceiling)", f"{FROZEN}-frozen": "the frozen agent"}
    out = []
    for rival, words in rivals.items():
        for scenario in sc.SCENARIOS:
            for axis in ("y", "z"):
                t = ARMS[arm][0] if arm in ARMS else "F"
                rt = "F" if rival.endswith("-frozen") else t          # the frozen agent is MLAE-F
                out.append(less_claim((arm, t), (rival, rt), scenario, axis, words))
    return out


class Judged:
    """The held-out worlds' rows (each world's file read once) and the claims judged on them, each once: one
    verdicts.Cells a world, shared by every arm (its bootstrap's draws are fixed by their purpose, not by the
    order of the calls), and one set of verdicts a world and arm."""

    def __init__(self, rows_of: dict):
        self.rows_of, self._cells, self._verdicts = rows_of, {}, {}

    def cells(self, world: str) -> verdicts.Cells:
        if world not in self._cells:
            self._cells[world] = verdicts.Cells(self.rows_of[world])
        return self._cells[world]

    def verdicts(self, world: str, arm: str) -> dict:
        """{(rival, scenario, axis): Verdict or None} of the arm's claims in the world."""
        if (world, arm) not in self._verdicts:
            cells = self.cells(world)
            self._verdicts[(world, arm)] = {(c.args[1][0], c.args[0][2], c.args[0][3]): verdicts.judge(cells, c)
                                            for c in claims_of(arm)}
        return self._verdicts[(world, arm)]


def cell_median(rows: list, label: str, scenario: str, axis: str) -> float | None:
    """The grid's cell: median over seeds of each seed's median test error (cm)."""
    per_seed = {}
    for r in rows:
        if r["agent"] == label and r["scenario"] == scenario:
            per_seed.setdefault(r["seed"], []).append(float(r[f"E_{axis}"]))
    return float(np.median([np.median(v) for v in per_seed.values()])) if per_seed else None


SYMBOL = {"holds": "H", "does not hold": "✗", "equivalent": "≈", "inconclusive": "?"}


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


def scenario_wins(v: dict, rival: str) -> list:
    """The scenarios where the claim against `rival` holds on both axes (Y and Z)."""
    return [s for s in sc.SCENARIOS if all(v[(rival, s, a)] is not None and v[(rival, s, a)].verdict == "holds"
                                           for a in ("y", "z"))]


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


def claim_marks(cells: verdicts.Cells, a: str, b: str) -> str:
    """The verdicts of "a has less error than b" (both F or baselines), fixed Y Z, square Y Z, blinking Y Z."""
    marks = []
    for s in sc.SCENARIOS:
        for ax in ("y", "z"):
            v = verdicts.judge(cells, less_claim((a, "F"), (b, "F"), s, ax, b))
            marks.append(SYMBOL[v.verdict] if v else "·")
    return " ".join(marks)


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


def ceilings_table(tuned: dict, fmt) -> list:
    """The ceilings of every held-out world: their gains, objective, the world they were tuned in and how."""
    L = ["The ceilings, the PID and the PD tuned in each held-out world by the same objective "
         "(`python -m experiments.range_study tune`; a ceiling tuned in another world than its own is marked):", "",
         "| world | PID ceiling | PD ceiling | tuned in | search |", "| --- | --- | --- | --- | --- |"]
    for w in HELD_OUT:
        pid, pd = tuned.get(f"PID-ceiling@{w}"), tuned.get(f"PD-ceiling@{w}")
        cell = lambda e: f"{fmt(e['gains'])} ({e['objective_cm']:.2f} cm)" if e else "not tuned"
        where = sorted({e["tuned_in"] for e in (pid, pd) if e})
        mark = "" if where == [w] else " (**not its own world**)"
        grid = lambda kind: int(np.prod([len(v) for v in (baselines.ROBUST_PID_GRID if kind == "PID" else
                                                           baselines.ROBUST_PD_GRID).values()]))
        search = "; ".join(dict.fromkeys(e.get("search", f"the robust tuner's grid, {grid(k)} gains")
                                         for k, e in (("PID", pid), ("PD", pd)) if e))
        L.append(f"| {w} | {cell(pid)} | {cell(pd)} | {', '.join(where)}{mark} | {search} |")
    return L + [""]


def held_out_section() -> list:
    """What each held-out world is, and which arms' training distributions hold it (their rows there are marked)."""
    L = ["## The held-out worlds", "",
         "Never used in training, tuning or selection, but by the specialists tuned or trained in them. Inside: "
         "every departure within the training range (`ladder.ranges.RANGES[\"ranges\"]`); outside: one past it.", "",
         "| world | where | what it is | arms whose training distribution holds it |", "| --- | --- | --- | --- |"]
    for w in HELD_OUT:
        holders = [a for a in ARMS if a not in SPECIALISTS and w in in_distribution(a)]
        holders += [f"{FROZEN}-frozen"] if w in in_distribution(f"{FROZEN}-frozen") else []
        L.append(f"| {w} | {'inside' if w in INSIDE else 'outside'} | {WORLD_WORDS[w]} | {', '.join(holders) or '—'} |")
    return L + [""]


def regret_section(judged: Judged, out: Path) -> list:
    """The regret table (experiments.range_regret) and the goal's answer for the student."""
    flown = {r["agent"] for rows in judged.rows_of.values() for r in rows}
    labels = [a for a in (*ANSWERED, "PID-range", "PD-range", f"{FROZEN}-frozen") if a in flown]
    others = [a for a in ARMS if a not in labels and a not in SPECIALISTS and a in flown]
    cells_of = {w: judged.cells(w) for w in judged.rows_of}
    rows = range_regret.regret_rows(cells_of, labels + others)
    range_regret.write_rows(out / "regret.csv", rows)
    L = ["## The regret: what not knowing the world costs", "",
         "Each controller's cell over the best specialist's cell in the same world and scenario (the best of the PID "
         "and the PD tuned in the world, the PID and the PD tuned over the range, and the range design trained in "
         "the world where there is one): 1 is as good as the best controller the user could have tuned had they "
         "known the world. Both axes: each episode's (E_y + E_z) / 2. Worst and geometric mean over the inside "
         "worlds the controller was flown in, leaving out those its training distribution holds; the interval of "
         "each ratio is its 2.5 and 97.5 percentiles over the grid's bootstrap (seeds and episodes resampled, "
         "paired). Every ratio, per axis too: `regret.csv` (experiments/range_regret.py).", ""]
    L += range_regret.headline(rows, labels + others) + [""]
    L += ["Both axes, every held-out world (* in the controller's training distribution; · not flown):", ""]
    L += range_regret.per_world(rows, labels) + [""]
    L += goal_lines(judged, rows)
    return L


GOAL_WORST, GOAL_WORLDS = 1.10, 8      # the goal for a student (decision 35): fixed in advance, not fitted


def lead_recovered(rows: list, base: str, by: str, worlds) -> tuple:
    """Over the cells (world of `worlds`, fixed or square, both axes) where `base` trails the best specialist: the
    specialists' lead, the sum of (base's ratio - 1), and the share of it `by` recovers, sum(base - by) / lead."""
    ratio = {(r["world"], r["scenario"], r["controller"]): float(r["ratio"]) for r in rows if r["axis"] == "mean"
             and r["scenario"] in range_regret.HEADLINE and r["world"] in worlds}
    cells = [(w, s) for (w, s, c) in ratio if c == base and ratio[(w, s, c)] > 1 and (w, s, by) in ratio]
    lead = sum(ratio[(w, s, base)] - 1 for w, s in cells)
    return lead, (sum(ratio[(w, s, base)] - ratio[(w, s, by)] for w, s in cells) / lead if lead else float("nan"))


def goal_lines(judged: Judged, rows: list) -> list:
    """Whether the student meets the goal: a worst both-axes regret <= GOAL_WORST over the inside worlds on the
    fixed and square tests, and holding against the PID ceiling on >= 2 of 3 scenarios in >= GOAL_WORLDS of the
    10 inside worlds; and how much of the specialists' lead the teacher recovers and the student keeps, over the
    inside worlds the teacher was flown in."""
    base = "CA-F-h16s16-pc"                  # the teacher without the world in its actor's input
    got = {a: range_regret.worst_and_mean(rows, a) for a in (base, TEACHER, STUDENT)}
    if None in got.values():
        return []
    flown = [w for w in INSIDE if any(r["agent"] == STUDENT for r in judged.rows_of.get(w, []))]
    wins = sum(len(scenario_wins(judged.verdicts(w, STUDENT), "PID-ceiling")) >= 2 for w in flown)
    sw, swhere, sgm, _ = got[STUDENT]
    met = sw <= GOAL_WORST and wins >= GOAL_WORLDS and len(flown) == len(INSIDE)
    common = [w for w in INSIDE if any(r["agent"] == TEACHER for r in judged.rows_of.get(w, []))]
    on = lambda a: range_regret.worst_and_mean(rows, a, worlds=common)
    (tw, twhere, tgm, _), (bw, bwhere, bgm, _), (cw, cwhere, cgm, _) = on(TEACHER), on(base), on(STUDENT)
    lead, by_teacher = lead_recovered(rows, base, TEACHER, common)
    _, by_student = lead_recovered(rows, base, STUDENT, common)
    return [f"**The goal** (a student whose worst regret over the inside worlds is at most {GOAL_WORST:.2f} on the "
            f"fixed and square tests, both axes, and which holds against the PID ceiling on at least 2 of 3 "
            f"scenarios in at least {GOAL_WORLDS} of the 10 inside worlds) **is {'met' if met else 'not met'}**: "
            f"`{STUDENT}`'s worst is {sw:.2f} ({swhere}), geometric mean {sgm:.2f}, over the {len(flown)} inside "
            f"worlds flown; it holds against the PID ceiling in {wins} of them.", "",
            f"Over the {len(common)} inside worlds the teacher was flown in ({', '.join(common)}), fixed and square, "
            f"both axes: the teacher, which sees the world, worst {tw:.2f} ({twhere}), geometric mean {tgm:.2f}; its "
            f"twin that does not (`{base}`, the same design and critic) worst {bw:.2f} ({bwhere}), geometric mean "
            f"{bgm:.2f}; the student worst {cw:.2f} ({cwhere}), geometric mean {cgm:.2f}. Where the twin trails the "
            f"best specialist, the specialists' lead (the sum of its ratios less 1) is {lead:.2f}; the teacher "
            f"recovers {100 * by_teacher:.0f} % of it and the student {100 * by_student:.0f} %.", ""]


def adaptation_section(out: Path) -> list:
    """The teacher and its student side by side: their validation errors over the range (each run's best,
    meta.json) and how far the student is from its teacher on its own states (imitation_gap.json, written
    by `python -m experiments.adaptation gap`)."""
    path = out / "imitation_gap.json"
    if not path.exists():
        return []
    gap = json.loads(path.read_text())
    best = lambda arm, run: json.loads((out / "arms" / arm / "runs" / run / "meta.json").read_text())["best_val_E_cm"]
    L = ["## The teacher and its student", "",
         "Per seed: the validation error over the range (each run's best, cm) of the teacher, which sees the world, "
         "and of its student, which sees its history; then, on the student's own states (16 episodes of the range, "
         "100 steps; `experiments.adaptation.imitation_gap`), the rms of the teacher's action (in the action's "
         "units, ±1), of the student's less the teacher's, and of the teacher's less the teacher's own when shown "
         "another episode's world values (all 14, the 8 drawn constants, the 6 per-step wind and odometry-bias "
         "values). Made by `python -m experiments.adaptation gap --teacher results/ranges/arms/"
         f"{TEACHER} --student results/ranges/arms/{STUDENT} --out results/ranges/imitation_gap.json`.", "",
         "| seed | teacher val E | student val E | teacher's action | student - teacher | another world: all | "
         "constants | wind and bias |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for run, g in gap.items():
        L.append(f"| {run} | {best(TEACHER, run):.2f} | {best(STUDENT, run):.2f} | {g['teacher']:.2f} | "
                 f"{g['student_less_teacher']:.2f} | {g['all']:.2f} | {g['constants']:.2f} | {g['wind_and_bias']:.2f} |")
    med = lambda k: float(np.median([g[k] for g in gap.values()]))
    L.append(f"| median | {np.median([best(TEACHER, r) for r in gap]):.2f} | "
             f"{np.median([best(STUDENT, r) for r in gap]):.2f} | {med('teacher'):.2f} | "
             f"{med('student_less_teacher'):.2f} | {med('all'):.2f} | {med('constants'):.2f} | "
             f"{med('wind_and_bias'):.2f} |")
    return L + [""]


def specialists_section(judged: Judged) -> list:
    """Does reinforcement learning beat the PID in a world it knows?  The range design trained in one world
    against the ceilings tuned there."""
    L = ["## Reinforcement learning in a world it knows", "",
         "The range design (CA, its last 16 states and actions, 64 units, 100 000 steps) trained in one held-out "
         "world and flown there, against the PID and the PD tuned there. Verdict cells: fixed Y Z, square Y Z, "
         "blinking Y Z of the claim \"the specialist has less error\"; errors: E_y/E_z cells (cm).", "",
         "| specialist | seeds | vs PID-ceiling | vs PD-ceiling | fixed | square | blinking |",
         "| --- | --- | --- | --- | --- | --- | --- |"]
    any_rows = False
    for arm, world in SPECIALISTS.items():
        rows = judged.rows_of.get(world, [])
        if not any(r["agent"] == arm for r in rows):
            continue
        any_rows, cells = True, judged.cells(world)
        marks = [claim_marks(cells, arm, rival) for rival in ("PID-ceiling", "PD-ceiling")]
        med = lambda label, s: "/".join(f"{cell_median(rows, label, s, a):.1f}" for a in ("y", "z"))
        seeds = len({r["seed"] for r in rows if r["agent"] == arm})
        L.append(f"| {arm} | {seeds} | " + " | ".join(marks) + " | " +
                 " | ".join(f"{med(arm, s)} vs {med('PID-ceiling', s)} vs {med('PD-ceiling', s)}"
                            for s in sc.SCENARIOS) + " |")
    return L + [""] if any_rows else []


def summary(out: Path = OUT) -> str:
    """summary.md from the committed files: the arms, the learning curves, the claims table per held-out world."""
    worlds = [w for w in HELD_OUT if (out / "worlds" / f"{w}.csv").exists()]
    rows_of = {w: files.read_csv(out / "worlds" / f"{w}.csv") for w in worlds}    # each world's rows, read once
    inputs = [Path(__file__), Path(__file__).with_name("range_design.py"), Path(__file__).with_name("range_regret.py"),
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
