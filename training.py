"""Training (Algorithm 1): one agent type and training type flown in the
uavtrack environment, PD exploration boost, TD3 updates, multistage relabelling
and best-validation agent selection."""
from __future__ import annotations

import copy
import dataclasses
import functools
import time
from dataclasses import dataclass, field

import numpy as np
import torch

import rewards as rw
from scenarios import concat_episodes, scenario_episodes
from td3 import TD3, TD3Config
from uavtrack import ACTION_DIM, MAX_ACTION, STATE_DIM, Curriculum, EnvConfig, TrackingEnv, actor_policy, evaluate, pd_action


@dataclass(frozen=True)
class TrainConfig:
    total_steps: int = 20_000             # decision: env steps per training run (both phases); see README (budget)
    pd_explr_stps: int = 5_000            # decision (Table 2 lost): PDExplrStps, PD flies y, z
    pd_explr_noise: float = 0.3           # decision: Gaussian noise on the PD's action, in action units
    fm_fixed_fraction: float = 0.5        # decision: FM = fixed phase for this share of steps, then squares
    validate_every: int = 2_500           # decision: env steps between agent-selection evaluations
    n_validation: int = 16                # decision: validation episodes per target type
    validation_seed: int = 10_000         # seeded validation set, disjoint from the test seeds
    start_jitter_m: float = 0.05          # decision: uniform jitter on the RP starts
    relabel_buffer: bool = True           # decision: ML transitions get the current stage's reward when
                                          # sampled (False: the stale reward of the stage that stored them)

    def curriculum(self, training: str, reward_cfg: rw.RewardConfig) -> Curriculum:
        return Curriculum(training, self.total_steps, self.pd_explr_stps, self.fm_fixed_fraction,
                          reward_cfg.stage_fractions)


@dataclass
class TrainResult:
    actor_state: dict                     # the selected (best-validation) actor
    curve: list = field(default_factory=list)   # rows: (env_step, phase, stage, validation E cm)
    best_step: int = 0
    best_score: float = np.inf
    wall_s: float = 0.0
    update_s: float = 0.0                 # wall time inside TD3 updates
    updates_per_stage: list = field(default_factory=lambda: [0, 0, 0])   # TD3 updates in Algorithm 2 stages 1-3


class RewardLabels:
    """What each stored transition's reward is made of (reward terms and ending), kept in
    step with the replay buffer's rows so the rewards can be relabelled for a new
    Algorithm 2 stage (multistage agents; td3.py knows nothing of rewards)."""

    def __init__(self, capacity: int):
        self.terms = np.zeros((capacity, len(rw.TERMS)))
        self.success = np.zeros(capacity, bool)
        self.exited = np.zeros(capacity, bool)
        self.count = 0

    def add(self, info: dict) -> None:
        i = self.count
        self.terms[i], self.success[i], self.exited[i] = info["reward_terms"][0], info["success"][0], \
            info["area_exceeded"][0]
        self.count += 1

    def relabel(self, env: TrackingEnv, buffer, stage: int) -> None:
        """Every stored transition priced again as stage `stage` would price it (the same `env.price`)."""
        n = self.count
        if buffer.count != n:
            raise RuntimeError("reward labels out of step with the replay buffer")
        buffer.set_rewards(env.price(self.terms[:n], self.success[:n], self.exited[:n], stage))


def validation_set(training: str, cfg: EnvConfig, tc: TrainConfig) -> tuple:
    """Agent selection's fixed, seeded validation episodes: the training distribution
    (fixed for F; fixed and squares for FM)."""
    sets = [scenario_episodes("fixed", tc.n_validation, tc.validation_seed, cfg)]
    if training == "FM":
        sets.append(scenario_episodes("square", tc.n_validation, tc.validation_seed + 1, cfg))
    return concat_episodes(sets)


