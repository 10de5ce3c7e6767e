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
import csv
import json
import multiprocessing as mp
import os
import shutil
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

import paper_tests
import rewards as rw
import scenarios as sc
import training as trn
import uavtrack as ut
from td3 import TD3Config

SCENARIOS = paper_tests.SCENARIOS
TRAININGS = ("F", "FM")
TEST_SEEDS = sc.TEST_SEEDS                               # test episodes: the same for every agent
BASELINES = ("PD", "PD-tuned")
RESULT_FIELDS = paper_tests.FIELDS                      # the columns of results.csv
# 2: networks in nets.py (flat parameter vectors; format 1 was torch.nn state dicts, before the performance work)
# 3: a run's settings are its whole configuration (train, reward, env, precision) and its results version
CHECKPOINT_FORMAT = 3
# Bumped whenever training or testing changes what a run produces, so runs of different versions are
# never mixed.  3: stage clock on the TD3 phase, relabelled buffer, FM selects a moving-phase actor,
# an exit counts both axes at the area bound.
RESULTS_VERSION = 3
QUICK = trn.TrainConfig(total_steps=600, pd_explr_stps=200, validate_every=200, n_validation=4)


class UsageError(Exception):
    """Bad input: reported as one line and exit code 2."""


# --------------------------------------------------------------------------- atomic files

