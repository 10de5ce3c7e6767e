"""The paper's tests (Sec. IV) for any policy: each scenario's seeded test episodes, flown by
`uavtrack.evaluate`, scored as the rows of results.csv.

Every agent in results/ and both PD baselines are scored by `score`, so an agent trained anywhere else, e.g. by another library on the Gymnasium
environment UAVTrack-v0 (uavtrack_gym.py), is scored on exactly the same episodes, camera noise
included, by the same call:

    import paper_tests, uavtrack
    policy = uavtrack.pd_policy(uavtrack.PDGains())      # the paper's PD; yours: any batched policy
    rows = paper_tests.score(policy, n_episodes=32, agent="mine")

A policy is batched, as everywhere in uavtrack: `policy(s (N, 4), O (N, 9)) -> action (N, 2)`,
with s the state vector (y, z, v_y, v_z) the agents see and O the 9-value observation (which only
a PD needs).  `protocol=` (protocols.py) scores under another reading of the paper's test: its
episodes, lengths, blinking camera and metric; the default is the nominal test.  Imports nothing but
ladder, protocols, scenarios and uavtrack (no gymnasium, no torch of its own).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

import ladder
import protocols as pr
import scenarios as sc
import uavtrack as ut

SCENARIOS = sc.SCENARIOS                         # Sec. IV.A-C (owned by scenarios.py)
BASELINES = ("PD", "PD-tuned")                   # the paper's PD, and the PD with gains tuned by baselines.tune_pd
N_TEST_EPISODES = 32                             # decision 21: test episodes per scenario by default
FIELDS = ["agent", "training", "seed", "scenario", "episode", "E_y", "E_z", "E_y_meas", "E_z_meas", "exited"]

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


def episodes(scenario: str, n_episodes: int = N_TEST_EPISODES, protocol="nominal") -> sc.EpisodeSet:
    """A scenario's seeded test episodes (scenarios.TEST_SEEDS) under a protocol: the same for every agent."""
    return pr.resolve(protocol).episodes(scenario, n_episodes, ut.EnvConfig())


def score(policy: Policy, n_episodes: int = N_TEST_EPISODES, agent: str = "policy", training: str = "-",
          seed: int = 0, fidelity="nominal", env_cfg: ut.EnvConfig = ut.EnvConfig(),
          protocol="nominal") -> list[dict]:
    """Fly `policy` on every scenario's test episodes (all of a scenario at once, for
    scenarios.TEST_STEPS steps, camera noise seeded by TEST_SEEDS as well) and return one row
    per episode with the columns of results.csv (FIELDS): the test errors E_y, E_z (RMS of the
    true error, cm; an exit counts at the area bound from then on, see uavtrack.evaluate), the
    measured errors, and whether the UAV left the area.  `agent`, `training` and `seed` only
    label the rows (the training seed of the agent, not a test seed).  A policy that returns an
    action of the wrong shape or a non-finite one raises ValueError naming its label: nothing NaN
    is ever scored.

    `fidelity` (a world of the fidelity ladder: a name of ladder.names(), a ladder.fidelity.Fidelity or a
    ladder.World) scores the policy in that world (latency, wind, ..., the real detector, the rigid-body
    engine), its draws seeded by the test seeds too, so every policy meets the same ones; a bad name
    raises ValueError, a name whose extras are missing ImportError naming the install command.  `env_cfg` is the agent's (its action_history sets the state
    the policy is given).  `protocol` (a protocols.PROTOCOLS name or a protocols.Protocol) is the
    reading of the test (the nominal test: the RMS above); a bad name raises ValueError."""
    return score_batch([policy], [(agent, training, seed)], n_episodes, fidelity, env_cfg, protocol)[0]


def score_batch(policies: list, labels: list, n_episodes: int = N_TEST_EPISODES, fidelity="nominal",
                env_cfg: ut.EnvConfig = ut.EnvConfig(), protocol="nominal") -> list[list[dict]]:
    """`score` for K policies at once, labelled by `labels` ((agent, training, seed) each): K copies
    of each scenario's episodes fly side by side in one environment, copy i flown by policy i, every
    copy meeting the draws (camera, perturbations) the episode meets alone (TrackingEnv draw_keys),
    so each policy's rows are those `score` gives it, bit for bit, in a fraction of the time."""
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes <= 0:
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}")
    if len(policies) != len(labels) or not policies:
        raise ValueError(f"score_batch needs one (agent, training, seed) label per policy; got "
                         f"{len(policies)} policies and {len(labels)} labels")
    world, protocol = ladder.world(fidelity), pr.resolve(protocol)
    k, n = len(policies), n_episodes
    out = [[] for _ in policies]
    for scenario in SCENARIOS:
        eps = episodes(scenario, n, protocol)
        res = ut.evaluate(_SideBySide(policies, labels, n), sc.concat_episodes([eps] * k), protocol.steps(scenario),
                          seed=sc.TEST_SEEDS[scenario], world=protocol.world(scenario, world),
                          env_cfg=env_cfg, draw_keys=np.tile(np.arange(n), k))
        E, E_meas = protocol.score(res, scenario, env_cfg.dt_s)
        for j, label in enumerate(labels):
            rows = slice(j * n, (j + 1) * n)
            out[j] += episode_rows(label, scenario, E[rows], E_meas[rows], res["exited"][rows])
    return out


def episode_rows(label: tuple, scenario: str, E: np.ndarray, E_meas: np.ndarray, exited: np.ndarray) -> list[dict]:
    """The results.csv rows (FIELDS) of one policy's episodes of a scenario: label (agent, training, seed),
    the true and measured errors (n, 2) and the exits (n,), episode i in row i."""
    agent, training, seed = label
    return [{"agent": agent, "training": training, "seed": seed, "scenario": scenario, "episode": i,
             "E_y": f"{E[i, 0]:.4f}", "E_z": f"{E[i, 1]:.4f}", "E_y_meas": f"{E_meas[i, 0]:.4f}",
             "E_z_meas": f"{E_meas[i, 1]:.4f}", "exited": int(exited[i])} for i in range(len(E))]


class _SideBySide:
    """K policies as one policy of uavtrack.evaluate: policy i flies rows i*n ... (i+1)*n - 1."""

    def __init__(self, policies: list, labels: list, n: int):
        self.policies, self.labels, self.n = policies, labels, n

    def reset(self, n_total: int) -> None:
        for p in self.policies:
            if hasattr(p, "reset"):
                p.reset(self.n)

    def __call__(self, s: np.ndarray, O: np.ndarray) -> np.ndarray:
        n, actions = self.n, []
        for i, (policy, label) in enumerate(zip(self.policies, self.labels)):
            a = np.asarray(policy(s[i * n:(i + 1) * n], O[i * n:(i + 1) * n]), float)
            a = a.reshape(1, 2) if a.shape == (2,) and n == 1 else a
            if a.shape != (n, 2):
                raise ValueError(f"the policy of {label} must return {n} (c_y, c_z) pairs, shape "
                                 f"({n}, 2); got shape {a.shape}: {np.array2string(a.ravel()[:6], precision=3)}")
            if not np.isfinite(a).all():
                raise ValueError(f"the policy of {label} must return finite actions; got "
                                 f"{np.array2string(a.ravel()[:6], precision=3)}")
            actions.append(a)
        return np.concatenate(actions)
