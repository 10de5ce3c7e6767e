"""The classical baselines beyond the paper: the PD with gains tuned by a grid search (the
"well-tuned classical baseline" of the README) and a PID (integral action), each tunable in any
world of the fidelity ladder, as a control engineer would tune them on the real UAV.  The paper's
own PD is uavtrack.pd_action (it also flies x and yaw, and Algorithm 1's exploration).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import ladder
from scenarios import concat_episodes, fixed_episodes, rp_starts
from uavtrack import EnvConfig, PDGains, evaluate, pd_action


@dataclass(frozen=True)
class PIDGains:
    """y-z PID on the measured relative state: a = Kp e + Ki integral(e) + Kd de/dt per axis (y, z)."""
    kp: tuple = (1.0, 1.0)                # 1/s^2
    ki: tuple = (0.0, 0.0)                # 1/s^3
    kd: tuple = (1.0, 1.0)                # 1/s
    integral_max_mps2: float = 1.0        # decision: anti-windup clamp |Ki integral(e)| <= this (half the action range)


class PIDPolicy:
    """A y-z PID as a policy of `evaluate` (the PD still flies x and yaw, as for every agent).

    The integrator is state: `reset(n)` (called by `evaluate`) zeroes it for n episodes.  Anti-windup
    by conditional integration (the error is not integrated while the command is saturated in its
    direction) and a clamp of the integral term.  kp, ki, kd may be (N, 2) arrays (the gain search)."""

    def __init__(self, gains: PIDGains, cfg: EnvConfig = EnvConfig(), kp=None, ki=None, kd=None):
        self.gains, self.cfg = gains, cfg
        self.kp = np.asarray(gains.kp if kp is None else kp, float)
        self.ki = np.asarray(gains.ki if ki is None else ki, float)
        self.kd = np.asarray(gains.kd if kd is None else kd, float)
        self.integral = None

    def reset(self, n: int) -> None:
        self.integral = np.zeros((n, 2))                               # integral of e, m s

    def __call__(self, s: np.ndarray, O: np.ndarray) -> np.ndarray:
        if self.integral is None or len(self.integral) != len(O):
            self.reset(len(O))
        e, de = O[:, 1:3], O[:, 4:6]
        u = self.kp * e + self.ki * self.integral + self.kd * de       # commanded acceleration, m/s^2
        a_max = self.cfg.max_accel_mps2
        saturated = (np.abs(u) >= a_max) & (np.sign(u) == np.sign(e))
        self.integral = np.where(saturated, self.integral, self.integral + e * self.cfg.dt_s)
        i_max = self.gains.integral_max_mps2 / np.maximum(self.ki, 1e-12)
        self.integral = np.clip(self.integral, -i_max, i_max)
        return np.clip(u / a_max, -1.0, 1.0)


def _tuning_batch(cfg: EnvConfig, n_gains: int, fidelity) -> tuple:
    """The gain searches' episodes: the RP starts, once for the nominal world (today's search); four
    times under a perturbed one (its draws vary per episode), each gain flying the same draws (keys:
    the perturbations and the camera's noise and misses)."""
    starts = rp_starts()
    world = ladder.world(fidelity)
    replicas = 4 if world.random else 1
    per_gain = np.tile(starts, (replicas, 1))
    episodes = fixed_episodes(np.tile(per_gain, (n_gains, 1)), cfg)
    keys = np.tile(np.arange(len(per_gain)), n_gains)
    paper = not world.random and world.name == "nominal"        # the paper's world: today's search, bit for bit
    return episodes, len(per_gain), ({} if paper else {"world": world, "draw_keys": keys})


def _pd_search_policy(kp_yz: np.ndarray, kd_yz: np.ndarray, cfg: EnvConfig):
    """The paper's PD with per-vehicle y-z gains (N,) (x and yaw as PDGains()), as a policy of `evaluate`."""
    base = PDGains()
    kp = np.c_[np.full(len(kp_yz), base.kp[0]), kp_yz, kp_yz]
    kd = np.c_[np.full(len(kd_yz), base.kd[0]), kd_yz, kd_yz]
    return lambda s, O: pd_action(O, base, cfg, kp, kd)


def _pd_gains(kp_yz, kd_yz) -> PDGains:
    """PDGains() with the y-z gains kp_yz, kd_yz."""
    base = PDGains()
    return PDGains(kp=(base.kp[0], kp_yz, kp_yz), kd=(base.kd[0], kd_yz, kd_yz), kp_yaw=base.kp_yaw)


def tune_pd(cfg: EnvConfig = EnvConfig(), kp_grid=(0.5, 1, 2, 4, 8, 16, 32, 64), kd_grid=(0.5, 1, 2, 4, 8, 16),
            seed: int = 0, fidelity="nominal") -> PDGains:
    """The tuned classical baseline: y-z PD gains by grid search on the RP starts
    (fixed target), all (kp, kd, start) combinations flown as one vectorised batch.  With `fidelity`
    (a rung) the search is flown in that world: the PD re-tuned for it, as an engineer would on the UAV."""
    grid = np.array([(kp, kd) for kp in kp_grid for kd in kd_grid])       # (G, 2)
    episodes, per_gain, fid_kwargs = _tuning_batch(cfg, len(grid), fidelity)
    g_idx = np.repeat(np.arange(len(grid)), per_gain)
    res = evaluate(_pd_search_policy(grid[g_idx, 0], grid[g_idx, 1], cfg), episodes, cfg.max_epsd_stps, seed, **fid_kwargs)
    score = res["E"].mean(axis=1).reshape(len(grid), per_gain).mean(axis=1)
    kp_best, kd_best = grid[int(np.argmin(score))]
    return _pd_gains(kp_best, kd_best)


def tune_pid(cfg: EnvConfig = EnvConfig(), kp_grid=(1, 2, 4, 8, 16, 32), kd_grid=(1, 2, 4, 8),
             ki_grid=(0.5, 1, 2, 4, 8), seed: int = 0, fidelity="nominal") -> PIDGains:
    """The tuned PID baseline: (kp, ki, kd) for y and z by the same search as tune_pd (RP starts, fixed
    target, one vectorised batch; under `fidelity`, in that world)."""
    grid = np.array([(kp, ki, kd) for kp in kp_grid for ki in ki_grid for kd in kd_grid])    # (G, 3)
    episodes, per_gain, fid_kwargs = _tuning_batch(cfg, len(grid), fidelity)
    g = grid[np.repeat(np.arange(len(grid)), per_gain)]
    policy = PIDPolicy(PIDGains(), cfg, kp=g[:, [0, 0]], ki=g[:, [1, 1]], kd=g[:, [2, 2]])
    res = evaluate(policy, episodes, cfg.max_epsd_stps, seed, **fid_kwargs)
    score = res["E"].mean(axis=1).reshape(len(grid), per_gain).mean(axis=1)
    kp, ki, kd = (float(v) for v in grid[int(np.argmin(score))])
    return PIDGains(kp=(kp, kp), ki=(ki, ki), kd=(kd, kd))


# --------------------------------------------------------------------------- tuning over a range of worlds

HALF_OCTAVES = (0.5, 0.71, 1, 1.41, 2, 2.83, 4, 5.66, 8, 11.3, 16, 22.6, 32)
ROBUST_PD_GRID = {"kp": HALF_OCTAVES, "kd": HALF_OCTAVES[:11]}          # half-octave steps: finer than tune_pd's
ROBUST_PID_GRID = {"kp": HALF_OCTAVES, "ki": (0.0, 0.25, 0.5, 1, 2, 4), "kd": HALF_OCTAVES[:11]}   # and tune_pid's


def robust_objective(E: np.ndarray, n_gains: int, statistic: str = "median") -> np.ndarray:
    """The robust tuner's objective of each of `n_gains` gains, (G,): E (G M, 2) holds the E_y, E_z of gain g's
    M episodes in rows g M ... (g + 1) M - 1 (each episode in a world of its own); per gain, the `statistic`
    ("median" or "mean") over its episodes of the episode's (E_y + E_z) / 2, the test's two axes at once."""
    if statistic not in ("median", "mean"):
        raise ValueError(f"statistic must be 'median' or 'mean', got {statistic!r}")
    per_episode = E.mean(axis=1).reshape(n_gains, -1)
    return np.median(per_episode, axis=1) if statistic == "median" else per_episode.mean(axis=1)


def robust_objectives(kind: str, combos: np.ndarray, episodes, world, seed: int, cfg: EnvConfig = EnvConfig(),
                       statistic: str = "median") -> np.ndarray:
    """`robust_objective` of each row of `combos` (G, 2): (kp, kd) for kind "PD"; (G, 3): (kp, ki, kd) for "PID"):
    every gain flies every episode in the same drawn world and meets the same draws (keys), seeded by `seed`, so a
    gain's objective does not depend on which other gains are flown beside it."""
    if kind not in ("PD", "PID"):
        raise ValueError(f"kind must be 'PD' or 'PID', got {kind!r}")
    m, g = len(episodes), len(combos)
    batch = concat_episodes([episodes] * g)
    rows = np.repeat(np.asarray(combos, float), m, axis=0)
    if kind == "PD":
        policy = _pd_search_policy(rows[:, 0], rows[:, 1], cfg)
    else:
        policy = PIDPolicy(PIDGains(), cfg, kp=rows[:, [0, 0]], ki=rows[:, [1, 1]], kd=rows[:, [2, 2]])
    res = evaluate(policy, batch, cfg.max_epsd_stps, seed, env_cfg=cfg, world=ladder.world(world),
                   draw_keys=np.tile(np.arange(m), g))
    return robust_objective(res["E"], g, statistic)


def gains_of(kind: str, best: dict):
    """PDGains or PIDGains of y-z gains {"kp", "kd"} (and "ki" for a PID), the same on both axes."""
    if kind == "PD":
        return _pd_gains(best["kp"], best["kd"])
    return PIDGains(kp=(best["kp"],) * 2, ki=(best["ki"],) * 2, kd=(best["kd"],) * 2)


def tune_robust(kind: str, episodes, world, seed: int, cfg: EnvConfig = EnvConfig(), grid: dict | None = None,
                statistic: str = "median"):
    """y-z gains (PDGains for kind "PD", PIDGains for "PID") that minimise `robust_objective` over `episodes`
    flown in `world` (ladder.world's: a rung, or a range whose worlds are drawn per episode): every gain
    flies every episode in the same drawn world and meets the same draws (keys), seeded by `seed`.  Tuned
    over a range, the gains are the ones safe over it (robust tuning); tuned in one world, the ceiling of a
    fixed-gain controller there.  Returns (gains, objective of the best, the grid's objectives)."""
    if kind not in ("PD", "PID"):
        raise ValueError(f"kind must be 'PD' or 'PID', got {kind!r}")
    grid = grid or (ROBUST_PD_GRID if kind == "PD" else ROBUST_PID_GRID)
    names = ("kp", "kd") if kind == "PD" else ("kp", "ki", "kd")
    combos = np.array(np.meshgrid(*(grid[k] for k in names), indexing="ij")).reshape(len(names), -1).T   # (G, k)
    objective = robust_objectives(kind, combos, episodes, world, seed, cfg, statistic)
    best = {k: float(v) for k, v in zip(names, combos[int(np.argmin(objective))])}
    return gains_of(kind, best), float(objective.min()), dict(zip(map(tuple, combos.tolist()), objective.tolist()))
