"""Command line: train the paper's agents, test them and the PD baselines, write
results.csv, tables.md, figures/ and runs/ under --out.

    python run_experiments.py --agent MLAE            # the main job (F and FM)
    python run_experiments.py --agent all --seeds 5   # the whole grid
    python run_experiments.py --quick                 # smoke run, same code path
    python run_experiments.py --bench                 # performance benchmark

Each run (agent x training x seed) writes only its own folder under
runs/; a run whose folder holds its test results is finished and skipped
on rerun, so an interrupted command resumes at run granularity (an
unfinished run restarts from zero).  Every file is written to a temporary
name and renamed, so no half-written file is ever read as complete.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace
from pathlib import Path

import ladder
import baselines
import checkpoints
import paper_tests
import protocols as pr
import rewards as rw
import training as trn
from td3 import TD3Config
import uavtrack as ut
from experiments import files, merge, pack, provenance, store
from experiments.files import RESULT_FIELDS, UsageError
from experiments.store import RunDir

QUICK = trn.TrainConfig(total_steps=600, pd_explr_stps=200, validate_every=200, n_validation=4)


# --------------------------------------------------------------------------- one run

def train_and_test(job: dict) -> dict:
    """Worker: Algorithm 1 for one run, then the tests; writes runs/<run>/ (experiments.store)."""
    import torch
    torch.set_num_threads(1)                  # one thread per process; processes go across cores
    torch.use_deterministic_algorithms(True)
    run = RunDir(job["run_dir"])
    run.path.mkdir(parents=True, exist_ok=True)
    run.remove_temporaries()                  # left by a run that was killed: it restarts from zero
    settings = job["settings"]
    tc, reward_cfg, env_cfg, td3_cfg = checkpoints.configs(settings)
    name = trn.run_name(job["agent"], job["training"], job["seed"])
    t_start = time.perf_counter()
    if run.actor.exists():
        # Trained earlier (killed while testing, a committed actor, or --checkpoints-from): test it again.
        ckpt = run.load_checkpoint(settings)
        actor_state, note = ckpt["actor"], f"tested the checkpoint of step {ckpt['best_step']}"
    else:
        result = trn.train(job["agent"], job["training"], job["seed"], tc, td3_cfg, env_cfg, reward_cfg,
                           progress=Progress(name, tc.total_steps), world=train_world(settings))
        files.write_csv(run.curve, [dict(zip(merge.CURVE_FIELDS, c)) for c in result.curve], merge.CURVE_FIELDS)
        files.write_json(run.meta, {
            "run": name, "agent": job["agent"], "training": job["training"], "seed": job["seed"],
            "results_version": store.RESULTS_VERSION, "commit": provenance.git_commit(),
            "machine": provenance.machine(), "settings": settings,
            "best_step": result.best_step, "best_val_E_cm": result.best_score,
            "updates_per_stage": result.updates_per_stage, "train_wall_s": round(result.wall_s, 1)})
        store.save_checkpoint(run, result.actor_state, job["agent"], job["training"], job["seed"],
                              result.best_step, settings)
        actor_state = result.actor_state
        note = (f"trained {result.wall_s / 60:.1f} min, selected step {result.best_step}, "
                f"val E {result.best_score:.2f} cm")
    policy = trn.actor_policy(checkpoints.load_actor(actor_state, td3_cfg, env_cfg))
    rows = paper_tests.score(policy, job["n_test"], job["agent"], job["training"], job["seed"], env_cfg=env_cfg,
                             protocol=job["protocol"])
    if job["protocol"] != "nominal":                  # meta.json names the test protocol of episodes.csv
        files.write_json(run.meta, {**run.read_meta(), "test_protocol": job["protocol"]})
    files.write_csv(run.episodes, rows, RESULT_FIELDS)    # last: its presence marks the run finished
    wall = time.perf_counter() - t_start
    print(f"[{name}] done in {wall / 60:.1f} min ({note})", flush=True)
    return {"name": name, "wall_s": wall}


def train_world(settings: dict) -> ladder.World:
    """The world a run trains in: the range it records (read from a range file when the command started,
    settings "train_range"), else the world its TrainConfig.fidelity names."""
    name = settings["train_cfg"]["fidelity"]
    if "train_range" in settings:
        return ladder.World(ladder.range_file.from_dict(settings["train_range"], f"the range of {name}"), name)
    return ladder.world(name)


class Progress:
    """A training run's progress line at each validation, with its rate over the last interval
    (the PD exploration phase runs much faster than TD3's) and the time left."""

    def __init__(self, name: str, total: int):
        self.name, self.total, self.step, self.elapsed = name, total, 0, 0.0

    def __call__(self, step, episode, stage, phase, score, best, elapsed):
        rate = (step - self.step) / max(elapsed - self.elapsed, 1e-9)
        self.step, self.elapsed = step, elapsed
        eta = (self.total - step) / max(rate, 1e-9)
        print(f"[{self.name}] phase {phase} stage {stage} episode {episode:4d} step {step:6d}/{self.total} "
              f"{rate:5.0f} steps/s  val E {score:6.2f} cm (best {best:6.2f})  ETA {eta / 60:4.1f} min",
              flush=True)


def fly_baselines(base: RunDir, n_test: int, protocol: str = "nominal") -> None:
    """The paper's PD (with the test protocol's gains for it) and the tuned classical baseline
    (paper_tests.BASELINES), on the same test episodes as every agent: reused if stored (and made
    alike), else flown and stored."""
    if base.finished():
        store.check_baselines(base, n_test, protocol)
        return
    base.path.mkdir(parents=True, exist_ok=True)
    tuned = baselines.tune_pd()
    rows = []
    for label, gains in zip(paper_tests.BASELINES, (pr.resolve(protocol).pd_gains(), tuned)):
        rows += paper_tests.score(ut.pd_policy(gains), n_test, label, "-", 0, protocol=protocol)
    files.write_json(base.path / "tuned_pd.json", asdict(tuned))
    files.write_json(base.meta, {"results_version": store.RESULTS_VERSION, "commit": provenance.git_commit(),
                                 "machine": provenance.machine(), "n_test": n_test, "tuned_pd": asdict(tuned),
                                 **({} if protocol == "nominal" else {"test_protocol": protocol})})
    files.write_csv(base.episodes, rows, RESULT_FIELDS)


def run_settings(a: argparse.Namespace, tc: trn.TrainConfig) -> dict:
    """Everything that decides what a run produces besides its agent, training and seed (JSON-normal)."""
    base = rw.RewardConfig()
    reward_cfg = replace(base, reward_scale=a.reward_scale, w_p=base.w_p * a.penalty_scale,
                         w0_v=base.w0_v * a.penalty_scale, w0_a=base.w0_a * a.penalty_scale,
                         exit_price_factor=a.exit_price_factor)
    env_cfg = replace(ut.EnvConfig(), exit_horizon_steps=a.exit_horizon, action_history=a.action_history,
                      state_history=a.state_history)
    tc = replace(tc, relabel_buffer=not a.stale_buffer, fidelity=a.train_fidelity, vehicles=a.vehicles,
                 update_every=a.update_every, privileged_critic=a.privileged_critic)
    rng = ({"train_range": ladder.range_file.as_dict(ladder.range_file.read(a.train_fidelity))}
           if ladder.range_file.is_range_file(a.train_fidelity) else {})     # a range file: the range read, recorded
    return json.loads(json.dumps({"train_cfg": asdict(tc), "reward_cfg": asdict(reward_cfg), "env_cfg": asdict(env_cfg),
                                  "bf16": a.bf16, "hidden": a.hidden, "batch_size": a.batch_size, **rng}))


# --------------------------------------------------------------------------- command line

def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agent", nargs="+", default=["MLAE"],
                   help="Table 4 labels (C CE CA CAE ML MLE MLA MLAE) or 'all' (default: MLAE)")
    p.add_argument("--training", nargs="+", default=list(trn.TRAININGS), help="F and/or FM (default: both)")
    p.add_argument("--seeds", type=int, default=1, help="train seeds 0..N-1 (default: 1)")
    p.add_argument("--seed", type=int, nargs="+", help="explicit train seeds (instead of --seeds)")
    p.add_argument("--steps", type=int, help=f"env steps per training run (default: {trn.TrainConfig().total_steps})")
    p.add_argument("--reward-scale", type=float, default=rw.RewardConfig().reward_scale,
                   help="uniform reward scale for every agent (default: %(default)s; see docs/decisions.md)")
    p.add_argument("--penalty-scale", type=float, default=1.0,
                   help="multiply the penalty weights w_p, w_v, w_a (sensitivity study; default: %(default)s)")
    p.add_argument("--exit-price-factor", type=float, default=1.0,
                   help="multiply the exit return (e.g. 0.01 with --penalty-scale 100: the exit price at the "
                        "baseline's ratio to the success value; default: 1)")
    p.add_argument("--stale-buffer", action="store_true",
                   help="do not relabel multistage rewards in the replay buffer (sensitivity study)")
    p.add_argument("--exit-horizon", type=int,
                   help="leaving the area pays the worst step reward for this many steps (default: for ever)")
    p.add_argument("--train-fidelity", default="nominal", metavar="WORLD",
                   help="train (and select) in this world of the fidelity ladder (a name of ladder.names(): a rung, "
                        "'randomised' (a rung per episode), the real detector's or an engine's) or a range file "
                        "(FILE.json: the fields of ladder.ranges.Ranges, docs/onboard.md); tests stay the "
                        "paper's (default: nominal, the paper's world)")
    p.add_argument("--hidden", type=int, default=TD3Config().hidden, metavar="UNITS",
                   help="units of each hidden layer of the actor and the critics (default: 256, the paper's)")
    p.add_argument("--vehicles", type=int, default=1, metavar="N",
                   help="UAVs flown in lockstep in training, a transition each per step (default: 1, Algorithm 1)")
    p.add_argument("--update-every", type=int, default=1, metavar="K",
                   help="transitions per TD3 update (default: 1, Algorithm 1's one update per env step)")
    p.add_argument("--privileged-critic", action="store_true",
                   help="the critics also see the world drawn per episode (an asymmetric actor-critic; the actor "
                        "does not): --train-fidelity ranges")
    p.add_argument("--batch-size", type=int, default=TD3Config().batch_size, metavar="B",
                   help="TD3's minibatch (default: %(default)s, Fujimoto's)")
    p.add_argument("--state-history", type=int, default=0, metavar="J",
                   help="append the last J states (y, z, v_y, v_z) to the state vector too (frame stacking; default: 0)")
    p.add_argument("--action-history", type=int, default=0, metavar="K",
                   help="append the last K actions to the state vector (the remedy for delay; default: 0)")
    p.add_argument("--test-episodes", type=int,
                   help=f"test episodes per scenario (default: {paper_tests.N_TEST_EPISODES}; 4 with --quick)")
    p.add_argument("--test-protocol", default="nominal", metavar="NAME",
                   help="the reading of the paper's tests to score with (protocols.PROTOCOLS; default: %(default)s)")
    p.add_argument("--checkpoints-from", metavar="DIR",
                   help="test the checkpoints (runs/<run>/actor.pt) that DIR holds for this command's runs instead "
                        "of retraining them, e.g. to test a finished grid on more --test-episodes; a checkpoint "
                        "made with other settings is refused")
    p.add_argument("--bf16", action="store_true",
                   help="hidden-layer matmuls in bfloat16 (opt-in, faster on CPUs with AMX; see docs/performance.md)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="training processes side by side")
    p.add_argument("--out", help="output folder (default: results/, or results/quick with --quick)")
    p.add_argument("--quick", action="store_true", help="smoke run: tiny budget, same code path")
    p.add_argument("--no-report", action="store_true",
                   help="train and test only (e.g. one task of a cluster job array); merge later without it")
    p.add_argument("--fresh-from", type=int, metavar="SEED",
                   help="in tables.md, the training seeds from SEED on check the verdicts of those below it "
                        "(default: the upper half checks the lower)")
    p.add_argument("--independent-check", metavar="CSV",
                   help="in tables.md, check the verdicts against the training seeds of another grid's results.csv "
                        "that this command lacks (\"Independent seeds\")")
    p.add_argument("--bench", action="store_true", help="run the performance benchmark instead")
    p.add_argument("--export", metavar="RUN_OR_ACTOR",
                   help="write a run's actor (a run folder or its actor.pt) as a policy file and its card to --to "
                        "instead (actor.npz, policy.json, POLICY.md; docs/onboard.md)")
    p.add_argument("--to", metavar="DIR", help="the folder --export writes")
    return p.parse_args(argv)


def check_args(a: argparse.Namespace) -> None:
    agents = list(rw.AGENTS) if a.agent == ["all"] else a.agent
    bad = [x for x in agents if x not in rw.AGENTS]
    if bad:
        raise UsageError(f"unknown agent {bad[0]!r}: use one of {' '.join(rw.AGENTS)} or 'all'")
    a.agent = agents
    bad = [x for x in a.training if x not in trn.TRAININGS]
    if bad:
        raise UsageError(f"unknown training {bad[0]!r}: use F and/or FM")
    for flag, values in (("agent", a.agent), ("training", a.training), ("seed", a.seed or [])):
        repeated = [v for i, v in enumerate(values) if v in values[:i]]
        if repeated:     # a run named twice would put its test episodes twice into every statistic
            raise UsageError(f"--{flag} {repeated[0]} is given twice: name each value once")
    for flag in ("seeds", "steps", "test_episodes", "jobs", "exit_horizon", "vehicles", "update_every", "batch_size"):
        v = getattr(a, flag)
        if v is not None and v <= 0:
            raise UsageError(f"--{flag.replace('_', '-')} must be positive, got {v}")
    for flag in ("reward_scale", "penalty_scale", "exit_price_factor"):
        v = getattr(a, flag)        # a NaN passes every comparison: it would stop the command steps into training
        if not (math.isfinite(v) and v > 0):
            raise UsageError(f"--{flag.replace('_', '-')} must be a finite positive number, got {v}")
    if a.action_history < 0:
        raise UsageError(f"--action-history must be a non-negative number of actions, got {a.action_history}")
    if a.hidden < 1:
        raise UsageError(f"--hidden must be a positive number of units, got {a.hidden}")
    if a.state_history < 0:
        raise UsageError(f"--state-history must be a non-negative number of states, got {a.state_history}")
    try:
        world = ladder.world(a.train_fidelity)
    except (ValueError, ImportError) as e:
        raise UsageError(f"--train-fidelity: {e}")
    if a.privileged_critic and world.privileged_dim is None:
        raise UsageError(f"--privileged-critic needs a world drawn per episode to show the critic "
                         f"(--train-fidelity ranges), got --train-fidelity {a.train_fidelity}")
    try:
        pr.resolve(a.test_protocol)
    except ValueError as e:
        raise UsageError(f"--test-protocol: {e}")
    if a.seed is not None and min(a.seed) < 0:
        raise UsageError(f"--seed must be non-negative, got {min(a.seed)}")
    if a.checkpoints_from is not None:
        files.results_folder(a.checkpoints_from, "--checkpoints-from ")
        pack.refuse_packed(a.checkpoints_from, "--checkpoints-from ")
    if a.quick and a.steps is not None:
        raise UsageError("--quick and --steps conflict: --quick fixes its own tiny budget")
    if a.fresh_from is not None:                 # refused now, not after hours of training
        from experiments import report
        try:
            report.first_seeds_of(a.seed if a.seed is not None else range(a.seeds), a.fresh_from)
        except ValueError as e:
            raise UsageError(str(e))
    if a.independent_check is not None:          # refused now, not after hours of training
        mine = {str(x) for x in (a.seed if a.seed is not None else range(a.seeds))}
        path = Path(a.independent_check)
        if not path.is_file() or not {r["seed"] for r in files.read_csv(path) if r["training"] != "-"} - mine:
            raise UsageError(f"--independent-check {path}: not a results.csv with training seeds this command lacks")
    a.out = a.out or ("results/quick" if a.quick else "results")
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file: give a folder")
    pack.refuse_packed(out, "--out ")
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
        probe = out / f".write_test{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"--out {out} cannot be written ({e.strerror}): choose another folder")


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.export is not None or a.to is not None:         # a policy file and its card: nothing trains
        from experiments import export
        return files.run_command(lambda: export.export_command(a.export, a.to))
    try:
        check_args(a)
        return run(a, argv)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except FloatingPointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except Interrupted as e:
        print(e, file=sys.stderr)
        return 130
    except KeyboardInterrupt:       # outside the training pool (baselines, tables, figures): nothing half-written
        print("interrupted: rerun the same command to resume (finished runs are kept)", file=sys.stderr)
        return 130


class Interrupted(Exception):
    """Ctrl-C: the workers are stopped and the finished runs kept."""


def run_pool(jobs: list, workers: int) -> None:
    """Train and test `jobs` in `workers` processes.  On Ctrl-C: stop the workers at once, remove
    their temporary files (their runs restart from zero next time) and raise Interrupted."""
    # Ctrl-C goes to the whole process group, but only this process handles it: the workers are
    # started with SIGINT ignored (an ignored signal stays ignored across the spawn's exec).
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        futures = [pool.submit(train_and_test, j) for j in jobs]     # the first submit starts the workers
    finally:
        signal.signal(signal.SIGINT, handler)
    try:
        for fut in as_completed(futures):
            fut.result()
    except BaseException as e:
        for f in futures:
            f.cancel()
        for proc in list((pool._processes or {}).values()):    # no public way to stop a busy worker
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        for j in jobs:
            for tmp in Path(j["run_dir"]).glob(".*.tmp*"):
                tmp.unlink()
        if isinstance(e, KeyboardInterrupt):
            done = sum((Path(j["run_dir"]) / "episodes.csv").exists() for j in jobs)
            raise Interrupted(f"interrupted: {done} of the {len(jobs)} run(s) of this command finished and kept; "
                              "rerun the same command to resume") from None
        raise
    pool.shutdown()


def run(a: argparse.Namespace, argv) -> int:
    out = Path(a.out)
    if a.bench:
        from experiments import benchmark
        benchmark.main(out, **(benchmark.QUICK if a.quick else {}))    # --quick: a smoke test of it
        return 0
    tc = QUICK if a.quick else trn.TrainConfig()
    if a.steps:
        tc = tc.with_budget(a.steps)
    n_test = a.test_episodes or (4 if a.quick else paper_tests.N_TEST_EPISODES)
    seeds = a.seed if a.seed is not None else list(range(a.seeds))
    t0 = time.perf_counter()
    settings = run_settings(a, tc)

    jobs = []
    runs = [trn.run_name(ag, tr, s) for ag in a.agent for tr in a.training for s in seeds]
    for name in runs:
        run = RunDir(out / "runs" / name)
        agent, training, seed = checkpoints.parse_run_name(name)
        if run.finished():
            run.check_finished(settings, n_test, a.test_protocol)
            print(f"[{name}] finished earlier: skipped")
            continue
        if a.checkpoints_from is not None:
            store.adopt_checkpoint(RunDir(Path(a.checkpoints_from) / "runs" / name), run, settings)
        jobs.append({"agent": agent, "training": training, "seed": seed, "run_dir": str(run.path),
                     "settings": settings, "n_test": n_test, "protocol": a.test_protocol})
    trained = sum(not RunDir(j["run_dir"]).actor.exists() for j in jobs)
    print(f"{len(jobs)} run(s) to do, {min(a.jobs, max(len(jobs), 1))} at a time: {trained} to train "
          f"({tc.total_steps} env steps), {len(jobs) - trained} trained earlier, only to test; testing on "
          f"{n_test} episodes per scenario under the {a.test_protocol} test protocol", flush=True)
    fly_baselines(RunDir(out / "runs" / "baselines"), n_test, a.test_protocol)
    if jobs:
        run_pool(jobs, min(a.jobs, len(jobs)))
    if a.no_report:
        print(f"trained and tested {len(jobs)} run(s); --no-report: merge later by rerunning without it")
        return 0
    command = "python run_experiments.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(merge.write_outputs(out, runs, n_test, time.perf_counter() - t0, command, reused=len(runs) - len(jobs),
                        fresh_from=a.fresh_from, independent=a.independent_check))
    print(f"wrote {out}/results.csv, tables.md, figures/ in {(time.perf_counter() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
