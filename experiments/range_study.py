"""A tracker for a UAV known only as a range (decision 33): agents trained across the range of worlds
`ladder.ranges.RANGES["ranges"]` against a PD and a PID tuned over the same range, the PID tuned in
each world (the ceiling) and the frozen agent of the nominal world, on held-out worlds.

    python -m experiments.range_study tune                 # -> results/ranges/tuned.json (robust PD, PID; ceilings)
    python -m experiments.range_study retest WORLD ...     # -> results/ranges/worlds/<WORLD>.csv (resumable)
    python -m experiments.range_study retest WORLD --arm ARM   # one arm flown anew, its rows replaced
    python -m experiments.range_study summary              # -> results/ranges/summary.md, curves.png

The arms are run_experiments grids under results/ranges/arms/<arm>/, trained in the world "ranges"
with their own flags (`ARMS`, `arm_command`; each run's meta.json records them); the pilot that chose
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
import csv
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
from experiments import claims, files, provenance, verdicts
from experiments.files import RESULT_FIELDS

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "results" / "ranges"
RANGE = "ranges"                                  # the training distribution's world (ladder.ranges.RANGES)
FROZEN_GRID = ROOT / "results" / "paper20"        # the frozen agents: trained in the nominal world
FROZEN = "MLAE-F"
# Held-out worlds, never used in training, tuning or selection; "inside" the range or just outside it.
INSIDE = ("nominal", "latency_100ms", "latency_150ms", "autopilot_0.3", "autopilot_0.5", "wind_1.5",
          "realistic_calibrated", "detector_apriltag", "engine_matched", "engine_stock")
OUTSIDE = ("autopilot_0.6", "latency_200ms")
HELD_OUT = INSIDE + OUTSIDE
EXPENSIVE = ("detector_apriltag", "engine_matched", "engine_stock")   # the real parts: the chosen arm (others by --arm)
# The ceiling PID is tuned in the world; where a gain search cannot fly (the detector renders every frame,
# the engine steps a rigid body), in the cheap world that stands for it (the detector: the camera model's
# world; the matched engine: the point mass; the stock engine: the point mass at its 0.5 s lag).
CEILING_TUNED_IN = {"detector_apriltag": "nominal", "engine_matched": "nominal", "engine_stock": "autopilot_0.5"}
BASELINES = ("PD-range", "PID-range", "PID-ceiling")
H16 = "--action-history 16 --state-history 16"
ARMS = {   # arm -> (training, world trained in, steps, its other run_experiments flags); the arm's folder arms/<arm>/
    "MLAE-F-h16s16": ("F", RANGE, 100_000, f"--agent MLAE {H16}"),               # the design: k = 16
    "MLAE-F-h0": ("F", RANGE, 100_000, "--agent MLAE"),                          # ablation: no history (k = 0)
    "MLAE-F-h16s16-20k": ("F", RANGE, 20_000, f"--agent MLAE {H16}"),            # ablation: the paper's budget
    "MLAE-F-h16s16-rungs": ("F", "randomised", 100_000, f"--agent MLAE {H16}"),  # ablation: a pick among rungs
    "MLAE-F-h8s8": ("F", RANGE, 100_000, "--agent MLAE --action-history 8 --state-history 8"),   # pilot: k = 8
    "MLAE-FM-h8s8": ("FM", RANGE, 100_000, "--agent MLAE --action-history 8 --state-history 8"),  # pilot: FM
    "CA-F-h16s16": ("F", RANGE, 100_000, f"--agent CA {H16}"),                   # reward: combined + achievement
    "C-F-h16s16": ("F", RANGE, 100_000, f"--agent C {H16}"),                     # reward: classical
    # cost: N UAVs in lockstep, a TD3 update every K transitions, a batch of B (training.TrainConfig)
    "MLAE-F-h16s16-n8u8": ("F", RANGE, 100_000, f"--agent MLAE {H16} --vehicles 8 --update-every 8"),
    "MLAE-F-h16s16-n8u4": ("F", RANGE, 100_000, f"--agent MLAE {H16} --vehicles 8 --update-every 4"),
    "MLAE-F-h16s16-n8u4-b512": ("F", RANGE, 100_000,                                                 # pilot only
                                f"--agent MLAE {H16} --vehicles 8 --update-every 4 --batch-size 512"),
    "MLAE-F-h16s16-n4u2": ("F", RANGE, 100_000, f"--agent MLAE {H16} --vehicles 4 --update-every 2"),
}
CHOSEN = "MLAE-F-h16s16"
ANSWERED = (CHOSEN, "CA-F-h16s16")       # the arms flown in every held-out world (the others: the cheap ones)


def arm_command(arm: str, seeds: str = "--seeds 10") -> str:
    """The command that trains (or resumes) an arm and merges its report."""
    training, world, steps, flags = ARMS[arm]
    return (f"python run_experiments.py {flags} --training {training} --train-fidelity {world} --hidden 64 "
            f"--steps {steps} {seeds} --out results/ranges/arms/{arm}")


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


def arm_runs(arm: str, out: Path = OUT) -> list:
    """The run folders of an arm with a selected actor, seed order."""
    return sorted((p.parent for p in (out / "arms" / arm / "runs").glob("*/actor.pt")),
                  key=lambda p: checkpoints.parse_run_name(p.name)[2])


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
        kept = [r for r in read_rows(path) if r["agent"] != arm]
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


# --------------------------------------------------------------------------- the claims and the summary

def claims_of(arm: str) -> list:
    """The range agent against each rival, per scenario and axis: "`arm` has less error than ..."."""
    rivals = {"PID-range": "the PID tuned over the range", "PD-range": "the PD tuned over the range",
              "PID-ceiling": "the PID tuned in the world (the ceiling)", f"{FROZEN}-frozen": "the frozen agent"}
    out = []
    for rival, words in rivals.items():
        for scenario in sc.SCENARIOS:
            for axis in ("y", "z"):
                t = ARMS[arm][0] if arm in ARMS else "F"
                rt = "F" if rival.endswith("-frozen") else t          # the frozen agent is MLAE-F
                out.append(claims.Claim(f"{arm} has less {axis.upper()} error than {words} on the {scenario} test",
                                        "(ours) decision 33", "less", ((arm, t, scenario, axis),
                                                                       (rival, rt, scenario, axis)), ours=True))
    return out


def read_rows(path: Path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def world_verdicts(rows: list, arm: str) -> dict:
    """{(rival, scenario, axis): Verdict or None} of the arm's claims on one world's rows."""
    cells = verdicts.Cells(rows)
    return {(c.args[1][0], c.args[0][2], c.args[0][3]): verdicts.judge(cells, c) for c in claims_of(arm)}


def cell_median(rows: list, label: str, scenario: str, axis: str) -> float | None:
    """The grid's cell: median over seeds of each seed's median test error (cm)."""
    per_seed = {}
    for r in rows:
        if r["agent"] == label and r["scenario"] == scenario:
            per_seed.setdefault(r["seed"], []).append(float(r[f"E_{axis}"]))
    return float(np.median([np.median(v) for v in per_seed.values()])) if per_seed else None


SYMBOL = {"holds": "H", "does not hold": "✗", "equivalent": "≈", "inconclusive": "?"}


def curves(out: Path = OUT) -> dict:
    """{arm: (steps, validation E (seeds, points))} of every arm's learning curves (runs/*/curve.csv)."""
    got = {}
    for arm_dir in sorted((out / "arms").glob("*")):
        runs = sorted(arm_dir.glob("runs/*/curve.csv"))
        series = [read_rows(p) for p in runs]
        if not series:
            continue
        n = min(len(s) for s in series)
        steps = np.array([int(r["step"]) for r in series[0][:n]])
        got[arm_dir.name] = (steps, np.array([[float(r["val_E_cm"]) for r in s[:n]]
                                                                         for s in series]))
    return got