def atomic_write(path: Path, write) -> None:
    """Write via `write(tmp_path)` to a temporary sibling, then rename into place."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:                      # interrupted or failed: no temporary file is left behind
        tmp.unlink(missing_ok=True)


def write_csv(path: Path, rows: list, fields: list) -> None:
    def w(tmp):
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
    atomic_write(path, w)


def read_csv(path: Path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --------------------------------------------------------------------------- one run

def run_name(agent: str, training: str, seed: int) -> str:
    return f"{agent}-{training}-s{seed}"


def test_rows(policy, agent: str, training: str, seed: int, n_test: int) -> list:
    """Evaluate `policy` on every scenario's seeded test episodes: rows of results.csv (paper_tests.score,
    the same public function any other agent is scored with)."""
    return paper_tests.score(policy, n_test, agent, training, seed)


def train_and_test(job: dict) -> dict:
    """Worker: Algorithm 1 for one run, then the tests; writes runs/<run>/."""
    import torch
    torch.set_num_threads(1)                  # one thread per process; processes go across cores
    torch.use_deterministic_algorithms(True)
    run_dir = Path(job["run_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in run_dir.glob(".*.tmp*"):       # left by a run that was killed: it restarts from zero
        stale.unlink()
    settings = job["settings"]
    tc = trn.TrainConfig(**settings["train_cfg"])
    reward_cfg = rw.RewardConfig(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in settings["reward_cfg"].items()})
    env_cfg = ut.EnvConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in settings["env_cfg"].items()})
    td3_cfg = TD3Config(bf16_hidden=settings["bf16"])
    name = run_name(job["agent"], job["training"], job["seed"])
    total, t_start = tc.total_steps, time.perf_counter()

    last = {"step": 0, "elapsed": 0.0}

    def progress(step, episode, stage, phase, score, best, elapsed):
        # rate over the last interval: the PD exploration phase runs much faster than TD3's
        rate = (step - last["step"]) / max(elapsed - last["elapsed"], 1e-9)
        last.update(step=step, elapsed=elapsed)
        eta = (total - step) / max(rate, 1e-9)
        print(f"[{name}] phase {phase} stage {stage} episode {episode:4d} step {step:6d}/{total} "
              f"{rate:5.0f} steps/s  val E {score:6.2f} cm (best {best:6.2f})  ETA {eta / 60:4.1f} min",
              flush=True)

    ckpt_path = run_dir / "actor.pt"
    if ckpt_path.exists():
        # Trained earlier (killed while testing, or episodes.csv deleted): test the checkpoint again.
        ckpt = load_checkpoint(ckpt_path)
        diff = made_differently(checkpoint_version(ckpt, run_dir), ckpt["settings"], settings)
        if diff:
            raise UsageError(f"{run_dir} was trained by another version or with other settings "
                             f"({'; '.join(diff[:4])}): use another --out, or delete it")
        actor_state, note = ckpt["actor"], f"tested the checkpoint of step {ckpt['best_step']}"
    else:
        result = trn.train(job["agent"], job["training"], job["seed"], tc, td3_cfg, env_cfg, reward_cfg,
                          progress=progress)
        write_csv(run_dir / "curve.csv", [dict(zip(("step", "phase", "stage", "val_E_cm"), c)) for c in result.curve],
                  ["step", "phase", "stage", "val_E_cm"])
        meta = {"run": name, "agent": job["agent"], "training": job["training"], "seed": job["seed"],
                "results_version": RESULTS_VERSION, "commit": git_commit(), "settings": settings,
                "best_step": result.best_step, "best_val_E_cm": result.best_score,
                "updates_per_stage": result.updates_per_stage, "train_wall_s": round(result.wall_s, 1)}
        atomic_write(run_dir / "meta.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=1)))
        atomic_write(ckpt_path, lambda tmp: torch.save(
            {"format": CHECKPOINT_FORMAT, "actor": result.actor_state, "agent": job["agent"], "training": job["training"],
             "seed": job["seed"], "best_step": result.best_step, "settings": settings,
             "results_version": RESULTS_VERSION}, tmp))
        actor_state = result.actor_state
        note = (f"trained {result.wall_s / 60:.1f} min, selected step {result.best_step}, "
                f"val E {result.best_score:.2f} cm")
    rows = test_rows(ut.actor_policy(trn.load_actor(actor_state, td3_cfg)), job["agent"], job["training"], job["seed"],
                     job["n_test"])
    write_csv(run_dir / "episodes.csv", rows, RESULT_FIELDS)    # last: its presence marks the run finished
    wall = time.perf_counter() - t_start
    print(f"[{name}] done in {wall / 60:.1f} min ({note})", flush=True)
    return {"name": name, "wall_s": wall}


def adopt_checkpoint(source: Path, run_dir: Path, settings: dict) -> None:
    """Copy a trained run's checkpoint, curve and meta.json into run_dir, so that the worker tests
    it instead of training; refused (nothing copied) if it was made with other settings; nothing
    when source has no checkpoint (the run is trained)."""
    if not (source / "actor.pt").exists() or (run_dir / "actor.pt").exists():
        return
    ckpt = load_checkpoint(source / "actor.pt")
    diff = made_differently(checkpoint_version(ckpt, source), ckpt.get("settings", {}), settings)
    if diff:
        raise UsageError(f"{source} was trained with other settings ({'; '.join(diff[:4])}): "
                         "drop --checkpoints-from to train these runs")
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in ("curve.csv", "meta.json", "actor.pt"):     # the checkpoint last: it marks the copy whole
        if (source / name).exists():
            atomic_write(run_dir / name, lambda tmp, src=source / name: shutil.copyfile(src, tmp))


def baseline_rows(n_test: int) -> dict:
    """The paper's PD and the tuned classical baseline, on the same test episodes."""
    tuned = ut.tune_pd()
    rows = test_rows(ut.pd_policy(ut.PDGains()), "PD", "-", 0, n_test)
    rows += test_rows(ut.pd_policy(tuned), "PD-tuned", "-", 0, n_test)
    return {"rows": rows, "tuned": asdict(tuned)}


# --------------------------------------------------------------------------- merged outputs

def read_run_rows(path: Path) -> list:
    rows = read_csv(path)
    if not rows or list(rows[0]) != RESULT_FIELDS:
        raise UsageError(f"{path} was written by an incompatible version of uavtrack (columns "
                         f"{list(rows[0]) if rows else 'none'}): delete {path.parent} or use another --out")
    return rows


