"""The range study's design (decision 33): its held-out worlds, its rivals' labels and its arms, each
a run_experiments grid under results/ranges/arms/<arm>/ with the command that trains it.
experiments/range_study.py tunes the rivals and flies the held-out worlds; experiments/range_summary.py
judges and writes the summary."""
from __future__ import annotations

from pathlib import Path

import checkpoints
import ladder.fidelity as fd
import ladder.ranges as ranges

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "results" / "ranges"
RANGE = "ranges"                                  # the training distribution's world (ladder.ranges.RANGES)
FROZEN_GRID = ROOT / "results" / "paper20"        # the frozen agents: trained in the nominal world
FROZEN = "MLAE-F"
FROZEN_WORLD = "nominal"                          # the frozen agents' world
# Held-out worlds, never used in training, tuning or selection; "inside" the range or just outside it.
INSIDE = ("nominal", "latency_100ms", "latency_150ms", "autopilot_0.3", "autopilot_0.5", "wind_1.5",
          "realistic_calibrated", "detector_apriltag", "engine_matched", "engine_stock")
OUTSIDE = ("autopilot_0.6", "latency_200ms")
HELD_OUT = INSIDE + OUTSIDE
EXPENSIVE = ("detector_apriltag", "engine_matched", "engine_stock")   # the real parts: the chosen arm (others by --arm)
# The ceilings (the PID and the PD tuned in each world) are tuned in the world itself.  Where the full grid cannot
# be flown (the detector renders every frame, the engine steps a rigid body), the search starts from the best
# of the cheap world that stands for it (the detector: the camera model's world; the matched engine: the point
# mass; the stock engine: the point mass at its 0.5 s lag, results/realparts/engine_lags.json) and is widened
# until the best is interior (experiments.range_study.local_search).
PROXY = {"detector_apriltag": "nominal", "engine_matched": "nominal", "engine_stock": "autopilot_0.5"}
# What each held-out world is, for the summary's reader.
WORLD_WORDS = {
    "nominal": "the paper's world: the model's 0.15 s attitude lag, no delay, no wind, exact odometry",
    "latency_100ms": "100 ms from camera frame to command",
    "latency_150ms": "150 ms from camera frame to command (the top of the range)",
    "autopilot_0.3": "a 0.3 s attitude lag, a 0.1 s thrust lag, 10 % thrust error",
    "autopilot_0.5": "a 0.5 s attitude lag (the top of the range)",
    "wind_1.5": "a 1.5 m/s mean wind with gusts (the top of the range)",
    "realistic_calibrated": "the middle level of every departure at once, the calibrated tag pose and dropout",
    "detector_apriltag": "AprilTag 3 on rendered frames in place of the camera model",
    "engine_matched": "PyFlyt's rigid-body QuadX, its attitude loop set to the model's lag",
    "engine_stock": "PyFlyt's rigid-body QuadX at its stock gains (a 0.5 s attitude lag)",
    "autopilot_0.6": "a 0.6 s attitude lag (past the range's 0.5 s)",
    "latency_200ms": "200 ms from camera frame to command (past the range's 150 ms)",
}
BASELINES = ("PD-range", "PID-range", "PID-ceiling", "PD-ceiling")
CEILINGS = ("PID-ceiling", "PD-ceiling")          # the specialists: tuned in each world itself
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
    # the critics also see the drawn world (an asymmetric actor-critic, training.TrainConfig.privileged_critic)
    "MLAE-F-h16s16-pc": ("F", RANGE, 100_000, f"--agent MLAE {H16} --privileged-critic"),
    "CA-F-h16s16-pc": ("F", RANGE, 100_000, f"--agent CA {H16} --privileged-critic"),
}
# the specialists of reinforcement learning: the range design trained in one held-out world, judged there only
SPECIALISTS = {"CA-F-h16s16@nominal": "nominal", "CA-F-h16s16@wind_1.5": "wind_1.5"}
for _arm, _world in SPECIALISTS.items():
    ARMS[_arm] = ("F", _world, 100_000, f"--agent CA {H16}")
# adaptation from history (experiments.adaptation): a teacher whose actor and critics see the drawn world, and
# a student that sees only its history, trained by DAgger to act as the teacher would
TEACHER, STUDENT = "CA-F-h16s16-teacher", "CA-F-h16s16-student"
ADAPTATION = {TEACHER: ("F", RANGE, 100_000, "teacher --agent CA --history 16"),
              STUDENT: ("F", RANGE, 50_000, f"student --teacher results/ranges/arms/{TEACHER}")}
ARMS.update(ADAPTATION)
CHOSEN = "MLAE-F-h16s16"
# the arms flown in every held-out world (the others: in the cheap ones)
ANSWERED = (CHOSEN, "CA-F-h16s16", "MLAE-F-h16s16-pc", "CA-F-h16s16-pc", TEACHER, STUDENT)


PILOTS = ("MLAE-F-h8s8", "MLAE-FM-h8s8", "MLAE-F-h16s16-n8u4-b512")   # trained on seeds 0 and 1 only


def arm_command(arm: str, seeds: str | None = None) -> str:
    """The command that trains (or resumes) an arm and merges its report: ten seeds, a pilot its two."""
    training, world, steps, flags = ARMS[arm]
    seeds = ("--seed 0 1" if arm in PILOTS else "--seeds 10") if seeds is None else seeds
    if arm in ADAPTATION:
        return f"python -m experiments.adaptation {flags} {seeds} --out results/ranges/arms/{arm}"
    return (f"python run_experiments.py {flags} --training {training} --train-fidelity {world} --hidden 64 "
            f"--steps {steps} {seeds} --out results/ranges/arms/{arm}")


def arm_runs(arm: str, out: Path = OUT) -> list:
    """The run folders of an arm with a selected actor, seed order."""
    return sorted((p.parent for p in (out / "arms" / arm / "runs").glob("*/actor.pt")),
                  key=lambda p: checkpoints.parse_run_name(p.name)[2])


def trained_on(arm: str) -> set:
    """The named worlds an arm's training distribution holds: a rung its own name, a pick among rungs the names
    of its rungs; a continuous range none (a draw meets a named world with probability zero).  The baselines
    tuned over the range hold none; a ceiling, tuned in its world, is a specialist and judged as none."""
    if arm not in ARMS and arm != f"{FROZEN}-frozen":
        return set()
    world = FROZEN_WORLD if arm == f"{FROZEN}-frozen" else ARMS[arm][1]
    if world == "randomised":
        return set(fd.RANDOMISED.rungs)
    return set() if world in ranges.RANGES else {world}


def in_distribution(arm: str) -> set:
    """The held-out worlds that an arm's training distribution holds: its rows there are not held out."""
    return trained_on(arm) & set(HELD_OUT)