def flatness(steps: np.ndarray, val: np.ndarray) -> float:
    """The change of the seeds' mean validation error over the last fifth of training, relative to its
    value there (negative: still improving): (mean over the last tenth - mean over the tenth before) / the latter."""
    t = steps[-1]
    late, before = val[:, steps > 0.9 * t].mean(), val[:, (steps > 0.8 * t) & (steps <= 0.9 * t)].mean()
    return float((late - before) / before)


def plot_curves(got: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, (steps, val) in got.items():
        ax.plot(steps / 1000, np.median(val, axis=0), label=f"{name} ({len(val)} seeds)")
    ax.set_xlabel("env steps (thousands)")
    ax.set_ylabel("validation E over the range, median of seeds (cm)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Learning curves in the range (python -m experiments.range_study summary)")
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)


def scenario_wins(v: dict, rival: str) -> list:
    """The scenarios where the claim against `rival` holds on both axes (Y and Z)."""
    return [s for s in sc.SCENARIOS if all(v[(rival, s, a)] is not None and v[(rival, s, a)].verdict == "holds"
                                           for a in ("y", "z"))]


def answer(out: Path, worlds: list, arm: str = CHOSEN) -> list:
    """The answer to the user's question, from the chosen arm's verdicts: in how many of the held-out worlds
    inside the range it beats the range-tuned PID (both axes) on at least 2 of the 3 scenarios, and the
    ceiling PID likewise; where it falls short."""
    inside = [w for w in worlds if w in INSIDE]
    if not inside:
        return []
    rows = {w: read_rows(out / "worlds" / f"{w}.csv") for w in inside}
    v = {w: world_verdicts(r, arm) for w, r in rows.items() if any(x["agent"] == arm for x in r)}
    L = [f"### {arm}", "",
         f"Does `{arm}` (one policy, trained across the range) beat the PID tuned over the same range, and the PID "
         f"tuned for each world, on worlds it never saw? The goal: on at least 2 of the 3 scenarios (both axes "
         f"holding) in every held-out world inside the range. Flown so far: {len(v)} of the {len(INSIDE)} inside "
         "worlds.", "", "| rival | worlds where the goal is met | worlds where it is not (scenarios won) |",
         "| --- | --- | --- |"]
    for rival in ("PID-range", "PD-range", "PID-ceiling", f"{FROZEN}-frozen"):
        won = {w: scenario_wins(x, rival) for w, x in v.items()}
        met = [w for w, s in won.items() if len(s) >= 2]
        short = [f"{w} ({', '.join(s) or 'none'})" for w, s in won.items() if len(s) < 2]
        L.append(f"| {rival} | {len(met)} of {len(v)}: {', '.join(met) or '—'} | {'; '.join(short) or '—'} |")
    return L + [""]