def _flushing_denormals(fn):
    """Run fn with denormal floats flushed to zero (x86 FTZ/DAZ), then restore the default.

    Denormals appear late in training and cost ~8 % of the update time here (measured
    on MLAE-F); the flag is per thread and affects numpy too, so it is not left on."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        torch.set_flush_denormal(True)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_flush_denormal(False)
    return wrapper


@_flushing_denormals
def train(agent_label: str, training: str, seed: int, tc: TrainConfig = TrainConfig(),
          td3_cfg: TD3Config = TD3Config(), env_cfg: EnvConfig = EnvConfig(),
          reward_cfg: rw.RewardConfig = rw.RewardConfig(), progress=None) -> TrainResult:
    """Algorithm 1 for one agent type (Table 4 label) and training type (F or FM).

    The first PDExplrStps steps are flown by the PD (with noise) and only fill
    the replay buffer; then TD3 flies y and z with Gaussian exploration noise,
    one TD3 update per environment step.  Every `validate_every` steps the
    current actor is scored on the validation set and the best one is kept; FM
    keeps the best actor of its moving phase only (validated on fixed and square
    episodes), so an FM agent is always one that has met moving targets.

    The env owns the schedule (`Curriculum`: target type and Algorithm 2 stage
    of each episode).  When the stage changes, a multistage agent's replay
    buffer is relabelled with the new stage's rewards (`RewardLabels`), so
    every minibatch carries the current stage's reward, unless
    `tc.relabel_buffer` is off (then stored rewards keep their own stage's).
    """
    if env_cfg.discount != td3_cfg.discount:
        raise ValueError("EnvConfig.discount prices the terminal endings and must equal TD3Config.discount")
    agent_type = rw.AGENTS[agent_label]
    curriculum = tc.curriculum(training, reward_cfg)       # raises on a training other than F or FM
    run = f"{agent_label}-{training}-s{seed}"
    rng = np.random.default_rng([seed, 1])            # exploration noise, independent of the env's stream
    agent = TD3(STATE_DIM, ACTION_DIM, MAX_ACTION, td3_cfg, seed=seed)
    env = TrackingEnv(1, None, agent_type, env_cfg, reward_cfg, seed=seed, curriculum=curriculum,
                      start_jitter_m=tc.start_jitter_m)
    labels = RewardLabels(tc.total_steps) if agent_type.multistage and tc.relabel_buffer else None
    buffer_stage = None                                # the stage the stored rewards were priced for
    val_eps = validation_set(training, env_cfg, tc)
    result = TrainResult(actor_state=copy.deepcopy(agent.actor.state_dict()))
    t0, step, episode, next_val = time.perf_counter(), 0, 0, tc.validate_every

    def validate(selectable: bool):
        res = evaluate(actor_policy(agent), val_eps, env_cfg.max_epsd_stps, tc.validation_seed, env_cfg=env_cfg)
        score = float(res["E"].mean())
        result.curve.append((step, "M" if env.episodes.moving else "F", env.stage, score))
        if selectable and score < result.best_score:
            result.best_score, result.best_step = score, step
            result.actor_state = copy.deepcopy(agent.actor.state_dict())
        return score

    while step < tc.total_steps:
        s, info = env.reset()                          # the curriculum picks targets and stage at env.env_steps
        episode += 1
        if labels is not None and env.stage != buffer_stage:
            if buffer_stage is not None:
                labels.relabel(env, agent.buffer, env.stage)      # Algorithm 2: the new stage's rewards
            buffer_stage = env.stage
        # FM's agent is selected among the actors that have flown moving targets only.
        selectable = training == "F" or env.episodes.moving
        done = False
        while not done and step < tc.total_steps:
            if step < tc.pd_explr_stps:      # Algorithm 1: PD exploration boost
                a = pd_action(info["O"], env.pd_gains, env_cfg)
                a = np.clip(a + rng.normal(0, tc.pd_explr_noise, a.shape), -1, 1)
            else:
                a = agent.explore(s, rng)
            s2, r, terminated, truncated, info = env.step(a)
            check_finite(run, step + 1, observation=s2, reward=r)    # never train on a NaN
            agent.buffer.add(s, a, s2, r, terminated)                 # Algorithm 1: AddExperienceToBuffer
            if labels is not None:
                labels.add(info)
            s, step = s2, step + 1
            done = bool(terminated[0] or truncated[0])
            if step > tc.pd_explr_stps:
                t_update = time.perf_counter()
                losses = agent.train()                                # Algorithm 1: TD3 update
                result.update_s += time.perf_counter() - t_update
                result.updates_per_stage[env.stage - 1] += 1
                check_finite(run, step, **losses)
            if step >= next_val:
                next_val += tc.validate_every
                score = validate(selectable)
                if progress is not None:
                    progress(step=step, episode=episode, stage=env.stage, phase="M" if env.episodes.moving else "F",
                             score=score, best=result.best_score, elapsed=time.perf_counter() - t0)
    if not result.curve or result.curve[-1][0] != step:
        validate(selectable)
    if result.best_score == np.inf:      # tiny budgets only: no selectable validation yet, keep the last actor
        result.best_score, result.best_step = result.curve[-1][3], step
        result.actor_state = copy.deepcopy(agent.actor.state_dict())
    result.wall_s = time.perf_counter() - t0
    return result


def check_finite(run: str, step: int, **quantities) -> None:
    """Raise FloatingPointError naming the run, the env step and the quantity that is NaN or inf.

    Losses are checked after every update, so non-finite weights surface at the update that made them."""
    for name, value in quantities.items():
        if not np.all(np.isfinite(value)):
            raise FloatingPointError(f"run {run}: non-finite {name} at env step {step}")


def load_actor(actor_state: dict, td3_cfg: TD3Config = TD3Config()) -> TD3:
    """A TD3 agent holding a selected actor, for evaluation (no replay buffer to speak of)."""
    agent = TD3(STATE_DIM, ACTION_DIM, MAX_ACTION, dataclasses.replace(td3_cfg, buffer_size=1))
    agent.actor.load_state_dict(actor_state)
    return agent

