"""A grid's merged outputs: results.csv, tables.md, curves.csv and figures/ from its finished runs
under runs/ (experiments.store), made by run_experiments after its runs and again by any rerun."""
from __future__ import annotations

from pathlib import Path

import checkpoints
import paper_tests
import scenarios as sc
import training as trn
import uavtrack as ut
from experiments import files, store
from experiments.files import RESULT_FIELDS, UsageError
from experiments.store import RunDir

CURVE_FIELDS = ["step", "phase", "stage", "val_E_cm"]      # a run's curve.csv: its validations (training.Selection)


def write_outputs(out: Path, runs: list, n_test: int, wall_s: float, command: str, reused: int = 0,
                  fresh_from: int | None = None, independent: str | None = None) -> str:
    """Merge: results.csv, tables.md, curves.csv and figures/ from the finished runs under out/runs/."""
    from experiments import figures, provenance, report
    runs_dir = out / "runs"
    rows = merged_rows(out, runs)
    files.write_csv(out / "results.csv", rows, RESULT_FIELDS)
    agents, trainings, n_seeds = report.labels_present(runs)
    md, cells = report.tables_markdown(rows, agents, trainings, n_seeds, n_test, command, wall_s, reused,
                                       compute=store.training_compute(runs_dir, runs),
                                       inputs=provenance.inputs_line([out / "results.csv"] + ([independent] if
                                                                                             independent else []), out),
                                       fresh_from=fresh_from,
                                       independent=(independent, files.read_csv(independent)) if independent else None)
    files.atomic_write(out / "tables.md", lambda tmp: Path(tmp).write_text(md))
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    figures.boxplots(cells, agents, trainings, fig_dir, command)
    curve_rows = merged_curves(out, runs)
    files.write_csv(out / "curves.csv", curve_rows, ["run"] + CURVE_FIELDS)
    val = trn.validation_set("F", ut.EnvConfig(), trn.TrainConfig())
    tuned = store.read_tuned_pd(out)
    references = {name: float(ut.evaluate(ut.pd_policy(g), val, ut.EnvConfig().max_epsd_stps,
                                          trn.TrainConfig().validation_seed)["E"].mean())
                  for name, g in zip(paper_tests.BASELINES, (ut.PDGains(), tuned))}
    figures.learning_curves(figures.curves_by_run(curve_rows), fig_dir, command, references)
    for scenario in sc.SCENARIOS:
        # Figs. 7, 12, 17 show "the best agent": least mean of its E_y and E_z cells; its first seed's checkpoint.
        agent, training = min(((ag, t) for ag in agents for t in trainings),
                              key=lambda at: cells.point((*at, scenario, "mean")))
        run = RunDir(runs_dir / next(r for r in runs if checkpoints.parse_run_name(r)[:2] == (agent, training)))
        if not run.actor.exists():
            print(f"timeseries_{scenario}.png not redrawn: {run.name}'s checkpoint is not here (retrain it to redraw)")
            continue
        try:
            best = checkpoints.load_agent(run.path)
        except checkpoints.CheckpointError as e:
            raise UsageError(f"{e}: delete {run.path} and rerun to retrain it") from None
        episodes = sc.scenario_episodes(scenario, 1, sc.TEST_SEEDS[scenario], ut.EnvConfig())
        res = ut.evaluate(best.policy, episodes, sc.TEST_STEPS[scenario], seed=sc.TEST_SEEDS[scenario], record=True,
                          env_cfg=best.env_cfg)
        figures.time_series(res, run.name, scenario, fig_dir, command)
    return md


def merged_rows(out: Path, runs: list) -> list:
    """results.csv's rows: the baselines' episodes.csv, then each run's in `runs`' order (each episode once)."""
    rows = files.read_rows(out / "runs" / "baselines" / "episodes.csv")
    for r in runs:
        rows += files.read_rows(RunDir(out / "runs" / r).episodes)
    files.check_unique_episodes(rows, out / "results.csv")
    return rows


def merged_curves(out: Path, runs: list) -> list:
    """curves.csv's rows: each run's curve.csv in `runs`' order, with its name in a leading `run` column."""
    return [{"run": r, **c} for r in runs for c in files.read_csv(RunDir(out / "runs" / r).curve)]
