"""A tracker for a UAV known only as a range (decision 33): agents trained across the range of worlds
`ladder.ranges.RANGES["ranges"]` against a PD and a PID tuned over the same range, the PID tuned in
each world (the ceiling) and the frozen agent of the nominal world, on held-out worlds.

    python -m experiments.range_study tune                 # -> results/ranges/tuned.json (robust PD, PID; ceilings)
    python -m experiments.range_study retest WORLD ...     # -> results/ranges/worlds/<WORLD>.csv (resumable)
    python -m experiments.range_study retest WORLD --arm ARM   # one arm flown anew, its rows replaced
    python -m experiments.range_study summary              # -> results/ranges/summary.md, curves.png

The arms are run_experiments grids under results/ranges/arms/<arm>/, trained in the world "ranges"
with their own flags (experiments.range_design: `ARMS`, `arm_command`; each run's meta.json records
them); the summary is experiments.range_summary's.  The pilot that chose
the design is their seeds 0 and 1.  Nothing held out is used in training, tuning or
selection: the agents select on validation episodes drawn from the range (training.Selection), the
robust PD and PID are tuned on the validation episodes of FM (fixed and square, seed 10 000) drawn
from the range (baselines.tune_robust), the ceiling PID on the same episodes in the held-out world.
Every held-out world is flown on the paper's test episodes (32 a scenario, seeded), every policy on
the same draws (paper_tests.score_batch), and each claim is judged by the grid's rule
(experiments.verdicts.judge: hierarchical bootstrap over seeds and episodes).
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

import baselines
import checkpoints
import paper_tests
import scenarios as sc
import training as trn
import uavtrack as ut
import ladder.fidelity as fd
from experiments import files, range_summary, teacher_student
from experiments.files import RESULT_FIELDS
from experiments.range_design import (ARMS, CEILINGS, CHOSEN, EXPENSIVE, FROZEN, FROZEN_GRID, HELD_OUT, OUT, PROXY,
                                      RANGE, SPECIALISTS, TEACHER, arm_runs)


def validation_episodes() -> sc.EpisodeSet:
    """The tuners' episodes: FM's validation set (16 fixed, 16 square; seed 10 000), drawn from the range."""
    return trn.validation_set("FM", ut.EnvConfig(), trn.TrainConfig())


AXES = {"PD": ("kp", "kd"), "PID": ("kp", "ki", "kd")}


def local_search(kind: str, eps, world: str, seed: int, centre: dict) -> tuple:
    """The gains of `kind` that minimise the tuners' objective in `world`, searched on the robust tuner's grid
    (baselines.ROBUST_PD_GRID, ROBUST_PID_GRID) from `centre`: each round flies the grid's neighbours of the
    best so far (one step on every axis, corners included) not flown before, until the best is the centre of
    its neighbourhood (interior, or at the grid's edge).  Returns (gains, objective, {gains: objective}, rounds)."""
    grid = baselines.ROBUST_PD_GRID if kind == "PD" else baselines.ROBUST_PID_GRID
    axes = [tuple(float(v) for v in grid[k]) for k in AXES[kind]]
    at = [axis.index(float(centre[k])) for axis, k in zip(axes, AXES[kind])]
    flown, rounds = {}, 0
    while True:
        window = [axis[max(i - 1, 0):i + 2] for axis, i in zip(axes, at)]
        new = [c for c in itertools.product(*window) if c not in flown]
        if new:
            rounds += 1
            flown.update(zip(new, baselines.robust_objectives(kind, np.array(new), eps, world, seed).tolist()))
        best = min(itertools.product(*window), key=lambda c: flown[c])
        if [axis.index(v) for axis, v in zip(axes, best)] == at:
            return baselines.gains_of(kind, dict(zip(AXES[kind], best))), flown[best], flown, rounds
        at = [axis.index(v) for axis, v in zip(axes, best)]


def best_gains(entry: dict, kind: str) -> dict:
    """The y-z gains {kp, (ki,) kd} of a tuned.json entry."""
    return {k: entry["gains"][k][-1] for k in AXES[kind]}


def tune(out: Path = OUT, worlds=HELD_OUT) -> dict:
    """Robust PD and PID over the range, and the PD and PID ceilings of every held-out world tuned in that world
    -> tuned.json, written after each entry; an entry tuned before in its own world is kept (resumable)."""
    path = out / "tuned.json"
    eps, seed = validation_episodes(), trn.TrainConfig().validation_seed
    got = json.loads(path.read_text()) if path.exists() else {}

    def keep(key, gains, best, t0, where, search):
        got[key] = {"gains": asdict(gains), "objective_cm": round(best, 4),
                    "seconds": round(time.perf_counter() - t0, 1), "tuned_in": where, "search": search}
        out.mkdir(parents=True, exist_ok=True)
        files.write_json(path, got)
        print(f"{key}: {gains} ({best:.2f} cm, {got[key]['seconds']:.0f} s; {search})", flush=True)

    grid_words = lambda kind: (f"the robust tuner's grid, {np.prod([len(v) for v in (baselines.ROBUST_PD_GRID if kind == 'PD' else baselines.ROBUST_PID_GRID).values()])} gains")
    for kind in ("PD", "PID"):
        if got.get(f"{kind}-range", {}).get("tuned_in") != RANGE:
            t0 = time.perf_counter()
            gains, best, _ = baselines.tune_robust(kind, eps, RANGE, seed)
            keep(f"{kind}-range", gains, best, t0, RANGE, grid_words(kind))
    for world in worlds:
        for kind in ("PID", "PD"):
            key = f"{kind}-ceiling@{world}"
            if got.get(key, {}).get("tuned_in") == world:
                continue
            t0 = time.perf_counter()
            if world in PROXY:
                proxy = f"{kind}-ceiling@{PROXY[world]}"
                if got.get(proxy, {}).get("tuned_in") != PROXY[world]:
                    raise files.UsageError(f"{key} starts from {proxy}: tune {PROXY[world]} first")
                centre = best_gains(got[proxy], kind)
                gains, best, flown, rounds = local_search(kind, eps, world, seed, centre)
                search = (f"around {proxy}'s best {centre}, widened until the best is interior: {len(flown)} gains "
                          f"in {rounds} rounds")
            else:
                gains, best, _ = baselines.tune_robust(kind, eps, world, seed)
                search = grid_words(kind)
            keep(key, gains, best, t0, world, search)
    return got


def baseline_policies(world: str, out: Path = OUT, labels=("PD-range", "PID-range", *CEILINGS)) -> list:
    """(policy, label, env_cfg) of the tuned baselines `labels` flown in `world`."""
    path = out / "tuned.json"
    if not path.exists():
        raise files.UsageError(f"{path} does not exist: run `python -m experiments.range_study tune` first")
    tuned = json.loads(path.read_text())
    key = lambda label: label if label.endswith("-range") else f"{label}@{world}"
    missing = [key(label) for label in labels if key(label) not in tuned]
    if missing:
        raise files.UsageError(f"{path} has no {', '.join(missing)}: run `python -m experiments.range_study tune`")
    out_ = []
    for label in labels:
        kind = label.split("-")[0]
        gains = files.gains(ut.PDGains if kind == "PD" else baselines.PIDGains, tuned[key(label)]["gains"])
        out_.append((ut.pd_policy(gains) if kind == "PD" else baselines.PIDPolicy(gains), (label, "-", 0),
                     ut.EnvConfig()))
    return out_


def agent_policies(world: str, out: Path = OUT, arms: list | None = None) -> list:
    """(policy, (label, training, seed), env_cfg) of every arm's actors (or those of `arms`) and the frozen
    agents flown in `world`: in the expensive worlds the chosen arm's and the frozen agent's seed 14 only."""
    arms = arms if arms is not None else [CHOSEN] if world in EXPENSIVE else sorted(ARMS)
    got = []
    for arm in arms:
        if arm == TEACHER or SPECIALISTS.get(arm, world) != world:   # the teacher: teacher_rows; a specialist: its world
            continue
        for run in arm_runs(arm, out):
            a = checkpoints.load_agent(run)
            got.append((a.policy, (arm, a.training, a.seed), a.env_cfg))
    frozen = sorted((FROZEN_GRID / "runs").glob(f"{FROZEN}-s*"), key=lambda p: checkpoints.parse_run_name(p.name)[2])
    for run in frozen if world not in EXPENSIVE else [FROZEN_GRID / "runs" / f"{FROZEN}-s14"]:
        a = checkpoints.load_agent(run)
        got.append((a.policy, (f"{FROZEN}-frozen", a.training, a.seed), a.env_cfg))
    return got


def teacher_rows(world: str, n_test: int, out: Path = OUT, skip=()) -> list:
    """The teacher's rows in `world`: each seed flown alone (paper_tests.score: the rows score_batch would give
    it), shown the world's values beside its state (teacher_student.Seen); a world without perturbation processes
    of its own (the engines') is told the values of the world that stands for it (PROXY).  `skip`: seeds not flown."""
    told = fd.RUNGS[PROXY.get(world, "nominal")]
    rows = []
    for run in arm_runs(TEACHER, out):
        if checkpoints.parse_run_name(run.name)[2] in skip:
            continue
        policy, seen, env_cfg, ckpt = teacher_student.teacher_policy(run, world, told)
        rows += paper_tests.score(policy, n_test, TEACHER, ckpt["training"], int(ckpt["seed"]), fidelity=seen,
                                  env_cfg=env_cfg)
    return rows


def retest(world: str, n_test: int = paper_tests.N_TEST_EPISODES, out: Path = OUT, arm: str | None = None,
           ceilings: bool = False, new_seeds: bool = False) -> Path:
    """Every policy of `world` on its test episodes -> worlds/<world>.csv (one batch per state layout).  With
    `arm`, that arm's actors alone, with `ceilings` the ceilings alone (CEILINGS), their rows put in place of any
    they had in the file (the others are kept: every policy meets the same draws whoever flies beside it,
    paper_tests.score_batch).  With `new_seeds`, an arm's seeds already in the file keep their rows and only
    its other seeds are flown (each seed's rows are the same flown alone or beside others)."""
    if world not in HELD_OUT:
        raise files.UsageError(f"unknown held-out world {world!r}: choose from {', '.join(HELD_OUT)}")
    path = out / "worlds" / f"{world}.csv"
    if new_seeds and arm is None:
        raise files.UsageError("--new-seeds keeps an arm's flown seeds: give the arm with --arm")
    if arm in SPECIALISTS and SPECIALISTS[arm] != world:
        raise files.UsageError(f"--arm {arm}: a specialist is flown in its own world, {SPECIALISTS[arm]}, only")
    if arm is None and not ceilings:
        policies, kept = baseline_policies(world, out) + agent_policies(world, out), []
    else:
        if (arm is not None and arm not in ARMS) or not path.exists():
            raise files.UsageError(f"--arm {arm!r}: give an arm of {', '.join(ARMS)}, for a world flown before")
        policies = baseline_policies(world, out, CEILINGS) if ceilings else \
            [p for p in agent_policies(world, out, arms=[arm]) if p[1][0] == arm]
        replaced = set(CEILINGS) if ceilings else {arm}
        kept = [r for r in files.read_csv(path) if r["agent"] not in replaced or new_seeds]
    done = {int(r["seed"]) for r in kept if r["agent"] == arm}
    policies = [p for p in policies if p[1][0] != arm or p[1][2] not in done]
    rows, t0 = [], time.perf_counter()
    if arm == TEACHER or (arm is None and not ceilings and world not in EXPENSIVE and arm_runs(TEACHER, out)):
        rows += teacher_rows(world, n_test, out, skip=done)
    for cfg in dict.fromkeys(p[2] for p in policies):            # a batch per state layout, in first-seen order
        group = [p for p in policies if p[2] == cfg]
        for batch in paper_tests.score_batch([p[0] for p in group], [p[1] for p in group], n_test, fidelity=world,
                                             env_cfg=cfg):
            rows += batch
    path.parent.mkdir(parents=True, exist_ok=True)
    files.write_csv(path, kept + rows, RESULT_FIELDS)
    timing = path.with_name(f"{world}.{'ceilings' if ceilings else arm}.timing.json") if arm or ceilings else \
        path.with_suffix(".timing.json")
    flown = len(policies) + len({r["seed"] for r in rows if r["agent"] == TEACHER})     # the teacher's seeds too
    files.write_json(timing, {"n_test": n_test, "policies": flown, "seconds": round(time.perf_counter() - t0, 1)})
    print(f"{world}: {flown} policies, {time.perf_counter() - t0:.0f} s -> {path}", flush=True)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    tu = sub.add_parser("tune")
    tu.add_argument("worlds", nargs="*", help="the held-out worlds whose ceilings to tune (default: all)")
    r = sub.add_parser("retest")
    r.add_argument("worlds", nargs="+")
    r.add_argument("--n-test", type=int, default=paper_tests.N_TEST_EPISODES)
    r.add_argument("--arm", help="fly this arm's actors alone, in place of its rows (e.g. a reward arm in the "
                                 "expensive worlds, where only the design is flown by default)")
    r.add_argument("--new-seeds", action="store_true", help="with --arm: fly only the arm's seeds not in the file yet")
    r.add_argument("--ceilings", action="store_true", help="fly the ceilings (PID and PD tuned in the world) alone, "
                                                          "in place of their rows")
    sub.add_parser("summary")
    a = p.parse_args(argv)

    def body():
        import torch
        torch.set_num_threads(1)
        if a.cmd == "tune":
            bad = [w for w in a.worlds if w not in HELD_OUT]
            if bad:
                raise files.UsageError(f"unknown held-out world(s) {bad}: choose from {', '.join(HELD_OUT)}")
            tune(worlds=a.worlds or HELD_OUT)
        elif a.cmd == "retest":
            bad = [w for w in a.worlds if w not in HELD_OUT]
            if bad or a.n_test < 1:
                raise files.UsageError(f"unknown held-out world(s) {bad}: choose from {', '.join(HELD_OUT)}" if bad
                                       else f"--n-test must be positive, got {a.n_test}")
            for w in a.worlds:
                retest(w, a.n_test, arm=a.arm, ceilings=a.ceilings, new_seeds=a.new_seeds)
        else:
            print(range_summary.summary())
    return files.run_command(body)


if __name__ == "__main__":
    sys.exit(main())