def check_unique_episodes(rows: list, where) -> None:
    """Refuse rows in which a test episode appears twice: it would weigh double in every statistic."""
    seen = set()
    for r in rows:
        key = tuple(str(r[k]) for k in ("agent", "training", "seed", "scenario", "episode"))
        if key in seen:
            raise UsageError(f"{where}: test episode {'/'.join(key)} (agent/training/seed/scenario/episode) "
                             "appears twice: each run must be merged once")
        seen.add(key)


def load_checkpoint(path: Path) -> dict:
    """A selected agent written by train_and_test, or a UsageError saying what to do."""
    import torch
    try:
        ckpt = torch.load(path, weights_only=True)
        ok = isinstance(ckpt, dict) and {"actor", "agent", "training", "seed"} <= set(ckpt)
    except Exception as e:               # truncated, corrupt, or not a torch file at all
        raise UsageError(f"checkpoint {path} cannot be read ({type(e).__name__}): delete {path.parent} "
                         "and rerun to retrain it")
    if not ok:
        raise UsageError(f"{path} is not a uavtrack checkpoint: delete {path.parent} and rerun to retrain it")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(f"{path} was written by an incompatible version of uavtrack (checkpoint format "
                         f"{ckpt.get('format', 1)}, expected {CHECKPOINT_FORMAT}): delete {path.parent} "
                         "and rerun to retrain it")
    return ckpt


def checkpoint_version(ckpt: dict, run_dir: Path):
    """The results version that trained a checkpoint: its own field, or (checkpoints written before
    the field existed, same format) the one its run's meta.json records."""
    if "results_version" in ckpt:
        return ckpt["results_version"]
    meta = run_dir / "meta.json"
    return json.loads(meta.read_text()).get("results_version") if meta.exists() else None


def git_commit() -> str:
    """The code's git commit (with '+' if the tree has changes), or 'unknown' outside a checkout."""
    import subprocess
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+" if dirty.stdout.strip() else "")


def settings_diff(made: dict, wanted: dict, prefix: str = "") -> list:
    """The settings (dotted names) in which a finished run differs from the job, as 'name: made -> wanted'."""
    out = []
    for k in sorted(set(made) | set(wanted)):
        a, b = made.get(k), wanted.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += settings_diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a} -> {b}")
    return out


def made_differently(version, made: dict, wanted: dict) -> list:
    """What a run or checkpoint made by results version `version` with settings `made` differs in
    from this code and the job's settings, as 'name: made -> wanted' (empty: reusable)."""
    diff = settings_diff(made, wanted)
    if version != RESULTS_VERSION:
        diff.insert(0, f"results version: {version} -> {RESULTS_VERSION}")
    return diff


def check_finished_run(run_dir: Path, job: dict) -> None:
    """A finished run is reused only if it was made by this results version, with the job's settings
    and number of test episodes; otherwise a UsageError names what differs."""
    meta_path = run_dir / "meta.json"
    if not meta_path.exists():
        raise UsageError(f"{run_dir} has no meta.json: it was made by an older version of uavtrack; "
                         "use another --out, or delete it to redo it")
    meta = json.loads(meta_path.read_text())
    n_done = sum(r["scenario"] == "fixed" for r in read_run_rows(run_dir / "episodes.csv"))
    diff = made_differently(meta.get("results_version"), meta.get("settings", {}), job["settings"])
    if n_done != job["n_test"]:
        diff.append(f"test episodes: {n_done} -> {job['n_test']}")
    if diff:
        raise UsageError(f"{run_dir} was made differently ({'; '.join(diff[:4])}): use another --out, "
                         "or delete it to redo it")


def training_compute(out: Path, runs: list) -> str:
    """The training time of the runs, summed from their meta.json (one process and thread each)."""
    walls = [json.loads((out / "runs" / r / "meta.json").read_text()).get("train_wall_s") for r in runs
             if (out / "runs" / r / "meta.json").exists()]
    known = [w for w in walls if w is not None]
    if not known:
        return ""
    return (f"Training compute: {sum(known) / 3600:.2f} h summed over {len(known)} runs (`train_wall_s` of each "
            f"run's meta.json: the run's own training, by whichever command made it, one process on one core; "
            f"testing adds about a second per run), {sum(known) / len(known) / 60:.1f} min per run.")


