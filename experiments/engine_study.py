"""The point mass (quad_dynamics) against a rigid-body engine (ladder.engine, PyFlyt on PyBullet):
attitude lags, step responses, and the paper's tests re-flown in the engine, each beside the point mass
on the same episodes (camera noise and all).

    python -m experiments.engine_study lags                         # -> results/realparts/engine_lags.json
    python -m experiments.engine_study retest matched PD MLAE-F-s14 --n 8 --scenarios fixed square
                                              # -> results/realparts/engine_matched__<label>__n8.csv
    python -m experiments.engine_study cost                         # -> engine_batch_cost.json (one Aviary per batch?)
    python -m experiments.engine_study summary                      # -> results/realparts/engine_summary.md

A label is PD (the paper's PD, uavtrack.PDGains()) or a run of results/paper20/runs (its selected actor, as
experiments.fidelity.actor_of loads it); `pointmass` as the setting flies quad_dynamics on the same episodes.
Each re-test file holds the rows of results.csv (paper_tests.FIELDS) of one label in one world; beside it
engine_<world>__<label>.timing.json keeps its wall time and the engine's time per control step per UAV.

Agreement, stated before the runs: the matched engine agrees with the point mass where, on every scenario
and axis, the mean E over the episodes is within TOLERANCE_REL of the point mass's or TOLERANCE_CM,
whichever is larger.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import baselines
import paper_tests
import quad_dynamics as qd
import scenarios as sc
import uavtrack as ut
import ladder
from ladder import engine as eng
from ladder import fidelity as fd
from experiments import files, provenance
from experiments.fidelity import actor_of, tuned_pd
from experiments.files import RESULT_FIELDS
from experiments.store import RunDir

OUT = Path(__file__).resolve().parent.parent / "results" / "realparts"
GRID = Path(__file__).resolve().parent.parent / "results" / "paper20"
TOLERANCE_REL, TOLERANCE_CM = 0.10, 0.5
WORLDS = ("pointmass", *eng.SETTINGS, "pointmass_lag", "pointmass_stocklike")
STOCK_LAG_S = 0.5          # the stock autopilot's fitted roll lag (engine_lags.json: 0.499 s)
POINT_MASSES = {"pointmass": qd.QuadConfig(),
                "pointmass_lag": qd.QuadConfig(tau_attitude_s=STOCK_LAG_S),   # the stock lag alone
                # as near the stock engine as a point mass goes: its lag, no linear drag (the stock body drag is
                # quadratic, 0.027 v|v| per unit mass), the motors' 10 ms for the thrust lag
                "pointmass_stocklike": qd.QuadConfig(tau_attitude_s=STOCK_LAG_S, drag_coeff_kgps=0.0, tau_thrust_s=0.01)}
ENGINE_SEED = eng.WORLD_SEED


# --------------------------------------------------------------------------- lags and step responses

def fit_lag(t: np.ndarray, x: np.ndarray, target: float) -> float:
    """The time constant tau of the first-order step response x = target (1 - e^{-t/tau}) nearest `x`
    in least squares (golden-section search on log tau over 1 ms .. 10 s)."""
    cost = lambda lt: float(np.sum((x - target * (1.0 - np.exp(-t / np.exp(lt)))) ** 2))
    a, b, g = np.log(1e-3), np.log(10.0), (np.sqrt(5.0) - 1) / 2
    for _ in range(80):
        c, d = b - g * (b - a), a + g * (b - a)
        a, b = (a, d) if cost(c) < cost(d) else (c, b)
    return float(np.exp(0.5 * (a + b)))


def _fly(step, state, accel, yaw_rate, duration_s, dt_s, cfg):
    """A held command flown for `duration_s` in steps of `dt_s`: the states after each step."""
    out = []
    for _ in range(int(round(duration_s / dt_s))):
        state = step(state, accel, yaw_rate, dt_s, cfg)
        out.append(state)
    return out


def roll_step(world: str, accel_y_mps2: float = 1.0, duration_s: float = 1.5, seed: int = ENGINE_SEED,
              cfg: qd.QuadConfig = qd.QuadConfig(), **engine_kwargs) -> dict:
    """From hover, a step in commanded lateral acceleration: the roll response at the engine's control rate,
    its set-point (the IK's), and the fitted first-order lag."""
    step = qd.step if world == "pointmass" else eng.Engine(world, seed, **engine_kwargs).step
    dt = 1.0 / eng.CONTROL_HZ if world != "pointmass" else cfg.physics_dt_s
    accel = np.array([[0.0, accel_y_mps2, 0.0]])
    states = _fly(step, qd.QuadState.hover(np.array([[0.0, 0.0, 1.0]])), accel, np.zeros(1), duration_s, dt, cfg)
    t = dt * np.arange(1, len(states) + 1)
    roll = np.array([s.roll[0] for s in states])
    roll_sp = float(qd.inverse_kinematics(accel, cfg)[1][0])
    return {"t_s": t, "roll": roll, "roll_sp": roll_sp, "tau_s": fit_lag(t, roll, roll_sp)}


def accel_step(world: str, accel_y_mps2: float = 1.0, duration_s: float = 3.0, seed: int = ENGINE_SEED,
               cfg: qd.QuadConfig = qd.QuadConfig()) -> np.ndarray:
    """From hover, a held lateral acceleration command: the position after each 0.1 s step, (K, 3)."""
    step = qd.step if world == "pointmass" else eng.Engine(world, seed).step
    accel = np.array([[0.0, accel_y_mps2, 0.0]])
    states = _fly(step, qd.QuadState.hover(np.array([[0.0, 0.0, 1.0]])), accel, np.zeros(1), duration_s, 0.1, cfg)
    return np.array([s.pos[0] for s in states])


def pd_position_step(world: str, step_m=(0.5, 0.3), duration_s: float = 10.0, seed: int = ENGINE_SEED,
                     gains: ut.PDGains = ut.PDGains(), env_cfg: ut.EnvConfig = ut.EnvConfig(),
                     cfg: qd.QuadConfig = qd.QuadConfig()) -> np.ndarray:
    """From hover at the PD's distance, a fixed target `step_m` (y, z) away, the paper's PD on the true
    relative state (no camera) as the env applies it (uavtrack.pd_accel for x, pd_action for y, z, the yaw
    loop): the relative position (target - UAV) after each control step, (K, 3)."""
    step = qd.step if world == "pointmass" else eng.Engine(world, seed).step
    target = np.array([[env_cfg.x_tag_m, step_m[0], 1.0 + step_m[1]]])
    state = qd.QuadState.hover(np.array([[env_cfg.x_tag_m - env_cfg.d_ref_m, 0.0, 1.0]]))
    out = []
    for _ in range(int(round(duration_s / env_cfg.dt_s))):
        O = np.concatenate([target - state.pos, -state.vel, np.zeros((1, 3))], axis=1)
        accel = ut.pd_accel(O, gains, env_cfg)
        accel[:, 1:] = env_cfg.max_accel_mps2 * ut.pd_action(O, gains, env_cfg)
        state = step(state, accel, -gains.kp_yaw * state.yaw, env_cfg.dt_s, cfg)
        out.append((target - state.pos)[0])
    return np.array(out)


def lags_and_steps() -> dict:
    """The point mass's and the engine's fitted roll lags and step responses, with the differences."""
    worlds = ("pointmass", *eng.SETTINGS)
    out = {"roll_lag_s": {w: roll_step(w)["tau_s"] for w in worlds}}
    acc = {w: accel_step(w) for w in worlds}
    pd = {w: pd_position_step(w) for w in worlds}
    rms = lambda e: 100.0 * np.sqrt(np.mean(e ** 2, axis=0))
    for w in eng.SETTINGS:
        out[f"accel_step_{w}"] = {"y_end_m": float(acc[w][-1, 1]), "y_end_pointmass_m": float(acc["pointmass"][-1, 1]),
                                  "max_dev_cm": (100 * np.abs(acc[w] - acc["pointmass"]).max(axis=0)).tolist()}
        out[f"pd_step_{w}"] = {"E_cm": rms(pd[w][:, 1:]).tolist(), "E_pointmass_cm": rms(pd["pointmass"][:, 1:]).tolist(),
                               "max_dev_cm": (100 * np.abs(pd[w] - pd["pointmass"]).max(axis=0)).tolist()}
    return out


def batch_cost(sizes=(1, 16), seed: int = ENGINE_SEED, cfg: qd.QuadConfig = qd.QuadConfig()) -> dict:
    """One Aviary per episode or one for the batch: for each batch size, the wall time to build the
    Aviary and fly its first control step, and the time per control step per UAV over 1 s of a held
    lateral command (matched)."""
    out = {}
    for n in sizes:
        t0, e = time.perf_counter(), eng.Engine("matched", seed)
        s = e.step(qd.QuadState.hover(np.c_[np.zeros(n), np.zeros(n), np.ones(n)]), np.zeros((n, 3)), np.zeros(n),
                   1.0 / eng.CONTROL_HZ, cfg)
        build, e.seconds, e.control_steps = time.perf_counter() - t0, 0.0, 0
        for _ in range(10):
            s = e.step(s, np.c_[np.zeros(n), np.ones(n), np.zeros(n)], np.zeros(n), 0.1, cfg)
        out[str(n)] = {"build_s": round(build, 2), "ms_per_control_step_per_uav": round(1e3 * e.seconds / (e.control_steps * n), 2)}
        e.close()
    return out


# --------------------------------------------------------------------------- re-tests

BASELINE_LABELS = ("PD", "PD-tuned", "PID-tuned")   # the paper's PD; the grid's tuned PD and the ladder's nominal PID
LAG_PD = "PD-retuned@autopilot_0.5"      # the PD the fidelity study re-tuned at the stock autopilot's measured lag


def policy_of(label: str):
    """(policy, (agent, training, seed) label of the rows, env_cfg) of a baseline or a run of the grid.
    PD-tuned is the grid's tuned PD; PID-tuned the PID the fidelity study tuned in the nominal world
    (results/fidelity/nominal/tuned.json): both tuned on the point mass, as the ladder's frozen baselines.
    The ladder's fourth, the PD re-tuned in the rung, is the tuned PD here (re-tuning in the engine is not run);
    LAG_PD is the PD re-tuned in the rung autopilot_0.5 (results/fidelity/autopilot_0.5/tuned.json)."""
    if label == "PD":
        return ut.pd_policy(ut.PDGains()), ("PD", "-", 0), ut.EnvConfig()
    if label == "PD-tuned":
        return ut.pd_policy(tuned_pd(GRID)), ("PD-tuned", "-", 0), ut.EnvConfig()
    tuned = lambda rung, name: json.loads((GRID.parent / "fidelity" / rung / "tuned.json").read_text())[name]
    if label == LAG_PD:
        return ut.pd_policy(files.gains(ut.PDGains, tuned("autopilot_0.5", "PD-retuned"))), (LAG_PD, "-", 0), ut.EnvConfig()
    if label == "PID-tuned":
        pid = files.gains(baselines.PIDGains, tuned("nominal", "PID-tuned"))
        return baselines.PIDPolicy(pid), ("PID-tuned", "-", 0), ut.EnvConfig()
    path = GRID / "runs" / label
    if not (path / "actor.pt").exists():
        raise files.UsageError(f"no actor for {label!r}: {path / 'actor.pt'} does not exist (give one of "
                               f"{(*BASELINE_LABELS, LAG_PD)} or a run of {GRID / 'runs'})")
    return actor_of(RunDir(path))


def score(policy, labels: tuple, n_test: int, scenarios=sc.SCENARIOS, env_cfg: ut.EnvConfig = ut.EnvConfig(),
          quad_cfg: qd.QuadConfig = qd.QuadConfig(), world=None) -> list:
    """paper_tests.score's rows of one policy, on the given scenarios only (each flown as score flies it),
    in the point mass or in `world` (a ladder.World, e.g. one an Engine flies)."""
    rows = []
    for scenario in scenarios:
        res = ut.evaluate(policy, paper_tests.episodes(scenario, n_test), sc.TEST_STEPS[scenario],
                          seed=sc.TEST_SEEDS[scenario], env_cfg=env_cfg, quad_cfg=quad_cfg,
                          draw_keys=np.arange(n_test), world=world)
        rows += paper_tests.episode_rows(labels, scenario, res["E"], res["E_meas"], res["exited"])
    return rows


def retest(world: str, label: str, n_test: int, scenarios=sc.SCENARIOS, out: Path = OUT) -> Path:
    """One label's rows on the scenarios' test episodes in one world, written to
    engine_<world>__<label>__n<n_test>.csv, its cost beside it (.timing.json)."""
    if world not in WORLDS:
        raise files.UsageError(f"world must be one of {WORLDS}, got {world!r}")
    bad = [x for x in scenarios if x not in sc.SCENARIOS]
    if bad:
        raise files.UsageError(f"unknown scenario(s) {bad}: choose from {sc.SCENARIOS}")
    policy, labels, env_cfg = policy_of(label)
    t0 = time.perf_counter()
    if world in POINT_MASSES:
        rows, per_step = score(policy, labels, n_test, scenarios, env_cfg, POINT_MASSES[world]), None
    else:
        engine = eng.Engine(world, ENGINE_SEED)         # ladder.world(f"engine_{world}")'s engine, kept for its timing
        rows = score(policy, labels, n_test, scenarios, env_cfg,
                     world=ladder.World(fd.NOMINAL, f"engine_{world}", airframe=lambda: engine.step))
        per_step = engine.seconds / (engine.control_steps * n_test)
        engine.close()
    seconds = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"engine_{world}__{label}__n{n_test}.csv"
    files.write_csv(path, rows, RESULT_FIELDS)
    files.write_json(path.with_suffix(".timing.json"), {"n_test": n_test, "scenarios": list(scenarios),
                                                       "seconds": round(seconds, 1),
                                                       "s_per_control_step_per_uav": per_step})
    print(f"[{world}] {label}: {n_test} episodes of {', '.join(scenarios)} in {seconds:.0f} s", flush=True)
    return path


# --------------------------------------------------------------------------- summary

def means(rows: list) -> dict:
    """{(agent, training, seed): {scenario: (mean E_y, mean E_z, exits, episodes)}} of result rows."""
    out = {}
    for r in rows:
        out.setdefault((r["agent"], r["training"], str(r["seed"])), {}).setdefault(r["scenario"], []).append(r)
    return {k: {s: (np.mean([float(x["E_y"]) for x in rs]), np.mean([float(x["E_z"]) for x in rs]),
                    sum(int(x["exited"]) for x in rs), len(rs)) for s, rs in v.items()} for k, v in out.items()}


def mean_errors(path: Path) -> dict:
    """{scenario: (mean E_y, mean E_z, exits, episodes)} of one re-test file (one label's rows)."""
    found = means(files.read_rows(path))
    if len(found) != 1:
        raise files.UsageError(f"{path} holds the rows of {len(found)} labels, not one: re-test it")
    return next(iter(found.values()))


def cell_text(m) -> str:
    """A mean cell as the summaries print it: 'E_y / E_z (exits/episodes)', or '–' for none."""
    return "–" if m is None else f"{m[0]:.2f} / {m[1]:.2f} ({m[2]}/{m[3]})"


def committed_diff(path: Path, committed: Path) -> float | None:
    """The largest |E| difference (cm) between a point-mass re-test file and the committed rows of the same
    agent, training and seed on the same episodes (None when the committed file has none)."""
    mine = files.read_rows(path)
    key = lambda r: (r["agent"], r["training"], str(r["seed"]), r["scenario"], str(r["episode"]))
    ref = {key(r): r for r in files.read_rows(committed)} if committed.exists() else {}
    pairs = [(r, ref[key(r)]) for r in mine if key(r) in ref]
    if not pairs or len(pairs) != len(mine):
        return None
    return max(abs(float(a[k]) - float(b[k])) for a, b in pairs for k in ("E_y", "E_z"))


def agrees(engine: tuple, point: tuple) -> bool:
    """An engine's mean cell agrees with the point mass's: E_y and E_z each within TOLERANCE_REL or
    TOLERANCE_CM (the larger) of it."""
    return all(abs(e - p) <= max(TOLERANCE_REL * p, TOLERANCE_CM) for e, p in zip(engine[:2], point[:2]))


def retest_cells(out: Path = OUT) -> dict:
    """{(world, label, episodes): {scenario: mean cell}} of every re-test file engine_<world>__<label>__n<n>.csv."""
    found = {}
    for p in sorted(out.glob("engine_*__*.csv")):
        world, label, n = p.stem.removeprefix("engine_").split("__")
        found[(world, label, int(n.removeprefix("n")))] = mean_errors(p)
    return found


def _cost_section(out: Path, timing: dict) -> list:
    """The re-tests' cost, each row with the commit that committed its timing, and the batch cost."""
    lines = []
    lines += ["", "## Cost", "", "Each row as the code of the commit that committed its timing made it (`git log` of its "
              ".timing.json; a rerun of the re-test writes it anew); rows of different commits are not one code's "
              "cost.", "",
              "| re-test | scenarios | episodes per scenario | wall time (s) | engine per control step per UAV (ms) "
              "| committed in |", "| --- | --- | --- | --- | --- | --- |"]
    for key, t in sorted(timing.items()):
        per = "–" if t["s_per_control_step_per_uav"] is None else f"{1000 * t['s_per_control_step_per_uav']:.2f}"
        made = provenance.committed_in(out / f"engine_{key}.timing.json")
        lines.append(f"| {' '.join(key.split('__')[:2])} | {', '.join(t['scenarios'])} | {t['n_test']} | "
                     f"{t['seconds']} | {per} | {made} |")
    bc = out / "engine_batch_cost.json"
    if bc.exists():
        c = json.loads(bc.read_text())
        lines += ["", f"One Aviary per batch or per episode (`cost`, committed in {provenance.committed_in(bc)}): "
                  + "; ".join(
            f"{n} UAV(s): build {v['build_s']} s, {v['ms_per_control_step_per_uav']} ms per control step per UAV"
            for n, v in c.items()) + ". The re-tests fly each scenario's episodes in one Aviary, 10 m apart."]
    return lines


def summary(out: Path = OUT) -> str:
    csvs = sorted(out.glob("engine_*__*.csv"))
    cells = retest_cells(out)
    keys = sorted({(lab, n) for _, lab, n in cells}, key=lambda k: (k[1], k[0] != "PD", k[0]))
    lags = json.loads((out / "engine_lags.json").read_text()) if (out / "engine_lags.json").exists() else None
    timing = {p.name.removeprefix("engine_").removesuffix(".timing.json"): json.loads(p.read_text())
              for p in sorted(out.glob("engine_*__*.timing.json"))}
    code = [Path(__file__), Path(eng.__file__), Path(qd.__file__), Path(ut.__file__), Path(paper_tests.__file__)]
    lines = ["# The point mass against a rigid-body engine (PyFlyt QuadX on PyBullet)", "",
             provenance.inputs_line(code + csvs, out), "",
             "Worlds: `pointmass` (quad_dynamics), `matched` (the engine with the point mass's attitude lag, thrust "
             "lag and linear drag as far as it allows), `stock` (the engine's own airframe, drag and attitude loop), "
             f"`pointmass_lag` (the point mass with the stock autopilot's {STOCK_LAG_S} s attitude lag: the lag's effect "
             "alone), `pointmass_stocklike` (that lag, no linear drag, a 10 ms thrust lag: the point mass as near the "
             "stock engine as it goes); "
             "experiments/engine.py says what each sets and what could not be matched.  Every cell is flown on the "
             "same test episodes (paper_tests.episodes, camera noise seeded by the test seeds).", ""]
    if lags:
        lag = lags["roll_lag_s"]
        lines += ["## Attitude lag and step responses", "",
                  f"Roll response to a 1 m/s^2 lateral-acceleration step from hover, first-order lag fitted over "
                  f"1.5 s: point mass {lag['pointmass']:.3f} s, matched engine {lag['matched']:.3f} s, "
                  f"**stock autopilot {lag['stock']:.3f} s** (QuadConfig.tau_attitude_s = "
                  f"{qd.QuadConfig().tau_attitude_s} s).", "",
                  "| world | lateral step: y after 3 s (point mass) | max deviation x, y, z (cm) | PD position step "
                  "(0.5 m y, 0.3 m z): E_y, E_z over 10 s (point mass) | max deviation x, y, z (cm) |",
                  "| --- | --- | --- | --- | --- |"]
        for w in eng.SETTINGS:
            a, p = lags[f"accel_step_{w}"], lags[f"pd_step_{w}"]
            lines.append(f"| {w} | {a['y_end_m']:.3f} m ({a['y_end_pointmass_m']:.3f}) | "
                         f"{', '.join(f'{v:.1f}' for v in a['max_dev_cm'])} | {p['E_cm'][0]:.2f}, {p['E_cm'][1]:.2f} "
                         f"({p['E_pointmass_cm'][0]:.2f}, {p['E_pointmass_cm'][1]:.2f}) | "
                         f"{', '.join(f'{v:.1f}' for v in p['max_dev_cm'])} |")
        lines.append("")
    lines += ["## Agreement of the matched engine (tolerance stated before the runs)", "",
              f"Holds where the mean E of the matched engine is within {TOLERANCE_REL:.0%} or {TOLERANCE_CM} cm "
              f"(the larger) of the point mass's, on the same episodes.", "",
              "| label | scenario | n | E_y point mass | E_y matched | E_z point mass | E_z matched | holds |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for lab, n_test in keys:
        pm, mt = cells.get(("pointmass", lab, n_test)), cells.get(("matched", lab, n_test))
        if not pm or not mt:
            continue
        for scenario in sc.SCENARIOS:
            if scenario in pm and scenario in mt:
                (py, pz, _, n), (my, mz, _, _) = pm[scenario], mt[scenario]
                ok = agrees(mt[scenario], pm[scenario])
                lines.append(f"| {lab} | {scenario} | {n} | {py:.2f} | {my:.2f} | {pz:.2f} | {mz:.2f} | "
                             f"{'yes' if ok else 'no'} |")
    lines += ["", "## Re-tests: mean E_y / E_z (cm) and exits, per world", "",
              "| label (episodes) | scenario | " + " | ".join(WORLDS) + " |", "| --- | --- | " + " | ".join("---" for _ in WORLDS) + " |"]
    for lab, n_test in keys:
        for scenario in sc.SCENARIOS:
            c = [cells.get((w, lab, n_test), {}).get(scenario) for w in WORLDS]
            if any(c):
                lines.append(f"| {lab} ({n_test}) | {scenario} | " + " | ".join(cell_text(x) for x in c) + " |")
    committed = GRID.parent / "paper" / "results.csv"
    diffs = {lab: committed_diff(out / f"engine_pointmass__{lab}__n32.csv", committed)
             for lab, n_test in keys if n_test == 32 and (out / f"engine_pointmass__{lab}__n32.csv").exists()}
    if diffs:
        lines += ["", "The point mass's rows against the committed rows of `results/paper/results.csv` (the same actors "
                  "and 32 episodes): largest |E| difference " + ", ".join(
                      f"{lab} {'–' if d is None else f'{d:.4f} cm'}" for lab, d in diffs.items()) + "."]
    lines += _cost_section(out, timing)
    lines += ["", f"A control step is 1/{eng.CONTROL_HZ} s (two {eng.PHYSICS_HZ} Hz physics steps); the times are "
              "wall times on a shared 2-core machine."]
    text = "\n".join(lines) + "\n"
    (out / "engine_summary.md").write_text(text)
    return text


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("lags")
    sub.add_parser("cost")
    r = sub.add_parser("retest")
    r.add_argument("world", choices=WORLDS)
    r.add_argument("labels", nargs="+")
    r.add_argument("--n", type=int, default=32)
    r.add_argument("--scenarios", nargs="+", default=list(sc.SCENARIOS))
    sub.add_parser("summary")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)                  # the actors' small matmuls: one thread is fastest on a shared machine
    if a.cmd == "cost":
        OUT.mkdir(parents=True, exist_ok=True)
        files.write_json(OUT / "engine_batch_cost.json", batch_cost())
        print((OUT / "engine_batch_cost.json").read_text())
    elif a.cmd == "lags":
        OUT.mkdir(parents=True, exist_ok=True)
        files.write_json(OUT / "engine_lags.json", lags_and_steps())
        print(json.dumps(json.loads((OUT / "engine_lags.json").read_text()), indent=1))
    elif a.cmd == "retest":
        for label in a.labels:
            retest(a.world, label, a.n, a.scenarios)
    else:
        print(summary())


if __name__ == "__main__":
    try:
        main()
    except files.UsageError as e:
        sys.exit(f"error: {e}")