def levers(out: Path, worlds: list) -> list:
    """Every arm against the rivals in the inside worlds every arm flies (the cheap ones): in how many the goal
    is met (2 of 3 scenarios, both axes), and how many of their scenarios it wins: the levers side by side."""
    cheap = [w for w in worlds if w in INSIDE and w not in EXPENSIVE]
    if not cheap:
        return []
    rows = {w: read_rows(out / "worlds" / f"{w}.csv") for w in cheap}
    rivals = ("PID-range", "PD-range", "PID-ceiling", f"{FROZEN}-frozen")
    L = ["## The levers side by side", "",
         f"Every arm in the {len(cheap)} inside worlds every arm is flown in ({', '.join(cheap)}): the worlds where it "
         "meets the goal against each rival (at least 2 of the 3 scenarios, both axes holding), and the scenarios it "
         f"wins of the {3 * len(cheap)}.", "",
         "| arm | seeds | " + " | ".join(f"vs {r}: worlds, scenarios" for r in rivals) + " |",
         "| --- | --- | " + " | ".join("---" for _ in rivals) + " |"]
    for arm in ARMS:
        if not all(any(r["agent"] == arm for r in rows[w]) for w in cheap):
            continue
        v = {w: world_verdicts(rows[w], arm) for w in cheap}
        seeds = len({r["seed"] for r in rows[cheap[0]] if r["agent"] == arm})
        cells = []
        for rival in rivals:
            won = [scenario_wins(v[w], rival) for w in cheap]
            cells.append(f"{sum(len(s) >= 2 for s in won)}, {sum(map(len, won))}")
        L.append(f"| {arm} | {seeds} | " + " | ".join(cells) + " |")
    return L + [""]