def write_outputs(out: Path, runs: list, n_test: int, wall_s: float, command: str, reused: int = 0) -> str:
    """results.csv, tables.md and figures/ from the finished runs under out/runs/."""
    import torch
    from experiments import figures
    from experiments import report
    rows = read_run_rows(out / "runs" / "baselines" / "episodes.csv")
    for r in runs:
        rows += read_run_rows(out / "runs" / r / "episodes.csv")
    check_unique_episodes(rows, out / "results.csv")
    write_csv(out / "results.csv", rows, RESULT_FIELDS)
    agents, trainings, n_seeds = report.labels_present(runs)
    from experiments import provenance
    md, cells = report.tables_markdown(rows, agents, trainings, n_seeds, n_test, command, wall_s, reused,
                                       compute=training_compute(out, runs),
                                       inputs=provenance.inputs_line([out / "results.csv"], out))
    atomic_write(out / "tables.md", lambda tmp: Path(tmp).write_text(md))
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    figures.boxplots(cells, agents, trainings, fig_dir, command)
    curve_rows = [{"run": r, **c} for r in runs for c in read_csv(out / "runs" / r / "curve.csv")]
    write_csv(out / "curves.csv", curve_rows, ["run", "step", "phase", "stage", "val_E_cm"])
    curves = figures.curves_by_run(curve_rows)
    val = trn.validation_set("F", ut.EnvConfig(), trn.TrainConfig())
    tuned = ut.PDGains(**json.loads((out / "runs" / "baselines" / "tuned_pd.json").read_text()))
    references = {name: float(ut.evaluate(ut.pd_policy(g), val, ut.EnvConfig().max_epsd_stps,
                                          trn.TrainConfig().validation_seed)["E"].mean())
                  for name, g in (("PD", ut.PDGains()), ("PD-tuned", tuned))}
    figures.learning_curves(curves, fig_dir, command, references)
    for scenario in SCENARIOS:
        # Figs. 7, 12, 17 show "the best agent": least mean of its E_y and E_z cells; its first seed's checkpoint.
        agent, training = min(((ag, t) for ag in agents for t in trainings),
                              key=lambda at: cells.point((*at, scenario, "mean")))
        run = next(r for r in runs if r.startswith(f"{agent}-{training}-"))
        if not (out / "runs" / run / "actor.pt").exists():     # checkpoints are not committed with the results
            print(f"timeseries_{scenario}.png not redrawn: {run}'s checkpoint is not here (retrain it to redraw)")
            continue
        ckpt = load_checkpoint(out / "runs" / run / "actor.pt")
        episodes = sc.scenario_episodes(scenario, 1, TEST_SEEDS[scenario], ut.EnvConfig())
        res = ut.evaluate(ut.actor_policy(trn.load_actor(ckpt["actor"], TD3Config(bf16_hidden=ckpt["settings"]["bf16"]))), episodes, sc.TEST_STEPS[scenario],
                          seed=TEST_SEEDS[scenario], record=True)
        figures.time_series(res, run, scenario, fig_dir, command)
    return md


def run_settings(a: argparse.Namespace, tc: trn.TrainConfig) -> dict:
    """Everything that decides what a run produces besides its agent, training and seed (JSON-normal)."""
    base = rw.RewardConfig()
    reward_cfg = replace(base, reward_scale=a.reward_scale, w_p=base.w_p * a.penalty_scale,
                         w0_v=base.w0_v * a.penalty_scale, w0_a=base.w0_a * a.penalty_scale,
                         exit_price_factor=a.exit_price_factor)
    env_cfg = replace(ut.EnvConfig(), exit_horizon_steps=a.exit_horizon)
    tc = replace(tc, relabel_buffer=not a.stale_buffer)
    reward_dict = asdict(reward_cfg)
    if reward_dict["exit_price_factor"] == 1.0:     # the default is left out: runs made before the field stay reusable
        del reward_dict["exit_price_factor"]
    return json.loads(json.dumps({"train_cfg": asdict(tc), "reward_cfg": reward_dict,
                                  "env_cfg": asdict(env_cfg), "bf16": a.bf16}))


