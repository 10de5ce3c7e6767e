"""The paper's tag trajectories and episode sets (Sec. IV): fixed, square and
blinking targets, the RP training starts, and the seeded test scenarios.

Vectorised over N episodes.  `cfg` is anything with the fields of `World` (uavtrack.EnvConfig has
them); this module imports nothing of uavtrack's, so the import graph stays a DAG.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class World(Protocol):
    """What the episode builders read of the world's configuration (uavtrack.EnvConfig)."""
    x_tag_m: float
    tag_center_z_m: float
    dt_s: float

FIXED, SQUARE, BLINKING = 0, 1, 2
SCENARIOS = ("fixed", "square", "blinking")                     # the paper's test scenarios, Sec. IV.A-C
BLINK_PERIOD_S = 3.0                                            # decision 21: the blinking tag jumps every 3 s


@dataclass
class Targets:
    """Tag trajectories of N episodes, vectorised.  position(t) -> (N, 3)."""
    kind: np.ndarray            # (N,) FIXED / SQUARE / BLINKING
    center: np.ndarray          # (N, 3) fixed position, square centre, or blinking base
    side_m: np.ndarray          # (N,) square side
    speed_mps: np.ndarray       # (N,) speed along the square
    jumps: np.ndarray           # (N, M, 2) blinking (y, z) offsets, one per blink period
    blink_period_s: float = BLINK_PERIOD_S   # the blinking tag jumps at every multiple of this

    def position(self, t_s: float) -> np.ndarray:
        pos = self.center.copy()
        sq = self.kind == SQUARE
        if sq.any():
            # Square: constant speed along the perimeter, sharp corners, starting at
            # (y, z) = (-h, -h), the lower right corner as seen from the UAV (y points
            # left), and going clockwise as seen from the UAV.
            side = np.maximum(self.side_m[sq], 1e-9)         # side 0 (not a square) stays finite
            s = np.mod(self.speed_mps[sq] * t_s, 4 * side) / side    # edges travelled
            edge = np.floor(s)
            e = edge.astype(int) % 4
            yz = _SQUARE_CORNERS[e] + (_SQUARE_CORNERS[e + 1] - _SQUARE_CORNERS[e]) * (s - edge)[:, None]
            pos[sq, 1:] += yz * (0.5 * self.side_m[sq])[:, None]
        bl = self.kind == BLINKING
        if bl.any():
            k = int(t_s // self.blink_period_s) % self.jumps.shape[1]
            pos[bl, 1:] += self.jumps[bl, k]
        return pos


_SQUARE_CORNERS = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=float)  # (y, z), units of side/2


@dataclass
class EpisodeSet:
    """N episodes: where each UAV starts and how each tag moves (Algorithm 3's TagTrajType)."""
    drone_start: np.ndarray      # (N, 3)
    targets: Targets
    moving: bool                 # Algorithm 3: 'moving' episodes never end on success

    def __len__(self) -> int:
        return self.drone_start.shape[0]

    def draw(self, rng: np.random.Generator, n: int, env_steps: int) -> tuple["EpisodeSet", int]:
        """As an episode source (EpisodeSource): the same episodes at every reset, rewarded by all
        three terms (Algorithm 2 stage 3)."""
        if n != len(self):
            raise ValueError(f"{len(self)} episodes for an environment of {n} UAVs")
        return self, 3


class EpisodeSource(Protocol):
    """Where a TrackingEnv's episodes come from at each reset: an EpisodeSet (the same episodes every
    time: tests, validation) or training.Curriculum (Algorithms 1-2's schedule on the env's clock)."""

    def draw(self, rng: np.random.Generator, n: int, env_steps: int) -> tuple[EpisodeSet, int]:
        """n episodes and the Algorithm 2 stage (1-3) that rewards them, at env step `env_steps`."""


