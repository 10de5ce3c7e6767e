"""Adaptation from history (decision 35): the commands that train a teacher arm and its student arm
(experiments/teacher_student.py) and write their runs as run_experiments does (actor.pt, curve.csv,
meta.json, episodes.csv), and the student's distance from its teacher.

    python -m experiments.adaptation teacher --agent CA --seeds 10 --out results/ranges/arms/CA-F-h16s16-teacher
    python -m experiments.adaptation student --teacher results/ranges/arms/CA-F-h16s16-teacher --seeds 10 \\
        --out results/ranges/arms/CA-F-h16s16-student
    python -m experiments.adaptation gap --teacher results/ranges/arms/CA-F-h16s16-teacher \\
        --student results/ranges/arms/CA-F-h16s16-student --out results/ranges/imitation_gap.json

A run with its episodes.csv is kept: the same command resumes an arm.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import checkpoints
import paper_tests
import training as trn
import uavtrack as ut
from experiments import files, merge, provenance, store
from experiments.files import RESULT_FIELDS
from experiments.store import RunDir
from experiments.teacher_student import imitation_gap, load_teacher, teacher_policy, train_student, train_teacher
from ladder.worlds import PRIVILEGED


# --------------------------------------------------------------------------- the arms' runs

def _write_run(run: RunDir, res: trn.TrainResult, agent: str, training: str, seed: int, settings: dict,
               cpu_s: float) -> None:
    run.path.mkdir(parents=True, exist_ok=True)
    files.write_csv(run.curve, [dict(zip(merge.CURVE_FIELDS, c)) for c in res.curve], merge.CURVE_FIELDS)
    files.write_json(run.meta, {
        "run": trn.run_name(agent, training, seed), "agent": agent, "training": training, "seed": seed,
        "results_version": store.RESULTS_VERSION, "commit": provenance.git_commit(), "machine": provenance.machine(),
        "settings": settings, "best_step": res.best_step, "best_val_E_cm": res.best_score,
        "updates_per_stage": res.updates_per_stage, "train_wall_s": round(res.wall_s, 1),
        "update_wall_s": round(res.update_s, 1), "train_cpu_s": round(cpu_s, 1)})
    store.save_checkpoint(run, res.actor_state, agent, training, seed, res.best_step, settings)


def teacher_settings(agent: str, steps: int, hidden: int, history: int) -> dict:
    tc = trn.TrainConfig(fidelity="ranges").with_budget(steps)
    env_cfg = replace(ut.EnvConfig(), action_history=history, state_history=history)
    import rewards as rw
    return json.loads(json.dumps({"train_cfg": asdict(tc), "reward_cfg": asdict(rw.RewardConfig()),
                                  "env_cfg": asdict(env_cfg), "bf16": False, "hidden": hidden, "batch_size": 256,
                                  "teacher": {"sees": list(PRIVILEGED), "over": "privileged_scale(ranges)"}}))


class _Progress:
    """A progress line at each validation (run_experiments.Progress's, without its rate)."""

    def __init__(self, name: str, total: int):
        self.name, self.total = name, total

    def __call__(self, step, episode, stage, phase, score, best, elapsed):
        eta = (self.total - step) * elapsed / max(step, 1)
        print(f"[{self.name}] step {step:6d}/{self.total} val E {score:6.2f} cm (best {best:6.2f}) "
              f"{elapsed / 60:4.1f} min, ETA {eta / 60:4.1f} min", flush=True)


def run_arm(kind: str, seeds: list, out: Path, **kw) -> None:
    """Train (or resume: a run with its episodes.csv is kept) and test every seed of a teacher or student arm."""
    import torch
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    for seed in seeds:
        agent, training = kw["agent"], "F"
        name = trn.run_name(agent, training, seed)
        run = RunDir(out / "runs" / name)
        if run.finished():
            print(f"[{name}] finished before: kept", flush=True)
            continue
        progress, cpu0 = _Progress(name, kw["steps"]), time.process_time()    # the CPU time: other runs share the cores
        if kind == "teacher":
            settings = teacher_settings(agent, kw["steps"], kw["hidden"], kw["history"])
            tc, reward_cfg, env_cfg, td3_cfg = checkpoints.configs(settings)
            res = train_teacher(agent, training, seed, tc, td3_cfg, env_cfg, reward_cfg, progress)
        else:
            teacher_run = Path(kw["teacher"]) / "runs" / name
            res, settings = train_student(teacher_run, seed, kw["steps"], kw["vehicles"],
                                          validate_every=kw["validate_every"], progress=progress)
        _write_run(run, res, agent, training, seed, settings, time.process_time() - cpu0)
        env_cfg = checkpoints.configs(settings)[2]
        if kind == "teacher":
            policy, seen, _, _ = teacher_policy(run.path, "nominal")
            rows = paper_tests.score(policy, paper_tests.N_TEST_EPISODES, agent, training, seed, fidelity=seen,
                                     env_cfg=env_cfg)
        else:
            a = checkpoints.load_agent(run.path)
            rows = paper_tests.score(a.policy, paper_tests.N_TEST_EPISODES, agent, training, seed, env_cfg=env_cfg)
        files.write_csv(run.episodes, rows, RESULT_FIELDS)
        print(f"[{name}] {kind} done: {res.wall_s / 60:.1f} min, selected step {res.best_step}, "
              f"val E {res.best_score:.2f} cm", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("teacher", "student"):
        q = sub.add_parser(name)
        q.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1")
        q.add_argument("--seed", type=int, nargs="+", help="explicit seeds (instead of --seeds)")
        q.add_argument("--steps", type=int, help="transitions (default: a teacher 100 000, a student 50 000)")
        q.add_argument("--out", required=True)
        if name == "teacher":
            q.add_argument("--agent", default="CA")
            q.add_argument("--hidden", type=int, default=64)
            q.add_argument("--history", type=int, default=16, help="the last K states and actions in the state")
        else:
            q.add_argument("--teacher", required=True, help="the teacher arm's folder (its runs/<run>/actor.pt)")
            q.add_argument("--vehicles", type=int, default=32)
            q.add_argument("--validate-every", type=int, default=5_000)
    g = sub.add_parser("gap", help="the student's distance from its teacher on its own states, per seed (imitation_gap)")
    g.add_argument("--teacher", required=True, help="the teacher arm's folder")
    g.add_argument("--student", required=True, help="the student arm's folder")
    g.add_argument("--out", required=True, help="the JSON file to write")
    a = p.parse_args(argv)

    def body():
        if a.cmd == "gap":
            pairs = [(run, Path(a.teacher) / "runs" / run.name) for run in sorted((Path(a.student) / "runs").glob("*"))
                     if (run / "actor.pt").exists()]
            if not pairs or not all((t / "actor.pt").exists() for _, t in pairs):
                raise files.UsageError(f"--student {a.student} and --teacher {a.teacher}: every student run needs its "
                                       "teacher's run of the same name")
            got = {run.name: imitation_gap(teacher, run) for run, teacher in pairs}
            files.write_json(Path(a.out), got)
            print(json.dumps(got, indent=1))
            return
        seeds = a.seed if a.seed is not None else list(range(a.seeds))
        a.steps = a.steps if a.steps is not None else 100_000 if a.cmd == "teacher" else 50_000
        if a.steps < 1 or not seeds or min(seeds) < 0:
            raise files.UsageError(f"--steps must be positive and seeds non-negative, got {a.steps} and {seeds}")
        kw = {"steps": a.steps}
        if a.cmd == "student":
            kw["validate_every"] = a.validate_every
        if a.cmd == "teacher":
            trn.agent_of(a.agent)
            if a.hidden < 1 or a.history < 0:
                raise files.UsageError(f"--hidden must be positive and --history non-negative, got {a.hidden}, "
                                       f"{a.history}")
            kw.update(agent=a.agent, hidden=a.hidden, history=a.history)
        else:
            teacher = Path(a.teacher)
            found = sorted((teacher / "runs").glob("*/actor.pt"))
            if not found:
                raise files.UsageError(f"--teacher {a.teacher}: no teacher runs there ({teacher}/runs/<run>/actor.pt)")
            agent = checkpoints.read_checkpoint(found[0])["agent"]
            missing = [s for s in seeds if not (teacher / "runs" / trn.run_name(agent, "F", s) / "actor.pt").exists()]
            if missing:
                raise files.UsageError(f"--teacher {a.teacher} has no teacher of seed(s) {missing}")
            if a.vehicles < 1:
                raise files.UsageError(f"--vehicles must be positive, got {a.vehicles}")
            load_teacher(found[0])                             # a folder of another kind of run is refused here
            kw.update(agent=agent, teacher=teacher, vehicles=a.vehicles)
        run_arm(a.cmd, seeds, Path(a.out), **kw)
    return files.run_command(body, errors=(checkpoints.CheckpointError, ValueError))


if __name__ == "__main__":
    sys.exit(main())
