"""The run store: what a training run leaves on disk, and when a stored run may be reused.

A results folder holds runs/<run>/ (run = training.run_name, e.g. MLAE-F-s0) with
  meta.json     who made it: results version, git commit, machine, the run's whole settings, selected step
  curve.csv     the validation curve (agent selection)
  actor.pt      the selected actor (the checkpoint), committed with the results so any clone can re-test it
  episodes.csv  the test rows (paper_tests.FIELDS); written last: its presence marks the run finished
and runs/baselines/ (the PD baselines' rows, the tuned gains, meta.json).  Every file is written to a
temporary name and renamed (`atomic_write`), so no half-written file is ever read as complete.

A stored run, checkpoint or baseline is reused only if it was made by this RESULTS_VERSION with the
job's settings (and, for test rows, the same number of test episodes); otherwise `refuse_reuse` raises
one UsageError naming what differs.
"""
from __future__ import annotations

import json
from pathlib import Path

import checkpoints
import uavtrack as ut
from checkpoints import CHECKPOINT_FORMAT, normalise_settings
from experiments.files import UsageError, atomic_write, gains, n_test_episodes, read_rows

# Bumped whenever training or testing changes what a run produces, so runs of different versions are
# never mixed (docs/history.md says what each changed).
RESULTS_VERSION = 3


# --------------------------------------------------------------------------- settings

# normalise_settings and configs (a run's settings as today's configs) are checkpoints.py's, imported
# above: the reading path loads a stored agent without this package.


def settings_diff(made: dict, wanted: dict, prefix: str = "") -> list:
    """The settings (dotted names) in which `made` differs from `wanted`, as 'name: made -> wanted'."""
    out = []
    for k in sorted(set(made) | set(wanted)):
        a, b = made.get(k), wanted.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += settings_diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a} -> {b}")
    return out


def refuse_reuse(where: Path, version, made: dict, wanted: dict, fix: str, extra: tuple = ()) -> None:
    """The one reuse rule of runs, checkpoints and baselines: raise a UsageError naming the
    differences (results version, settings, and `extra` ones such as the test episodes) and `fix`,
    what to do about them; nothing when there are none."""
    diff = settings_diff(normalise_settings(made), normalise_settings(wanted)) + list(extra)
    if version != RESULTS_VERSION:
        diff.insert(0, f"results version: {version} -> {RESULTS_VERSION}")
    if diff:
        raise UsageError(f"{where} was made differently ({'; '.join(diff[:4])}): {fix}")


# --------------------------------------------------------------------------- one run's folder

