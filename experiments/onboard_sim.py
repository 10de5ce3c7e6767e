"""The onboard loop (onboard.py) flown in the simulator, fed only what the UAV's own sensors give it.

`Tap` wraps a world (TrackingEnv's world interface, decision 32): the env flies it unchanged, and the tap
keeps what an onboard computer would receive each tick (the camera's frame as the world delivers it, after
its delay: the measured tag position, or a miss; the odometry's velocity; the UAV's yaw) and flies, in
place of the env's command, the command the loop gave (the env's own is kept beside it).  `fly` flies
the paper's test episodes so, scored as paper_tests.score scores them: the rows of results.csv that the
torch policy gives, if the loop is what the card says it is (tests/test_onboard.py).  `log` writes a
flight log of the raw measurements (onboard.LOG_FIELDS), for `python onboard.py replay`:

    python -m experiments.onboard_sim log DIR --world latency_100ms --scenario square --steps 60 --out LOG.csv
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

import ladder
import onboard
import paper_tests
import protocols as pr
import scenarios as sc
import uavtrack as ut
from experiments.files import UsageError, run_command


class Tap:
    """`world` as an onboard computer meets it (the module's docstring); `ticks`: each tick's (tag (N, 3) with
    NaN rows on a miss, velocity (N, 3), yaw (N,)), tick 0 the episode's start; `flown` and `env`: the commands
    flown (the loop's) and the env's own, each (accel (N, 3), yaw rate (N,)) a step."""

    def __init__(self, world):
        self.world = ladder.world(world)
        self.random, self.name = self.world.random, self.world.name
        self.command = None                      # set by the pilot before each step: (accel, yaw rate)

    def streams(self, seed_words: tuple):
        return self.world.streams(seed_words)

    def build(self, n: int, streams, dt_s: float, quad_cfg, keys=None) -> "_TappedWorld":
        self.batch = _TappedWorld(self.world.build(n, streams, dt_s, quad_cfg, keys), self, n)
        return self.batch


class _TappedWorld:
    def __init__(self, inner, tap: Tap, n: int):
        self.inner, self.tap, self.n = inner, tap, n
        self.ticks, self.flown, self.env = [], [], []
        self.yaw, self.frame = np.zeros(n), None          # the starts are level, heading the tag (yaw 0)

    def fly(self, quad, accel, yaw_rate_cmd):
        self.env.append((accel.copy(), yaw_rate_cmd.copy()))
        cmd = (accel, yaw_rate_cmd) if self.tap.command is None else self.tap.command
        self.flown.append(cmd)
        quad = self.inner.fly(quad, *cmd)
        self.yaw = quad.yaw.copy()
        return quad

    def camera_frame(self, camera, quad, tag, step):
        meas, detected = self.inner.camera_frame(camera, quad, tag, step)
        self.frame = np.where(detected[:, None], meas, np.nan)
        return meas, detected

    def odometry(self, v_true):
        v = self.inner.odometry(v_true)
        self.ticks.append((self.frame, v.copy(), self.yaw.copy()))
        return v

    def __getattr__(self, name):                          # anything else of the world's (e.g. privileged)
        return getattr(self.inner, name)


class Pilot:
    """The loop as uavtrack.evaluate's policy: it reads the tap's tick, never the env's state; its (c_y, c_z)
    go to the env (which flies them unchanged: max_accel c) and its whole command to the tap."""

    def __init__(self, loop: onboard.Loop, tap: Tap, first_fix: np.ndarray):
        self.loop, self.tap, self.first_fix = loop, tap, first_fix

    def reset(self, n: int) -> None:
        self.loop.reset()

    def __call__(self, s, O):
        batch = self.tap.batch
        tag, vel, yaw = batch.ticks[-1]
        if len(batch.ticks) == 1:                             # the start: the simulator's first fix is exact
            tag = self.first_fix
        cmd = self.loop.step(tag, vel, yaw)
        self.tap.command = (cmd.accel_mps2, cmd.yaw_rate_radps)
        return cmd.accel_mps2[:, 1:] / self.loop.card.max_accel


def fly(card_dir, env_cfg: ut.EnvConfig, n_episodes: int, fidelity="nominal", label=("onboard", "-", 0),
        mistake=None, record: bool = False):
    """paper_tests.score's rows of the loop of the card `card_dir` in place of the policy: every scenario's
    first `n_episodes` test episodes in the world `fidelity`, the env configured by `env_cfg` (the run's: its
    estimate gives the measured errors).  With `record`: also per scenario the tap (its ticks and commands).
    `mistake`: a function (card) -> onboard.Loop, a loop to fly in place of the card's (the tests' mutants)."""
    card, protocol = onboard.load(card_dir), pr.resolve("nominal")
    rows, taps = [], {}
    for scenario in paper_tests.SCENARIOS:
        eps = paper_tests.episodes(scenario, n_episodes)
        tap = Tap(protocol.world(scenario, fidelity))
        loop = onboard.Loop(card, n_episodes) if mistake is None else mistake(card, n_episodes)
        pilot = Pilot(loop, tap, eps.targets.position(0.0) - eps.drone_start)
        res = ut.evaluate(pilot, eps, protocol.steps(scenario), seed=sc.TEST_SEEDS[scenario], world=tap,
                          env_cfg=env_cfg, draw_keys=np.arange(n_episodes))
        E, E_meas = protocol.score(res, scenario, env_cfg.dt_s)
        rows += paper_tests.episode_rows(label, scenario, E, E_meas, res["exited"])
        taps[scenario] = (tap.batch, loop)
    return (rows, taps) if record else rows


def log(card_dir, env_cfg: ut.EnvConfig, fidelity: str, scenario: str, steps: int, out) -> list:
    """A flight log of one test episode (the scenario's first) flown by the card's loop in `fidelity`: one row
    a tick of the raw measurements (onboard.LOG_FIELDS, an empty tag on a miss), `steps` ticks; written to `out`."""
    card, protocol = onboard.load(card_dir), pr.resolve("nominal")
    eps = paper_tests.episodes(scenario, 1)
    tap = Tap(protocol.world(scenario, fidelity))
    pilot = Pilot(onboard.Loop(card, 1), tap, eps.targets.position(0.0) - eps.drone_start)
    ut.evaluate(pilot, eps, steps - 1, seed=sc.TEST_SEEDS[scenario], world=tap, env_cfg=env_cfg)
    ticks = list(tap.batch.ticks)
    ticks[0] = (pilot.first_fix, *ticks[0][1:])
    rows = []
    for k, (tag, vel, yaw) in enumerate(ticks):
        cells = ["" if not np.isfinite(tag[0]).all() else repr(float(x)) for x in tag[0]]
        rows.append(dict(zip(onboard.LOG_FIELDS, [f"{k * card.dt_s:.3f}", *cells, *(repr(float(v)) for v in vel[0]),
                                                  repr(float(yaw[0]))])))
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=onboard.LOG_FIELDS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="a flight log of raw measurements made by the simulator")
    sub = p.add_subparsers(dest="command", required=True)
    g = sub.add_parser("log", help="one test episode flown by a card's loop, its raw measurements a tick")
    g.add_argument("card", help="the folder --export wrote")
    g.add_argument("--world", default="nominal", help="a world of ladder.names() (default: nominal)")
    g.add_argument("--scenario", default="square", choices=paper_tests.SCENARIOS)
    g.add_argument("--steps", type=int, default=60, help="ticks (default: 60, 6 s)")
    g.add_argument("--out", required=True, help="the log's CSV")
    a = p.parse_args(argv)

    def body():
        try:
            card = onboard.load(a.card)
            ladder.world(a.world)
        except (ValueError, ImportError) as e:
            raise UsageError(str(e)) from None
        if a.steps < 2:
            raise UsageError(f"--steps must be at least 2 ticks, got {a.steps}")
        env_cfg = ut.EnvConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                                  for k, v in card.card["training"]["settings"]["env_cfg"].items()})
        log(a.card, env_cfg, a.world, a.scenario, a.steps, a.out)
        print(f"wrote {a.out}: {a.steps} ticks of {a.scenario} episode 0 in {a.world}")
    return run_command(body)


if __name__ == "__main__":
    sys.exit(main())