def nominal_center(cfg: World, n: int) -> np.ndarray:
    return np.tile([cfg.x_tag_m, 0.0, cfg.tag_center_z_m], (n, 1))


def rp_starts() -> np.ndarray:
    """Paper Sec. IV: the N = 9 training starts RP, absolute (x, y, z) UAV positions."""
    return np.array([(0, y, z) for y in (0.15, 0.5, -0.5) for z in (0.5, 1.15, 1.5)], dtype=float)


def make_targets(kind: int, center: np.ndarray, side_m=0.0, speed_mps=0.0, jumps=None,
                 blink_period_s: float = BLINK_PERIOD_S) -> Targets:
    n = center.shape[0]
    jumps = np.zeros((n, 1, 2)) if jumps is None else jumps
    return Targets(np.full(n, kind), center, np.broadcast_to(side_m, n).astype(float),
                   np.broadcast_to(speed_mps, n).astype(float), jumps, float(blink_period_s))


def fixed_episodes(drone_start: np.ndarray, cfg: World) -> EpisodeSet:
    return EpisodeSet(drone_start, make_targets(FIXED, nominal_center(cfg, len(drone_start))), moving=False)


def square_episodes(side_m: np.ndarray, speed_mps: float, start_offset: np.ndarray, cfg: World) -> EpisodeSet:
    """Tag on squares of the given sides; each UAV starts facing the tag's first corner plus an offset."""
    n = len(side_m)
    targets = make_targets(SQUARE, nominal_center(cfg, n), side_m, speed_mps)
    start = targets.position(0.0) + start_offset
    start[:, 0] = 0.0
    return EpisodeSet(start, targets, moving=True)


def blinking_episodes(jumps: np.ndarray, start_offset: np.ndarray, cfg: World,
                      blink_period_s: float = BLINK_PERIOD_S) -> EpisodeSet:
    n = jumps.shape[0]
    targets = make_targets(BLINKING, nominal_center(cfg, n), jumps=jumps, blink_period_s=blink_period_s)
    start = targets.position(0.0) + start_offset
    start[:, 0] = 0.0
    return EpisodeSet(start, targets, moving=True)


def concat_episodes(sets: list) -> EpisodeSet:
    """Several episode sets as one batch (used for the FM validation set)."""
    m = max(s.targets.jumps.shape[1] for s in sets)
    pad = lambda j: np.concatenate([j, np.zeros((j.shape[0], m - j.shape[1], 2))], axis=1)
    periods = {s.targets.blink_period_s for s in sets if (s.targets.kind == BLINKING).any()}
    if len(periods) > 1:
        raise ValueError(f"episode sets with different blink periods {sorted(periods)} cannot fly as one batch")
    t = Targets(*(np.concatenate([getattr(s.targets, f) for s in sets])
                  for f in ("kind", "center", "side_m", "speed_mps")),
                np.concatenate([pad(s.targets.jumps) for s in sets]), periods.pop() if periods else BLINK_PERIOD_S)
    return EpisodeSet(np.concatenate([s.drone_start for s in sets]), t, moving=any(s.moving for s in sets))


# Test scenarios (Sec. IV.A-C).  Test starts are drawn from their own seeds, not the RP.  These are the
# nominal test protocol's readings; protocols.py owns the other readings of the paper's words.
TEST_STEPS = {"fixed": 200, "square": 200, "blinking": 300}   # decision 21: 20 s, one 1 m lap at 0.2 m/s, 30 s
TEST_SEEDS = {"fixed": 1, "square": 2, "blinking": 3}         # the test episodes (and camera noise) of every agent
SQUARE_TEST = dict(side_m=1.0, speed_mps=0.2)                 # decision 21: side 1 m, 0.2 m/s
FIXED_START_M = 0.5                                           # decision 21: fixed test starts within +-0.5 m (y, z)
MOVING_START_M = 0.1                                          # decision 21: square / blinking starts within +-0.1 m
BLINK_JUMP_M = (0.4, 0.3)                                     # decision 21: the blinking tag's jumps, +- (y, z)
TRAIN_SQUARE_SIDES_M = (0.5, 1.0, 1.5)                         # paper: FM squares of 0.5, 1 and 1.5 m
TRAIN_SQUARE_SPEED_MPS = 0.2                                   # decision: same speed as the test square