class RunDir:
    """The folder of one run (or of the baselines) under <out>/runs/."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.meta, self.curve = self.path / "meta.json", self.path / "curve.csv"
        self.actor, self.episodes = self.path / "actor.pt", self.path / "episodes.csv"

    @property
    def name(self) -> str:
        return self.path.name

    def finished(self) -> bool:
        return self.episodes.exists()

    def read_meta(self) -> dict:
        if not self.meta.exists():
            raise UsageError(f"{self.path} has no meta.json: it was made by an older version of uavtrack; "
                             "use another --out, or delete it to redo it")
        return json.loads(self.meta.read_text())

    def remove_temporaries(self) -> None:
        """Files left by a process that was killed while writing (its run restarts from zero)."""
        for tmp in self.path.glob(".*.tmp*"):
            tmp.unlink()

    def check_finished(self, settings: dict, n_test: int, protocol: str = "nominal") -> None:
        """A finished run is reused only if made by this results version with these settings, number
        of test episodes and test protocol (meta.json's test_protocol; none: nominal)."""
        meta = self.read_meta()
        n_done = n_test_episodes(read_rows(self.episodes))
        refuse_reuse(self.path, meta.get("results_version"), meta.get("settings", {}), settings,
                     "use another --out, or delete it to redo it",
                     extra=test_differences(n_done, n_test, meta.get("test_protocol", "nominal"), protocol))

    def load_checkpoint(self, settings: dict | None = None) -> dict:
        """The selected actor, checked for format and (given `settings`) for being reusable."""
        ckpt = load_checkpoint(self.actor)
        if settings is not None:
            refuse_reuse(self.actor, checkpoint_version(ckpt, self), ckpt.get("settings", {}), settings,
                         "use another --out, or delete it to retrain it")
        return ckpt


def load_checkpoint(path: Path) -> dict:
    """A selected actor written by run_experiments' worker (checkpoints.read_checkpoint), or a
    UsageError saying what to do."""
    try:
        return checkpoints.read_checkpoint(path)
    except checkpoints.CheckpointError as e:
        raise UsageError(f"{e}: delete {Path(path).parent} and rerun to retrain it") from None


def checkpoint_version(ckpt: dict, run: RunDir):
    """The results version that trained a checkpoint: its own field, or (checkpoints written before
    the field existed, same format) the one its run's meta.json records."""
    if "results_version" in ckpt:
        return ckpt["results_version"]
    return json.loads(run.meta.read_text()).get("results_version") if run.meta.exists() else None


def save_checkpoint(run: RunDir, actor_state: dict, agent: str, training: str, seed: int, best_step: int,
                    settings: dict) -> None:
    import torch
    atomic_write(run.actor, lambda tmp: torch.save(
        {"format": CHECKPOINT_FORMAT, "actor": actor_state, "agent": agent, "training": training, "seed": seed,
         "best_step": best_step, "settings": settings, "results_version": RESULTS_VERSION}, tmp))


def adopt_checkpoint(source: RunDir, run: RunDir, settings: dict) -> None:
    """Copy a trained run's checkpoint, curve and meta.json into `run`, so that the worker tests it
    instead of training; refused (nothing copied) if it was made with other settings; nothing when
    `source` has no checkpoint (the run is trained)."""
    if not source.actor.exists() or run.actor.exists():
        return
    ckpt = load_checkpoint(source.actor)
    refuse_reuse(source.path, checkpoint_version(ckpt, source), ckpt.get("settings", {}), settings,
                 "drop --checkpoints-from to train these runs")
    run.path.mkdir(parents=True, exist_ok=True)
    for src, dst in ((source.curve, run.curve), (source.meta, run.meta), (source.actor, run.actor)):
        if src.exists():             # the checkpoint last: it marks the copy whole
            atomic_write(dst, lambda tmp, src=src: Path(tmp).write_bytes(src.read_bytes()))


def read_tuned_pd(folder) -> ut.PDGains | None:
    """A grid's tuned PD (runs/baselines/tuned_pd.json, written by run_experiments.fly_baselines), None
    if the grid has none."""
    path = Path(folder) / "runs" / "baselines" / "tuned_pd.json"
    if not path.exists():
        return None
    return gains(ut.PDGains, json.loads(path.read_text()))


def check_baselines(base: RunDir, n_test: int, protocol: str = "nominal") -> None:
    """Stored baselines are reused only if made by this results version on n_test episodes under the
    same test protocol."""
    meta = json.loads(base.meta.read_text()) if base.meta.exists() else {}
    n_done = n_test_episodes(read_rows(base.episodes))
    refuse_reuse(base.path, meta.get("results_version"), {}, {}, "delete it or use another --out",
                 extra=test_differences(n_done, n_test, meta.get("test_protocol", "nominal"), protocol))


def test_differences(n_done: int, n_test: int, made_protocol: str, protocol: str) -> tuple:
    """How stored tests differ from the wanted ones: test episodes and test protocol (protocols.PROTOCOLS)."""
    return tuple(([f"test episodes: {n_done} -> {n_test}"] if n_done != n_test else [])
                 + ([f"test protocol: {made_protocol} -> {protocol}"] if made_protocol != protocol else []))


def training_compute(runs_dir: Path, runs: list) -> str:
    """The training time of the runs, summed from their meta.json (one process and thread each)."""
    walls = [json.loads(RunDir(runs_dir / r).meta.read_text()).get("train_wall_s") for r in runs
             if RunDir(runs_dir / r).meta.exists()]
    known = [w for w in walls if w is not None]
    if not known:
        return ""
    return (f"Training compute: {sum(known) / 3600:.2f} h summed over {len(known)} runs (`train_wall_s` of each "
            f"run's meta.json: the run's own training, by whichever command made it, one process on one core; "
            f"testing adds about a second per run), {sum(known) / len(known) / 60:.1f} min per run.")