# --------------------------------------------------------------------------- command line

def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agent", nargs="+", default=["MLAE"],
                   help="Table 4 labels (C CE CA CAE ML MLE MLA MLAE) or 'all' (default: MLAE)")
    p.add_argument("--training", nargs="+", default=list(TRAININGS), help="F and/or FM (default: both)")
    p.add_argument("--seeds", type=int, default=1, help="train seeds 0..N-1 (default: 1)")
    p.add_argument("--seed", type=int, nargs="+", help="explicit train seeds (instead of --seeds)")
    p.add_argument("--steps", type=int, help=f"env steps per training run (default: {trn.TrainConfig().total_steps})")
    p.add_argument("--reward-scale", type=float, default=rw.RewardConfig().reward_scale,
                   help="uniform reward scale for every agent (default: %(default)s; see README)")
    p.add_argument("--penalty-scale", type=float, default=1.0,
                   help="multiply the penalty weights w_p, w_v, w_a (sensitivity study; default: %(default)s)")
    p.add_argument("--exit-price-factor", type=float, default=1.0,
                   help="multiply the exit return (e.g. 0.01 with --penalty-scale 100: the exit price at the "
                        "baseline's ratio to the success value; default: 1)")
    p.add_argument("--stale-buffer", action="store_true",
                   help="do not relabel multistage rewards in the replay buffer (sensitivity study)")
    p.add_argument("--exit-horizon", type=int,
                   help="leaving the area pays the worst step reward for this many steps (default: for ever)")
    p.add_argument("--test-episodes", type=int, help="test episodes per scenario (default: 32; 4 with --quick)")
    p.add_argument("--checkpoints-from", metavar="DIR",
                   help="test the checkpoints (runs/<run>/actor.pt) that DIR holds for this command's runs instead "
                        "of retraining them, e.g. to test a finished grid on more --test-episodes; a checkpoint "
                        "made with other settings is refused")
    p.add_argument("--bf16", action="store_true",
                   help="hidden-layer matmuls in bfloat16 (opt-in, faster on CPUs with AMX; see README, performance)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="training processes side by side")
    p.add_argument("--out", help="output folder (default: results/, or results/quick with --quick)")
    p.add_argument("--quick", action="store_true", help="smoke run: tiny budget, same code path")
    p.add_argument("--no-report", action="store_true",
                   help="train and test only (e.g. one task of a cluster job array); merge later without it")
    p.add_argument("--bench", action="store_true", help="run the performance benchmark instead")
    return p.parse_args(argv)


def check_args(a: argparse.Namespace) -> None:
    agents = list(rw.AGENTS) if a.agent == ["all"] else a.agent
    bad = [x for x in agents if x not in rw.AGENTS]
    if bad:
        raise UsageError(f"unknown agent {bad[0]!r}: use one of {' '.join(rw.AGENTS)} or 'all'")
    a.agent = agents
    bad = [x for x in a.training if x not in TRAININGS]
    if bad:
        raise UsageError(f"unknown training {bad[0]!r}: use F and/or FM")
    for flag, values in (("agent", a.agent), ("training", a.training), ("seed", a.seed or [])):
        repeated = [v for i, v in enumerate(values) if v in values[:i]]
        if repeated:     # a run named twice would put its test episodes twice into every statistic
            raise UsageError(f"--{flag} {repeated[0]} is given twice: name each value once")
    for flag in ("seeds", "steps", "test_episodes", "jobs", "reward_scale", "penalty_scale", "exit_horizon",
                 "exit_price_factor"):
        v = getattr(a, flag)
        if v is not None and v <= 0:
            raise UsageError(f"--{flag.replace('_', '-')} must be positive, got {v}")
    if a.seed is not None and min(a.seed) < 0:
        raise UsageError(f"--seed must be non-negative, got {min(a.seed)}")
    if a.checkpoints_from is not None and not (Path(a.checkpoints_from) / "runs").is_dir():
        raise UsageError(f"--checkpoints-from {a.checkpoints_from} has no runs/ folder: give a results folder")
    if a.quick and a.steps is not None:
        raise UsageError("--quick and --steps conflict: --quick fixes its own tiny budget")
    a.out = a.out or ("results/quick" if a.quick else "results")
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file: give a folder")
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
        probe = out / f".write_test{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"--out {out} cannot be written ({e.strerror}): choose another folder")


def main(argv=None) -> int:
    a = parse_args(argv)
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
        tc = replace(tc, total_steps=a.steps, pd_explr_stps=min(tc.pd_explr_stps, a.steps // 4))
    n_test = a.test_episodes or (4 if a.quick else 32)
    seeds = a.seed if a.seed is not None else list(range(a.seeds))
    t0 = time.perf_counter()
    settings = run_settings(a, tc)

    jobs = []
    for agent in a.agent:
        for training in a.training:
            for seed in seeds:
                run_dir = out / "runs" / run_name(agent, training, seed)
                job = {"agent": agent, "training": training, "seed": seed, "run_dir": str(run_dir),
                       "settings": settings, "n_test": n_test}
                if (run_dir / "episodes.csv").exists():
                    check_finished_run(run_dir, job)
                    print(f"[{run_name(agent, training, seed)}] finished earlier: skipped")
                    continue
                if a.checkpoints_from is not None:
                    adopt_checkpoint(Path(a.checkpoints_from) / "runs" / run_dir.name, run_dir, settings)
                jobs.append(job)
    trained = sum(not (Path(j["run_dir"]) / "actor.pt").exists() for j in jobs)
    print(f"{len(jobs)} run(s) to do, {min(a.jobs, max(len(jobs), 1))} at a time: {trained} to train "
          f"({tc.total_steps} env steps), {len(jobs) - trained} trained earlier, only to test; testing on "
          f"{n_test} episodes per scenario", flush=True)

    base_dir = out / "runs" / "baselines"
    if (base_dir / "episodes.csv").exists():
        meta = json.loads((base_dir / "meta.json").read_text()) if (base_dir / "meta.json").exists() else {}
        rows = read_run_rows(base_dir / "episodes.csv")
        if meta.get("results_version") != RESULTS_VERSION:
            raise UsageError(f"{base_dir} was made by another version of uavtrack (results version "
                             f"{meta.get('results_version')}, expected {RESULTS_VERSION}): delete it or use another --out")
        if sum(r["scenario"] == "fixed" and r["agent"] == "PD" for r in rows) != n_test:
            raise UsageError(f"{base_dir} holds another number of test episodes: use another --out")
    else:
        base_dir.mkdir(parents=True, exist_ok=True)
        b = baseline_rows(n_test)
        atomic_write(base_dir / "tuned_pd.json", lambda tmp: Path(tmp).write_text(json.dumps(b["tuned"])))
        meta = {"results_version": RESULTS_VERSION, "commit": git_commit(), "n_test": n_test, "tuned_pd": b["tuned"]}
        atomic_write(base_dir / "meta.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=1)))
        write_csv(base_dir / "episodes.csv", b["rows"], RESULT_FIELDS)

    if jobs:
        run_pool(jobs, min(a.jobs, len(jobs)))

    runs = [run_name(ag, tr, s) for ag in a.agent for tr in a.training for s in seeds]
    if a.no_report:
        print(f"trained and tested {len(jobs)} run(s); --no-report: merge later by rerunning without it")
        return 0
    command = "python run_experiments.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(write_outputs(out, runs, n_test, time.perf_counter() - t0, command, reused=len(runs) - len(jobs)))
    print(f"wrote {out}/results.csv, tables.md, figures/ in {(time.perf_counter() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
