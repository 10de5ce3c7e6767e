"""Tests of the command line (run_experiments.py), end to end in subprocesses on tiny budgets.
Conventions: test_uavtrack.py's.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import checkpoints
import paper_tests
import protocols as pr
import run_experiments as rx
import uavtrack as ut
from experiments import (pack, store)
from experiments import files

from test_uavtrack import HERE, run_cli  # the shared helpers

torch.set_num_threads(1)
pytestmark = pytest.mark.slow                 # every test here runs the command line end to end


# =============================================================================
# run_experiments
# =============================================================================

@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick") / "out"
    p = run_cli("--quick", "--out", str(out))
    assert p.returncode == 0, p.stderr
    return out, p


def cli_in_process(args, capsys):
    """run_experiments.main in this process: (exit code, stderr)."""
    code = rx.main(list(args))
    return code, capsys.readouterr().err


def copy_of(quick_run, tmp_path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(quick_run[0], out)
    return out


def live_processes_in_group(pgid: int) -> list:
    """Pids of the processes of a process group that are still alive (not zombies), from /proc (Linux)."""
    live = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()    # after "pid (comm)": state, ppid, pgrp, ...
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            live.append(int(stat.parent.name))
    return live


def test_run_experiments_quick_writes_the_output_contract(quick_run):
    out, p = quick_run
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for col in ("agent", "training", "seed", "scenario", "episode", "E_y", "E_z"):
        assert col in rows[0]
    got = {(r["agent"], r["training"], r["scenario"]) for r in rows}
    for scenario in ("fixed", "square", "blinking"):
        for key in (("MLAE", "F"), ("MLAE", "FM"), ("PD", "-"), ("PD-tuned", "-")):
            assert (*key, scenario) in got
    # the baselines fly the same 4 test episodes in every scenario; the PD is not the tuned PD
    assert sum(r["agent"] == "PD" and r["scenario"] == "fixed" for r in rows) == 4
    pd = [float(r["E_y"]) for r in rows if r["agent"] == "PD"]
    tuned = [float(r["E_y"]) for r in rows if r["agent"] == "PD-tuned"]
    assert pd != tuned
    md = (out / "tables.md").read_text()
    for n in (5, 6, 7):
        assert f"Table {n}" in md
    figs = {f.name for f in (out / "figures").iterdir()}
    assert {"learning_curves.png", "timeseries_fixed.png", "timeseries_square.png",
            "timeseries_blinking.png", "boxplot_fixed_F.png", "boxplot_square_FM.png"} <= figs
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):
        ckpt = torch.load(out / "runs" / run / "actor.pt", weights_only=True)
        assert ckpt["agent"] == "MLAE" and ckpt["format"] == checkpoints.CHECKPOINT_FORMAT and ckpt["actor"]["sizes"] == [4, 256, 256, 2]
        # the machine the arithmetic ran on: results are bit-identical only on the same instruction-set path
        made_on = json.loads((out / "runs" / run / "meta.json").read_text())["machine"]
        assert made_on["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        assert made_on["numpy"] == np.__version__ and made_on["numpy_simd"] and made_on["cpu"]
    assert json.loads((out / "runs" / "baselines" / "meta.json").read_text())["machine"] == made_on
    with open(out / "curves.csv", newline="") as f:
        assert {r["run"] for r in csv.DictReader(f)} == {"MLAE-F-s0", "MLAE-FM-s0"}
    assert not list(out.rglob("*.tmp*")), "no temporary file may be left behind"
    assert "Table 5" in p.stdout and "steps/s" in p.stdout


def test_run_experiments_rerun_skips_finished_runs(quick_run):
    out, _ = quick_run
    before = (out / "runs" / "MLAE-F-s0" / "actor.pt").stat().st_mtime_ns
    p = run_cli("--quick", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "finished earlier: skipped" in p.stdout
    assert (out / "runs" / "MLAE-F-s0" / "actor.pt").stat().st_mtime_ns == before


@pytest.mark.parametrize("args, word", [
    (["--agent", "XYZ"], "unknown agent"),
    (["--training", "G"], "unknown training"),
    (["--steps", "0"], "--steps"),
    (["--steps", "-5"], "--steps"),
    (["--seeds", "0"], "--seeds"),
    (["--seed", "-1"], "--seed"),
    (["--jobs", "0"], "--jobs"),
    (["--test-episodes", "0"], "--test-episodes"),
    (["--quick", "--steps", "100"], "conflict"),
    (["--seed", "3", "3"], "given twice"),
    (["--training", "F", "FM", "F"], "given twice"),
    (["--agent", "C", "MLAE", "C"], "given twice"),
    (["--penalty-scale", "0"], "--penalty-scale"),
    (["--exit-horizon", "0"], "--exit-horizon"),
    (["--test-protocol", "paper"], "--test-protocol: unknown test protocol 'paper'"),
    (["--seeds", "4", "--fresh-from", "0"], "splits nothing"),       # no seed below 0: nothing to check
    (["--seed", "5", "6", "--fresh-from", "9"], "splits nothing"),   # every seed below 9: nothing fresh
    (["--seeds", "2", "--independent-check", "nowhere.csv"], "--independent-check"),
])
def test_run_experiments_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, word):
    code, err = cli_in_process([*args, "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert word in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_run_experiments_out_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep me")
    code, err = cli_in_process(["--quick", "--out", str(f)], capsys)
    assert code == 2 and "is a file" in err
    assert f.read_text() == "keep me"


def test_run_experiments_refuses_a_packed_out_or_checkpoints_from(tmp_path, capsys):
    packed = tmp_path / "packed"
    (packed / "runs").mkdir(parents=True)
    (packed / "runs.json").write_text("{}")
    for args in (["--out", str(packed)], ["--checkpoints-from", str(packed), "--out", str(tmp_path / "o")]):
        code, err = cli_in_process(["--quick", *args], capsys)
        assert code == 2 and f"{packed} is packed (runs.json)" in err and "--unpack" in err
    assert sorted(p.name for p in packed.iterdir()) == ["runs", "runs.json"]       # nothing written into it


def test_run_experiments_out_not_writable_is_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):          # root ignores permission bits: use a path under a file instead
            (tmp_path / "f").write_text("")
            target = tmp_path / "f" / "sub"
        else:
            target = ro / "out"
        code, err = cli_in_process(["--quick", "--out", str(target)], capsys)
        assert code == 2 and ("cannot be written" in err or "is a file" in err)
    finally:
        ro.chmod(0o700)


def test_run_experiments_corrupt_or_foreign_checkpoint_is_refused(quick_run, tmp_path, capsys):
    out = copy_of(quick_run, tmp_path)
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):                 # truncate both: the report loads the best one
        p = out / "runs" / run / "actor.pt"
        p.write_bytes(p.read_bytes()[:100])
    code, err = cli_in_process(["--quick", "--out", str(out)], capsys)
    assert code == 2 and "cannot be read" in err and "delete" in err
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):                 # a torch file that is not ours
        torch.save({"something": torch.zeros(1)}, out / "runs" / run / "actor.pt")
    code, err = cli_in_process(["--quick", "--out", str(out)], capsys)
    assert code == 2 and "not a uavtrack checkpoint" in err
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):                 # ours, from before the nets.py networks (format 1)
        torch.save({"actor": {"l1.weight": torch.zeros(256, 4)}, "agent": "MLAE", "training": "F", "seed": 0},
                   out / "runs" / run / "actor.pt")
    code, err = cli_in_process(["--quick", "--out", str(out)], capsys)
    assert code == 2 and "incompatible version" in err and "format 1" in err


def test_run_experiments_results_of_an_incompatible_version_are_refused(quick_run, tmp_path, capsys):
    out = copy_of(quick_run, tmp_path)
    p = out / "runs" / "MLAE-F-s0" / "episodes.csv"
    lines = p.read_text().splitlines()
    p.write_text("\n".join([lines[0].replace("E_y,", "Ey_old,")] + lines[1:]) + "\n")
    code, err = cli_in_process(["--quick", "--out", str(out)], capsys)
    assert code == 2 and "incompatible version" in err


def test_run_experiments_killed_run_resumes_to_identical_results(quick_run, tmp_path):
    """SIGKILL the whole command at a random moment, start it again: same results as uninterrupted."""
    ref, _ = quick_run
    out = tmp_path / "killed"
    delay = np.random.default_rng().uniform(2.0, 7.0)       # a quick run takes 10-30 s: always mid-way
    p = subprocess.Popen([sys.executable, str(HERE / "run_experiments.py"), "--quick", "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    with pytest.raises(subprocess.TimeoutExpired):
        p.wait(timeout=delay)                                 # still running: kill it and its workers
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    done = run_cli("--quick", "--out", str(out))
    assert done.returncode == 0, (delay, done.stderr)
    for f in ("runs/MLAE-F-s0/episodes.csv", "runs/MLAE-FM-s0/episodes.csv", "runs/baselines/episodes.csv",
              "results.csv"):
        assert (out / f).read_bytes() == (ref / f).read_bytes(), (delay, f)
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):
        a = torch.load(out / "runs" / run / "actor.pt", weights_only=True)["actor"]
        b = torch.load(ref / "runs" / run / "actor.pt", weights_only=True)["actor"]
        assert a["sizes"] == b["sizes"] and torch.equal(a["flat"], b["flat"])
    assert not list(out.rglob(".*.tmp*"))


def test_run_experiments_ctrl_c_is_one_line_exit_130_and_resumes(quick_run, tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) mid-training: one line, exit 130,
    workers stopped, no temporary files; the same command then resumes to the uninterrupted results."""
    ref, _ = quick_run
    out = tmp_path / "interrupted"
    # SIG_DFL in the child: a suite started in the background (`pytest &`) passes SIGINT down ignored, and a
    # command started with SIGINT ignored rightly keeps ignoring it
    p = subprocess.Popen([sys.executable, str(HERE / "run_experiments.py"), "--quick", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while not list(out.glob("runs/MLAE-*/")) and time.monotonic() < deadline:     # wait until training runs
        time.sleep(0.2)
    time.sleep(1.0)
    os.killpg(p.pid, signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "rerun the same command to resume" in lines[0] and "Traceback" not in stderr, stderr
    # no worker of that command is left running: a process still exiting goes within moments (on a loaded
    # machine, after the command itself), a leaked worker would still be there
    deadline = time.monotonic() + 10
    while live_processes_in_group(p.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert live_processes_in_group(p.pid) == []
    assert not list(out.rglob(".*.tmp*"))
    done = run_cli("--quick", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert (out / "results.csv").read_bytes() == (ref / "results.csv").read_bytes()


def test_run_experiments_retests_a_checkpoint_without_retraining(quick_run, tmp_path):
    out = copy_of(quick_run, tmp_path)
    results = out / "runs" / "MLAE-F-s0" / "episodes.csv"
    before = results.read_bytes()
    results.unlink()
    p = run_cli("--quick", "--out", str(out), "--training", "F", "--no-report")
    assert p.returncode == 0, p.stderr
    assert "tested the checkpoint" in p.stdout and "steps/s" not in p.stdout      # no training happened
    assert results.read_bytes() == before


def test_run_experiments_checkpoints_from_tests_another_folders_runs_on_more_episodes(quick_run, tmp_path, capsys):
    src, _ = quick_run
    out = tmp_path / "more_episodes"
    p = run_cli("--quick", "--training", "F", "--checkpoints-from", str(src), "--test-episodes", "6",
                "--no-report", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "tested the checkpoint" in p.stdout and "steps/s" not in p.stdout      # no training happened
    run, old = out / "runs" / "MLAE-F-s0", src / "runs" / "MLAE-F-s0"
    assert (run / "curve.csv").read_bytes() == (old / "curve.csv").read_bytes()
    rows = files.read_rows(run / "episodes.csv")
    assert [sum(r["scenario"] == s for r in rows) for s in paper_tests.SCENARIOS] == [6, 6, 6]
    # a checkpoint trained with other settings is refused, not tested under the new ones
    code, err = cli_in_process(["--quick", "--training", "F", "--checkpoints-from", str(src), "--penalty-scale",
                                "2", "--no-report", "--out", str(tmp_path / "other")], capsys)
    assert code == 2 and "made differently" in err and "w_p: 1.0 -> 2.0" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "other" / "runs" / "MLAE-F-s0").exists()                 # nothing copied
    code, err = cli_in_process(["--quick", "--checkpoints-from", str(tmp_path / "none"), "--out", str(out)], capsys)
    assert code == 2 and "no runs/ folder" in err



def test_run_experiments_test_protocol_scores_under_it_and_is_checked_on_reuse(quick_run, tmp_path, monkeypatch):
    # A trained run tested again under pd_fit (the worker of run_experiments, in process): its rows are
    # paper_tests.score's under that protocol, its meta.json names it, and reusing it for nominal is refused.
    src, _ = quick_run
    run = store.RunDir(tmp_path / "runs" / "MLAE-F-s0")
    shutil.copytree(src / "runs" / "MLAE-F-s0", run.path)
    run.episodes.unlink()
    settings = run.read_meta()["settings"]
    rx.train_and_test({"agent": "MLAE", "training": "F", "seed": 0, "run_dir": str(run.path), "settings": settings,
                       "n_test": 4, "protocol": "pd_fit"})
    as_text = lambda rows: [{k: str(v) for k, v in r.items()} for r in rows]
    actor = checkpoints.load_agent(run.path).policy
    assert files.read_rows(run.episodes) == as_text(paper_tests.score(actor, 4, "MLAE", "F", 0, protocol="pd_fit"))
    assert run.read_meta()["test_protocol"] == "pd_fit"
    run.check_finished(settings, 4, "pd_fit")
    with pytest.raises(files.UsageError, match="test protocol: pd_fit -> nominal"):
        run.check_finished(settings, 4, "nominal")
    # the baselines: the paper's PD with the protocol's gains for it (the tuned PD's search stubbed out)
    monkeypatch.setattr(rx.baselines, "tune_pd", lambda: ut.PDGains())
    base = store.RunDir(tmp_path / "runs" / "baselines")
    rx.fly_baselines(base, 4, "pd_fit")
    pd_rows = [r for r in files.read_rows(base.episodes) if r["agent"] == "PD"]
    assert pd_rows == as_text(paper_tests.score(ut.pd_policy(pr.PROTOCOLS["pd_fit"].pd_gains()), 4, "PD", "-",
                                                protocol="pd_fit"))
    with pytest.raises(files.UsageError, match="test protocol: pd_fit -> nominal"):
        rx.fly_baselines(base, 4, "nominal")


def test_fidelity_study_retests_the_stored_actors_resumably_and_summarises_the_rungs(quick_run, tmp_path, capsys):
    from experiments import fidelity as xf
    src, out = quick_run[0], tmp_path / "fid"
    args = ["--grid", str(src), "--rungs", "nominal", "latency_100ms", "--n-test", "4", "--out", str(out)]
    assert xf.main(args) == 0
    # the nominal re-test of each actor is its run's own test, row for row
    rows = xf.rung_rows(out / "nominal")
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):
        ref = files.read_rows(src / "runs" / run / "episodes.csv")
        mine = [r for r in rows if f"{r['agent']}-{r['training']}-s{r['seed']}" == run]
        assert [(r["E_y"], r["E_z"], r["exited"]) for r in mine] == [(r["E_y"], r["E_z"], r["exited"]) for r in ref]
    assert {r["agent"] for r in rows} == {"MLAE", *xf.BASELINE_LABELS}
    delayed = xf.rung_rows(out / "latency_100ms")
    assert [r["E_y"] for r in delayed if r["agent"] == "PD"] != [r["E_y"] for r in rows if r["agent"] == "PD"]
    md = (out / "summary.md").read_text()
    assert "| latency_100ms |" in md and "## What becomes of the nominal verdicts" in md
    # each claim row ends with its tally over the two rungs (H/✗/≈/?), which sums to the rungs
    row = next(ln for ln in md.splitlines() if ln.startswith("| MLAE-F beats the PID-tuned on the fixed target |"))
    assert sum(map(int, row.rstrip(" |").rsplit("| ", 1)[1].split("/"))) == 2
    capsys.readouterr()
    assert xf.main(args) == 0 and "0 run(s) re-tested, 2 earlier" in capsys.readouterr().out      # resumed
    # the rows live once: a finished rung is packed, its run files in runs.csv (experiments.pack)
    assert sorted(p.name for p in (out / "nominal").iterdir()) == ["baselines.csv", "runs.csv", "tuned.json"]
    stem, lines = next(iter(pack.rung_files(out / "nominal").items()))
    (out / "nominal" / "runs").mkdir()
    (out / "nominal" / "runs" / ("copy__" + stem.split("__")[1] + ".csv")).write_bytes(b"".join(lines))
    with pytest.raises(files.UsageError, match="appears twice"):   # the same run under two names: refused
        xf.rung_rows(out / "nominal")
    assert xf.main(["--rungs", "latency_99ms", "--out", str(out)]) == 2
    assert "latency_99ms" in capsys.readouterr().err