REWARD_PAIRS = (("CA-F-h16s16", "C-F-h16s16"), ("MLAE-F-h16s16", "C-F-h16s16"), ("MLAE-F-h16s16", "CA-F-h16s16"))


def reward_claims(out: Path, worlds: list) -> list:
    """The paper's reward lessons under the range: "achievement beats classical" (CA against C), and MLAE against
    both, judged by the grid's rule per world, scenario and axis in every world both arms fly."""
    L = ["## The rewards under the range", "",
         "Each verdict cell: fixed Y Z, square Y Z, blinking Y Z, of the claim \"the first arm has less error\".", "",
         "| world | " + " | ".join(f"{a} vs {b}" for a, b in REWARD_PAIRS) + " |",
         "| --- | " + " | ".join("---" for _ in REWARD_PAIRS) + " |"]
    any_world = False
    for world in worlds:
        rows = read_rows(out / "worlds" / f"{world}.csv")
        have = {r["agent"] for r in rows}
        if not all(a in have and b in have for a, b in REWARD_PAIRS):
            continue
        any_world, cells = True, verdicts.Cells(rows)
        row = []
        for a, b in REWARD_PAIRS:
            marks = []
            for s in sc.SCENARIOS:
                for ax in ("y", "z"):
                    c = claims.Claim(f"{a} has less {ax.upper()} error than {b} on the {s} test", "(ours) decision 33",
                                     "less", ((a, "F", s, ax), (b, "F", s, ax)), ours=True)
                    v = verdicts.judge(cells, c)
                    marks.append(SYMBOL[v.verdict] if v else "·")
            row.append(" ".join(marks))
        L.append(f"| {world} | " + " | ".join(row) + " |")
    return L + [""] if any_world else []


