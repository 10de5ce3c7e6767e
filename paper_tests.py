"""The paper's tests (Sec. IV) for any policy: each scenario's seeded test episodes, flown by
`uavtrack.evaluate`, scored as the rows of results.csv.

Every agent in results/ and both PD baselines are scored by `score`, so an agent trained anywhere else, e.g. by another library on the Gymnasium
environment UAVTrack-v0 (uavtrack_gym.py), is scored on exactly the same episodes, camera noise
included, by the same call:

    rows = paper_tests.score(lambda s, O: my_policy(s), n_episodes=32, agent="mine")

A policy is batched, as everywhere in uavtrack: `policy(s (N, 4), O (N, 9)) -> action (N, 2)`,
with s the state vector (y, z, v_y, v_z) the agents see and O the 9-value observation (which only
a PD needs).  Imports nothing but fidelity, scenarios and uavtrack (no gymnasium, no torch of its own).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

import fidelity as fd
import scenarios as sc
import uavtrack as ut

SCENARIOS = sc.SCENARIOS                         # Sec. IV.A-C (owned by scenarios.py)
BASELINES = ("PD", "PD-tuned")                   # the paper's PD, and the PD with gains tuned by baselines.tune_pd
FIELDS = ["agent", "training", "seed", "scenario", "episode", "E_y", "E_z", "E_y_meas", "E_z_meas", "exited"]

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


def episodes(scenario: str, n_episodes: int = 32) -> sc.EpisodeSet:
    """A scenario's seeded test episodes (scenarios.TEST_SEEDS): the same for every agent."""
    return sc.paper_test_episodes(scenario, n_episodes, ut.EnvConfig())


def score(policy: Policy, n_episodes: int = 32, agent: str = "policy", training: str = "-",
          seed: int = 0, fidelity="nominal", env_cfg: ut.EnvConfig = ut.EnvConfig()) -> list[dict]:
    """Fly `policy` on every scenario's test episodes (all of a scenario at once, for
    scenarios.TEST_STEPS steps, camera noise seeded by TEST_SEEDS as well) and return one row
    per episode with the columns of results.csv (FIELDS): the test errors E_y, E_z (RMS of the
    true error, cm; an exit counts at the area bound from then on, see uavtrack.evaluate), the
    measured errors, and whether the UAV left the area.  `agent`, `training` and `seed` only
    label the rows (the training seed of the agent, not a test seed).  A policy that returns an
    action of the wrong shape or a non-finite one raises ValueError (TrackingEnv.step): nothing
    NaN is ever scored.

    `fidelity` (a fidelity.RUNGS name or a fidelity.Fidelity) scores the policy in a perturbed world
    (latency, wind, ...), its draws seeded by the test seeds too, so every policy meets the same
    ones; a bad name raises ValueError.  `env_cfg` is the agent's (its action_history sets the state
    the policy is given)."""
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes <= 0:
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}")
    fidelity = fd.resolve(fidelity)
    rows = []
    for scenario in SCENARIOS:
        res = ut.evaluate(policy, episodes(scenario, n_episodes), sc.TEST_STEPS[scenario],
                          seed=sc.TEST_SEEDS[scenario], fidelity=fidelity, env_cfg=env_cfg)
        for i in range(n_episodes):
            rows.append({"agent": agent, "training": training, "seed": seed, "scenario": scenario,
                         "episode": i, "E_y": f"{res['E'][i, 0]:.4f}", "E_z": f"{res['E'][i, 1]:.4f}",
                         "E_y_meas": f"{res['E_meas'][i, 0]:.4f}", "E_z_meas": f"{res['E_meas'][i, 1]:.4f}",
                         "exited": int(res["exited"][i])})
    return rows
