"""The range study's summary, its second half (decision 35): the ceilings tuned in each held-out world, what
each held-out world is, the regret against the best specialist (experiments.range_regret) and the goal's
answer, the teacher and its student side by side, and reinforcement learning in a world it knows."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import baselines
import scenarios as sc
from experiments import range_regret
from experiments.range_design import (ANSWERED, ARMS, FROZEN, HELD_OUT, INSIDE, SPECIALISTS, STUDENT, TEACHER,
                                      WORLD_WORDS, in_distribution)
from experiments.range_judged import Judged, cell_median, claim_marks, scenario_wins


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
         "100 steps; `experiments.teacher_student.imitation_gap`), the rms of the teacher's action (in the action's "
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