def fixed_test_episodes(rng: np.random.Generator, n: int, cfg: World, start_m: float = FIXED_START_M) -> EpisodeSet:
    """The fixed test's episodes: each UAV starts within +-start_m (y, z) of the tag."""
    start = nominal_center(cfg, n) + np.c_[np.zeros(n), rng.uniform(-start_m, start_m, (n, 2))]
    start[:, 0] = 0.0
    return fixed_episodes(start, cfg)


def moving_test_offsets(rng: np.random.Generator, n: int) -> np.ndarray:
    """The square's and the blinking test's starts: within +-MOVING_START_M of the tag's first position."""
    return np.c_[np.zeros(n), rng.uniform(-MOVING_START_M, MOVING_START_M, (n, 2))]


def blink_jumps(rng: np.random.Generator, n: int, steps: int, jump_m: tuple, period_s: float, dt_s: float):
    """The blinking tag's jumps (N, periods, 2), uniform in +-jump_m (y, z), over `steps` (the first: none)."""
    periods = int(np.ceil(steps * dt_s / period_s)) + 1
    jy, jz = jump_m
    jumps = np.stack([rng.uniform(-jy, jy, (n, periods)), rng.uniform(-jz, jz, (n, periods))], -1)
    jumps[:, 0] = 0.0
    return jumps


def scenario_episodes(scenario: str, n: int, seed: int, cfg: World) -> EpisodeSet:
    """The seeded episodes of a test (or validation) scenario: the same for every agent.  These are
    the nominal test's readings; protocols.Protocol.episodes draws the same way under the others."""
    rng = np.random.default_rng(seed)
    if scenario == "fixed":
        return fixed_test_episodes(rng, n, cfg)
    if scenario not in ("square", "blinking"):
        raise ValueError(f"unknown scenario {scenario!r}; expected fixed, square or blinking")
    offset = moving_test_offsets(rng, n)
    if scenario == "square":
        return square_episodes(np.full(n, SQUARE_TEST["side_m"]), SQUARE_TEST["speed_mps"], offset, cfg)
    jumps = blink_jumps(rng, n, TEST_STEPS["blinking"], BLINK_JUMP_M, BLINK_PERIOD_S, cfg.dt_s)
    return blinking_episodes(jumps, offset, cfg)


def paper_test_episodes(scenario: str, n: int, cfg: World) -> EpisodeSet:
    """A scenario's n test episodes (Sec. IV.A-C), seeded by TEST_SEEDS: with n = paper_tests.N_TEST_EPISODES (the
    default of --test-episodes) the ones every agent in results/ is scored on.  The set depends on n as a whole
    (the blinking jumps are drawn after all n starts), so 4 episodes are not the first 4 of a larger set."""
    return scenario_episodes(scenario, n, TEST_SEEDS[scenario], cfg)


def training_episodes(moving: bool, rng: np.random.Generator, cfg: World, jitter_m: float = 0.05,
                      n: int = 1) -> EpisodeSet:
    """n training episodes: RP starts (F), or squares of random side (M), with jitter."""
    if not moving:
        start = rp_starts()[rng.integers(9, size=n)] + np.c_[np.zeros(n), rng.uniform(-jitter_m, jitter_m, (n, 2))]
        return fixed_episodes(start, cfg)
    side = rng.choice(TRAIN_SQUARE_SIDES_M, size=n)
    offset = np.c_[np.zeros(n), rng.uniform(-0.1, 0.1, (n, 2))]
    return square_episodes(side, TRAIN_SQUARE_SPEED_MPS, offset, cfg)