def _arms_section(out: Path) -> list:
    """The arms: their settings, seeds, cost (TD3 updates, training time) and command; then the learning curves."""
    L, arms = [], [a for a in ARMS if arm_runs(a, out)]
    if arms:
        L += ["## The arms", "",
              "Each arm is 64-unit networks (`--hidden 64`) trained in its world; seeds 0 and 1 of every arm are the "
              "pilot that chose the design. UAVs x K: UAVs flown in lockstep, a TD3 update every K transitions "
              "(`--vehicles`, `--update-every`; 1 x 1 is Algorithm 1), B the minibatch. Training time: the median over "
              "seeds of `train_wall_s` (meta.json), one core each, two or three runs at once on this machine's two "
              "cores (`python run_experiments.py --bench`, section (e), times settings alone).", "",
              "| arm | training | world | steps | UAVs x K, B | TD3 updates | seeds | training time (min) | command |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for a in arms:
            metas = [json.loads((r / "meta.json").read_text()) for r in arm_runs(a, out)]
            walls = [m["train_wall_s"] for m in metas if m.get("train_wall_s") is not None]
            wall = np.median(walls) / 60 if walls else float("nan")
            tc, s = metas[0]["settings"]["train_cfg"], metas[0]["settings"]
            setting = f"{tc.get('vehicles', 1)} x {tc.get('update_every', 1)}, {s.get('batch_size', 256)}"
            updates = int(np.median([sum(m["updates_per_stage"]) for m in metas]))
            training, world, steps, _ = ARMS[a]
            L.append(f"| {a} | {training} | {world} | {steps} | {setting} | {updates} | {len(metas)} | {wall:.1f} | "
                     f"`{arm_command(a)}` |")
        L.append("")
    got = curves(out)
    if got:
        plot_curves(got, out / "curves.png")
        L += ["## Learning curves", "", "![learning curves](curves.png)", "",
              "| arm | seeds | steps | final validation E (cm, median of seeds) | change over the last fifth |",
              "| --- | --- | --- | --- | --- |"]
        for name, (steps, val) in got.items():
            L.append(f"| {name} | {len(val)} | {steps[-1]} | {np.median(val[:, -1]):.2f} | "
                     f"{100 * flatness(steps, val):+.1f} % |")
        L.append("")
    return L


def _claims_section(out: Path, worlds: list) -> list:
    """Per arm, the claims table over the held-out worlds flown so far."""
    L = ["## Claims over the held-out worlds", ""]
    missing = [w for w in HELD_OUT if w not in worlds]
    for arm in sorted(ARMS):
        table, any_rows = [], False
        for world in worlds:
            rows = read_rows(out / "worlds" / f"{world}.csv")
            if not any(r["agent"] == arm for r in rows):
                continue
            any_rows = True
            v = world_verdicts(rows, arm)
            cells = []
            for rival in ("PID-range", "PD-range", "PID-ceiling", f"{FROZEN}-frozen"):
                cells.append(" ".join(SYMBOL[v[(rival, s, a)].verdict] if v[(rival, s, a)] else "·"
                                      for s in sc.SCENARIOS for a in ("y", "z")))
            med = lambda label, s: "/".join(f"{cell_median(rows, label, s, a):.1f}" for a in ("y", "z"))
            where = "inside" if world in INSIDE else "outside"
            table.append(f"| {world} ({where}) | " + " | ".join(cells) + " | " +
                         " | ".join(f"{med(arm, s)} vs {med('PID-range', s)} vs {med('PID-ceiling', s)}"
                                    for s in sc.SCENARIOS) + " |")
        if not any_rows:
            continue
        L += [f"### {arm}", "",
              "Each verdict cell: fixed Y Z, square Y Z, blinking Y Z. Errors: the arm vs PID-range vs PID-ceiling, "
              "E_y/E_z cells (median of seeds of each seed's median, cm).", "",
              "| world | vs PID-range | vs PD-range | vs PID-ceiling | vs frozen | fixed | square | blinking |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"] + table + [""]
    if missing:
        L += [f"Not yet flown: {', '.join(missing)} (`python -m experiments.range_study retest {' '.join(missing)}`).", ""]
    return L


def summary(out: Path = OUT) -> str:
    """summary.md from the committed files: the arms, the learning curves, the claims table per held-out world."""
    worlds = [w for w in HELD_OUT if (out / "worlds" / f"{w}.csv").exists()]
    inputs = [Path(__file__), ROOT / "ladder" / "ranges.py", out / "tuned.json"] + \
        [out / "worlds" / f"{w}.csv" for w in worlds]
    L = ["# A tracker for a UAV known only as a range", "",
         provenance.inputs_line(inputs, out / "summary.md"), "",
         "Made by `python -m experiments.range_study summary` (experiments/range_study.py; decision 33). "
         "Training distribution: `ladder.ranges.RANGES[\"ranges\"]` (docs/fidelity.md, \"Known only as a range\"). "
         "Rivals: the PD and the PID tuned over the same range on the same validation draws (PD-range, PID-range), "
         "the PID tuned in each held-out world (PID-ceiling), the frozen agent MLAE-F of results/paper20 "
         "(trained in the nominal world). Verdicts: experiments.verdicts.judge, the grid's rule; "
         "H holds (less error), ✗ does not hold, ≈ equivalent (±10 %), ? inconclusive.", ""]
    tuned = json.loads((out / "tuned.json").read_text()) if (out / "tuned.json").exists() else {}
    if tuned:
        fmt = lambda g: ", ".join(f"{k} {v[-1] if isinstance(v, list) else v}" for k, v in g.items()
                                  if k in ("kp", "ki", "kd"))
        L += ["## The rivals tuned over the range", "",
              f"PD-range: {fmt(tuned['PD-range']['gains'])} (objective: median episode error "
              f"{tuned['PD-range']['objective_cm']:.2f} cm); PID-range: {fmt(tuned['PID-range']['gains'])} "
              f"({tuned['PID-range']['objective_cm']:.2f} cm), over the 32 validation episodes each in its drawn world.", ""]
    L += _arms_section(out)
    L += ["## The answer", ""] + [line for arm in ANSWERED for line in answer(out, worlds, arm)]
    L += levers(out, worlds)
    L += reward_claims(out, worlds)
    L += _claims_section(out, worlds)
    text = "\n".join(L)
    (out / "summary.md").write_text(text)
    return text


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
            print(summary())
    return files.run_command(body)


if __name__ == "__main__":
    sys.exit(main())
