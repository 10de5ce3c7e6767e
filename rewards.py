"""The paper's rewarding model: Eq. (1)-(7), the multistage schedule (Algorithm 2)
and the agent labelling of Table 4.

All reward functions are pure and vectorised over a leading axis N; inputs are
the relative position, velocity and acceleration (target minus UAV) in y and z.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RewardConfig:
    w_p: float = 1.0                  # decision (Table 2 lost): position weight, Eq. (1)
    w0_v: float = 0.5                 # decision (Table 2 lost): velocity weight / w_{0,v} of Eq. (5)
    w0_a: float = 0.25                # decision (Table 2 lost): acceleration weight / w_{0,a} of Eq. (6)
    max_rel_pos_m: tuple = (1.0, 0.8)     # MaxRelPos (y, z): area bounds, give R_p of Eq. (2)
    max_rel_vel_mps: float = 1.0      # decision: velocity limit, gives R_v of Eq. (3)
    max_rel_acc_mps2: float = 2.0     # decision: acceleration limit (= action scale), gives R_a of Eq. (4)
    frame_half_widths_m: tuple = (0.4, 0.2, 0.1, 0.05, 0.025)  # decision 8: K = 5 nested square frames f_1..f_K
    frame_bonuses: tuple = (20.0, 40.0, 60.0, 80.0, 100.0)     # paper Sec. IV: c_1..c_5
    reward_scale: float = 0.01        # decision: uniform scale for all agents (TD3 stability, see README)
    cumulative_stages: bool = True    # decision 9: stage k rewards terms 1..k; False -> only term k
    exit_price_factor: float = 1.0    # sensitivity: multiplies the exit return (1 = as the README's decision);
                                      # 1 / penalty scale holds the exit price at the baseline's ratio to success

    def __post_init__(self):
        if list(self.frame_half_widths_m) != sorted(self.frame_half_widths_m, reverse=True):
            raise ValueError("frame_half_widths_m must decrease: the frames f_1..f_K are nested, outermost first")
        if len(self.frame_bonuses) != len(self.frame_half_widths_m):
            raise ValueError("one bonus c_k per frame f_k")

    @property
    def R_p(self) -> float:
        """Max of y^2 + z^2 inside the area (Eq. (2) normaliser)."""
        return self.max_rel_pos_m[0] ** 2 + self.max_rel_pos_m[1] ** 2

    @property
    def R_v(self) -> float:
        return 2.0 * self.max_rel_vel_mps ** 2

    @property
    def R_a(self) -> float:
        return 2.0 * self.max_rel_acc_mps2 ** 2


@dataclass(frozen=True)
class AgentType:
    """One row of Table 4: how an agent's reward is built."""
    label: str
    multistage: bool     # ML (Algorithm 2) vs C (all terms from the first episode)
    achievement: bool    # A: Eq. (7) frames
    exponential: bool    # E: Eq. (5)-(6) weights


# Table 4 labelling coding.
AGENTS = {a.label: a for a in [
    AgentType("C", False, False, False), AgentType("CE", False, False, True),
    AgentType("CA", False, True, False), AgentType("CAE", False, True, True),
    AgentType("ML", True, False, False), AgentType("MLE", True, False, True),
    AgentType("MLA", True, True, False), AgentType("MLAE", True, True, True),
]}
# the two reward families, from each agent's Eq. (7) flag: CA, CAE, MLA, MLAE and C, CE, ML, MLE
FAMILIES = {"achievement": tuple(a for a, spec in AGENTS.items() if spec.achievement),
            "classical": tuple(a for a, spec in AGENTS.items() if not spec.achievement)}


def _squared_norm(yz: np.ndarray) -> np.ndarray:
    """y^2 + z^2 of (N, 2) rows (written out: numpy's reductions along a short last axis are slow)."""
    return yz[:, 0] * yz[:, 0] + yz[:, 1] * yz[:, 1]


def normalised_terms(rel_pos, rel_vel, rel_acc, cfg: RewardConfig):
    """Eq. (2)-(4): r̄_p, r̄_v, r̄_a, each (N,), from (N, 2) arrays of (y, z).  Each term is clipped at 1,
    its value at the normalising maximum, so a step reward is at least -(w_p + w_v + w_a): the exit
    penalty relies on that bound."""
    r_p = _squared_norm(rel_pos) / cfg.R_p
    r_v = _squared_norm(rel_vel) / cfg.R_v
    r_a = _squared_norm(rel_acc) / cfg.R_a
    return np.minimum(r_p, 1.0), np.minimum(r_v, 1.0), np.minimum(r_a, 1.0)


