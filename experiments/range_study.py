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
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import baselines
import checkpoints
import paper_tests
import scenarios as sc
import training as trn
import uavtrack as ut
from experiments import files, range_summary
from experiments.files import RESULT_FIELDS
from experiments.range_design import (ARMS, CEILING_TUNED_IN, CHOSEN, EXPENSIVE, FROZEN, FROZEN_GRID, HELD_OUT, OUT,
                                      RANGE, arm_runs)


def validation_episodes() -> sc.EpisodeSet:
    """The tuners' episodes: FM's validation set (16 fixed, 16 square; seed 10 000), drawn from the range."""
    return trn.validation_set("FM", ut.EnvConfig(), trn.TrainConfig())


def tune(out: Path = OUT) -> dict:
    """Robust PD and PID over the range, and the ceiling PID of every held-out world -> tuned.json."""
    eps, seed, got = validation_episodes(), trn.TrainConfig().validation_seed, {}
    for kind in ("PD", "PID"):
        t0 = time.perf_counter()
        gains, best, _ = baselines.tune_robust(kind, eps, RANGE, seed)
        got[f"{kind}-range"] = {"gains": asdict(gains), "objective_cm": round(best, 4),
                                "seconds": round(time.perf_counter() - t0, 1), "tuned_in": RANGE}
        print(f"{kind}-range: {gains} (median episode error {best:.2f} cm)", flush=True)
    for world in HELD_OUT:
        where = CEILING_TUNED_IN.get(world, world)
        gains, best, _ = baselines.tune_robust("PID", eps, where, seed)
        got[f"PID-ceiling@{world}"] = {"gains": asdict(gains), "objective_cm": round(best, 4), "tuned_in": where}
        print(f"PID-ceiling@{world} (tuned in {where}): {gains} ({best:.2f} cm)", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "tuned.json", got)
    return got


def baseline_policies(world: str, out: Path = OUT) -> list:
    """(policy, label, env_cfg) of the three tuned baselines flown in `world`."""
    path = out / "tuned.json"
    if not path.exists():
        raise files.UsageError(f"{path} does not exist: run `python -m experiments.range_study tune` first")
    tuned = json.loads(path.read_text())
    pd = files.gains(ut.PDGains, tuned["PD-range"]["gains"])
    pid = files.gains(baselines.PIDGains, tuned["PID-range"]["gains"])
    ceiling = files.gains(baselines.PIDGains, tuned[f"PID-ceiling@{world}"]["gains"])
    return [(ut.pd_policy(pd), ("PD-range", "-", 0), ut.EnvConfig()),
            (baselines.PIDPolicy(pid), ("PID-range", "-", 0), ut.EnvConfig()),
            (baselines.PIDPolicy(ceiling), ("PID-ceiling", "-", 0), ut.EnvConfig())]


def agent_policies(world: str, out: Path = OUT, arms: list | None = None) -> list:
    """(policy, (label, training, seed), env_cfg) of every arm's actors (or those of `arms`) and the frozen
    agents flown in `world`: in the expensive worlds the chosen arm's and the frozen agent's seed 14 only."""
    arms = arms if arms is not None else [CHOSEN] if world in EXPENSIVE else sorted(ARMS)
    got = []
    for arm in arms:
        for run in arm_runs(arm, out):
            a = checkpoints.load_agent(run)
            got.append((a.policy, (arm, a.training, a.seed), a.env_cfg))
    frozen = sorted((FROZEN_GRID / "runs").glob(f"{FROZEN}-s*"), key=lambda p: checkpoints.parse_run_name(p.name)[2])
    for run in frozen if world not in EXPENSIVE else [FROZEN_GRID / "runs" / f"{FROZEN}-s14"]:
        a = checkpoints.load_agent(run)
        got.append((a.policy, (f"{FROZEN}-frozen", a.training, a.seed), a.env_cfg))
    return got


def retest(world: str, n_test: int = paper_tests.N_TEST_EPISODES, out: Path = OUT, arm: str | None = None) -> Path:
    """Every policy of `world` on its test episodes -> worlds/<world>.csv (one batch per state layout).  With
    `arm`, that arm's actors alone, their rows put in place of any it had in the file (the others are kept:
    every policy meets the same draws whoever flies beside it, paper_tests.score_batch)."""
    if world not in HELD_OUT:
        raise files.UsageError(f"unknown held-out world {world!r}: choose from {', '.join(HELD_OUT)}")
    path = out / "worlds" / f"{world}.csv"
    if arm is None:
        policies, kept = baseline_policies(world, out) + agent_policies(world, out), []
    else:
        if arm not in ARMS or not path.exists():
            raise files.UsageError(f"--arm {arm!r}: give an arm of {', '.join(ARMS)}, for a world flown before")
        policies = [p for p in agent_policies(world, out, arms=[arm]) if p[1][0] == arm]
        kept = [r for r in files.read_csv(path) if r["agent"] != arm]
    rows, t0 = [], time.perf_counter()
    for cfg in dict.fromkeys(p[2] for p in policies):            # a batch per state layout, in first-seen order
        group = [p for p in policies if p[2] == cfg]
        for batch in paper_tests.score_batch([p[0] for p in group], [p[1] for p in group], n_test, fidelity=world,
                                             env_cfg=cfg):
            rows += batch
    path.parent.mkdir(parents=True, exist_ok=True)
    files.write_csv(path, kept + rows, RESULT_FIELDS)
    timing = path.with_suffix(".timing.json") if arm is None else path.with_name(f"{world}.{arm}.timing.json")
    files.write_json(timing, {"n_test": n_test, "policies": len(policies), "seconds": round(time.perf_counter() - t0, 1)})
    print(f"{world}: {len(policies)} policies, {time.perf_counter() - t0:.0f} s -> {path}", flush=True)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("tune")
    r = sub.add_parser("retest")
    r.add_argument("worlds", nargs="+")
    r.add_argument("--n-test", type=int, default=paper_tests.N_TEST_EPISODES)
    r.add_argument("--arm", help="fly this arm's actors alone, in place of its rows (e.g. a reward arm in the "
                                 "expensive worlds, where only the design is flown by default)")
    sub.add_parser("summary")
    a = p.parse_args(argv)

    def body():
        import torch
        torch.set_num_threads(1)
        if a.cmd == "tune":
            tune()
        elif a.cmd == "retest":
            bad = [w for w in a.worlds if w not in HELD_OUT]
            if bad or a.n_test < 1:
                raise files.UsageError(f"unknown held-out world(s) {bad}: choose from {', '.join(HELD_OUT)}" if bad
                                       else f"--n-test must be positive, got {a.n_test}")
            for w in a.worlds:
                retest(w, a.n_test, arm=a.arm)
        else:
            print(range_summary.summary())
    return files.run_command(body)


if __name__ == "__main__":
    sys.exit(main())