def weights(rel_vel, rel_acc, exponential: bool, cfg: RewardConfig):
    """(w_v, w_a), each (N,): constant, or Eq. (5)-(6) w = w_0 e^{-|.|} when exponential."""
    n = rel_vel.shape[0]
    if not exponential:
        return np.full(n, cfg.w0_v), np.full(n, cfg.w0_a)
    w_v = cfg.w0_v * np.exp(-np.sqrt(_squared_norm(rel_vel)))   # Eq. (5), e^{-|v_rel|}
    w_a = cfg.w0_a * np.exp(-np.sqrt(_squared_norm(rel_acc)))   # Eq. (6), e^{-|a_rel|}
    return w_v, w_a


def stage_mask(stage: int, cfg: RewardConfig) -> tuple:
    """Algorithm 2: which of (position, velocity, acceleration) terms stage 1, 2 or 3 rewards."""
    if stage not in (1, 2, 3):
        raise ValueError(f"multistage stage must be 1, 2 or 3, got {stage}")
    if cfg.cumulative_stages:
        return tuple(k < stage for k in range(3))
    return tuple(k == stage - 1 for k in range(3))


def stage_at(progress: float, stage_fractions: tuple) -> int:
    """Algorithm 2 stage (1, 2 or 3) for a training progress in [0, 1] (TrainConfig.stage_fractions)."""
    edges = np.cumsum(stage_fractions)
    return int(min(np.searchsorted(edges, progress, side="right"), 2)) + 1


def achievement_bonus(rel_pos, cfg: RewardConfig) -> np.ndarray:
    """Eq. (7): c_k of the innermost frame f_k that contains the target, else 0. (N,)  Frame f_k is the
    square |y|, |z| <= half_width_k around the aim point; the frames are nested (f_1 outermost), so the
    target lies in exactly the first `count` of them, and the innermost is f_count."""
    m = np.maximum(np.abs(rel_pos[:, 0]), np.abs(rel_pos[:, 1]))          # in f_k iff m <= half_width_k
    count = (m <= np.asarray(cfg.frame_half_widths_m)[:, None]).sum(axis=0)
    return np.asarray((0.0,) + tuple(cfg.frame_bonuses))[count]


# The columns of reward_terms: everything a step reward is made of, so that a stored
# transition can be given the reward of another stage (relabelling, training.train).
TERMS = ("r_p", "r_v", "r_a", "w_v", "w_a", "bonus")


def reward_terms(rel_pos, rel_vel, rel_acc, agent: AgentType, cfg: RewardConfig) -> np.ndarray:
    """The components of `agent`'s step reward, (N, 6) in the order of TERMS:
    Eq. (2)-(4) normalised terms, the velocity and acceleration weights (Eq. (5)-(6)
    for E agents, constants otherwise) and the Eq. (7) bonus (0 for non-A agents)."""
    r_p, r_v, r_a = normalised_terms(rel_pos, rel_vel, rel_acc, cfg)
    w_v, w_a = weights(rel_vel, rel_acc, agent.exponential, cfg)
    bonus = achievement_bonus(rel_pos, cfg) if agent.achievement else np.zeros_like(r_p)
    return np.stack([r_p, r_v, r_a, w_v, w_a, bonus], axis=1)


def stage_reward(terms: np.ndarray, agent: AgentType, stage: int, cfg: RewardConfig) -> np.ndarray:
    """Eq. (1) (+ Eq. (7)) from the components of `reward_terms`, for an Algorithm 2 stage. (N,)

    ML agents use only the terms of their stage; C agents always all three."""
    use_p, use_v, use_a = stage_mask(stage, cfg) if agent.multistage else (True, True, True)
    r_p, r_v, r_a, w_v, w_a, bonus = terms.T
    return bonus - (cfg.w_p * r_p * use_p + w_v * r_v * use_v + w_a * r_a * use_a)


def reward(rel_pos, rel_vel, rel_acc, agent: AgentType, stage: int, cfg: RewardConfig) -> np.ndarray:
    """Step reward of `agent` (unscaled), (N,).  Eq. (1): r = -w_p r̄_p - w_v r̄_v - w_a r̄_a; E agents
    weight velocity and acceleration by Eq. (5)-(6); A agents add the Eq. (7) bonus; ML agents use only
    the terms of their Algorithm 2 stage, C agents all three.  The env computes the same in two steps
    (reward_terms in TrackingEnv.step, stage_reward in TrackingEnv.price), to price a stored step again."""
    return stage_reward(reward_terms(rel_pos, rel_vel, rel_acc, agent, cfg), agent, stage, cfg)


def reward_bounds(agent: AgentType, cfg: RewardConfig) -> tuple:
    """(worst, best) possible unscaled step reward of `agent`, for the endings (uavtrack.TrackingEnv):
    leaving the area pays the worst discounted return, success the best one."""
    worst = -(cfg.w_p + cfg.w0_v + cfg.w0_a)
    best = max(cfg.frame_bonuses) if agent.achievement else 0.0
    return worst, best
