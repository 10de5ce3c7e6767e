"""Training (Algorithm 1): one agent type and training type flown in the uavtrack environment, PD exploration
boost, TD3 updates, multistage relabelling and best-validation agent selection."""
from __future__ import annotations

import copy
import dataclasses
import functools
import time
from dataclasses import dataclass, field

import numpy as np
import torch

import rewards as rw
from scenarios import EpisodeSet, concat_episodes, scenario_episodes, training_episodes
from td3 import TD3, TD3Config
from uavtrack import (ACTION_DIM, MAX_ACTION, EnvConfig, NominalWorld, TrackingEnv, check_discount, evaluate, pd_action,
                      state_dim)


TRAININGS = ("F", "FM")          # Sec. IV: fixed targets only, or fixed then moving (Algorithm 1)


def check_count(name: str, value, least: int = 1) -> None:
    """TypeError unless `value` is an int (not a bool), ValueError if below `least`, naming `name` and the value."""
    need = {0: "a non-negative integer", 1: "a positive integer"}.get(least, f"an integer >= {least}")
    wrong_type = isinstance(value, bool) or not isinstance(value, (int, np.integer))
    if wrong_type or value < least:
        raise (TypeError if wrong_type else ValueError)(f"{name} must be {need}, got {value!r}")


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_real(name: str, value, low: float = 0.0, high: float = np.inf) -> None:
    """TypeError unless `value` is a real number (not a bool), ValueError unless finite and in [low, high]."""
    need = f"a finite number in [{low}, {high}]" if high < np.inf else f"a finite number >= {low}"
    if not (_is_real(value) and np.isfinite(value) and low <= value <= high):
        raise (ValueError if _is_real(value) else TypeError)(f"{name} must be {need}, got {value!r}")


def agent_of(label: str) -> rw.AgentType:
    """The agent type of a Table 4 label; ValueError naming the label and the labels otherwise."""
    if not isinstance(label, str) or label not in rw.AGENTS:
        raise ValueError(f"unknown agent {label!r}: use one of {' '.join(rw.AGENTS)} (Table 4)")
    return rw.AGENTS[label]


def run_name(agent: str, training: str, seed: int) -> str:
    """A training run's name, e.g. MLAE-F-s0: its folder under runs/ and its label in every table."""
    return f"{agent}-{training}-s{seed}"


@dataclass(frozen=True)
class TrainConfig:
    total_steps: int = 20_000             # decision: env steps per training run (both phases); see docs/results.md (budget)
    pd_explr_stps: int = 5_000            # decision (Table 2 lost): PDExplrStps, PD flies y, z
    pd_explr_noise: float = 0.3           # decision: Gaussian noise on the PD's action, in action units
    fm_fixed_fraction: float = 0.5        # decision: FM = fixed phase for this share of steps, then squares
    validate_every: int = 2_500           # decision: env steps between agent-selection evaluations
    n_validation: int = 16                # decision: validation episodes per target type
    validation_seed: int = 10_000         # seeded validation set, disjoint from the test seeds
    start_jitter_m: float = 0.05          # decision: uniform jitter on the RP starts
    relabel_buffer: bool = True           # decision: ML transitions get the current stage's reward (False: their own's)
    stage_fractions: tuple = (1 / 3, 1 / 3, 1 / 3)   # decision: Algorithm 2 stage lengths, shares of the TD3 phase
    fidelity: str = "nominal"             # the name of the world trained (and validated) in (train's world=):
                                          # "nominal" = the paper's world; others name the ladder's (ladder.names())
    vehicles: int = 1                     # UAVs flown in lockstep, a transition each per env step (1: Algorithm 1)
    update_every: int = 1                 # transitions per TD3 update (1: Algorithm 1's one update per env step)
    privileged_critic: bool = False       # the critics also see the drawn world (asymmetric actor-critic)

    def __post_init__(self):
        # Refused here, not steps into a training run (a float budget, a NaN noise, a share past 1).
        for f, least in (("total_steps", 1), ("pd_explr_stps", 0), ("validate_every", 1), ("n_validation", 1),
                         ("validation_seed", 0), ("vehicles", 1), ("update_every", 1)):                 # numpy seeds are non-negative
            check_count(f"TrainConfig.{f}", getattr(self, f), least)
        if self.pd_explr_stps > self.total_steps:     # a run of PD steps alone, no TD3 update
            raise ValueError(f"TrainConfig.pd_explr_stps must be at most total_steps ({self.total_steps}), "
                             f"got {self.pd_explr_stps}")
        for f, high in (("pd_explr_noise", np.inf), ("fm_fixed_fraction", 1.0), ("start_jitter_m", np.inf)):
            check_real(f"TrainConfig.{f}", getattr(self, f), 0.0, high)
        for f in ("relabel_buffer", "privileged_critic"):
            if not isinstance(getattr(self, f), (bool, np.bool_)):
                raise TypeError(f"TrainConfig.{f} must be True or False, got {getattr(self, f)!r}")
        shares, need = self.stage_fractions, "3 finite non-negative shares adding up to 1"
        if not isinstance(shares, (tuple, list)) or len(shares) != 3 or not all(map(_is_real, shares)):
            raise TypeError(f"TrainConfig.stage_fractions must be {need}, got {shares!r}")
        if not (np.isfinite(shares).all() and min(shares) >= 0 and abs(sum(shares) - 1) <= 1e-9):
            raise ValueError(f"TrainConfig.stage_fractions must be {need}, got {shares!r}")
        if not isinstance(self.fidelity, str):                 # the world's name; train checks it names the world
            raise TypeError(f"TrainConfig.fidelity must be a world's name, got {self.fidelity!r}")

    def with_budget(self, total_steps: int) -> "TrainConfig":
        """This schedule at another budget: PDExplrStps at most a quarter of it (the rule of --steps)."""
        check_count("total_steps", total_steps)
        return dataclasses.replace(self, total_steps=total_steps, pd_explr_stps=min(self.pd_explr_stps, total_steps // 4))


@dataclass(frozen=True)
class Curriculum:
    """Algorithms 1-2's schedule on one clock, the env steps of a training run: which targets an episode gets (F:
    fixed; FM: fixed, then moving squares) and which Algorithm 2 stage rewards it.  Both change only at an episode
    start.  An episode source of the env (scenarios.EpisodeSource).

    The stage clock runs over the TD3 phase only (env steps after PDExplrStps, one TD3 update each), so each stage
    gets its `stage_fractions` share of the TD3 updates at any budget; the PD exploration steps are in stage 1."""
    training: str                        # F or FM
    cfg: TrainConfig = TrainConfig()     # the schedule's numbers
    env_cfg: EnvConfig = EnvConfig()     # where the targets are

    def __post_init__(self):
        if self.training not in TRAININGS:
            raise ValueError(f"training must be F or FM, got {self.training!r}")

    @property
    def moving_from(self) -> int:
        """The env step from which FM's episodes have moving targets (never, for F)."""
        c = self.cfg
        return int(c.total_steps * c.fm_fixed_fraction) if self.training == "FM" else c.total_steps

    def moving(self, step: int) -> bool:
        return step >= self.moving_from

    def stage(self, step: int) -> int:
        """Algorithm 2 stage of an episode starting at env step `step`."""
        td3_steps = max(self.cfg.total_steps - self.cfg.pd_explr_stps, 1)
        return rw.stage_at(max(step - self.cfg.pd_explr_stps, 0) / td3_steps, self.cfg.stage_fractions)

    def draw(self, rng: np.random.Generator, n: int, env_steps: int) -> tuple[EpisodeSet, int]:
        """n training episodes (RP starts with jitter, or squares) and their stage, at env step `env_steps`."""
        stage = self.stage(env_steps)
        return training_episodes(self.moving(env_steps), rng, self.env_cfg, self.cfg.start_jitter_m, n), stage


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

    def add(self, info: dict, rows: np.ndarray) -> None:
        """The labels of the transitions of the UAVs `rows` (N,) bool, in the order the buffer stores them."""
        i, k = self.count, int(np.count_nonzero(rows))
        self.terms[i:i + k], self.success[i:i + k], self.exited[i:i + k] = info["reward_terms"][rows], \
            info["success"][rows], info["area_exceeded"][rows]
        self.count += k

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
    """Run fn with denormals flushed to zero (x86 FTZ/DAZ): they appear late in training and slow the
    updates (docs/performance.md); the flag is per thread and affects numpy too, so it is restored after."""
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
          reward_cfg: rw.RewardConfig = rw.RewardConfig(), progress=None, world=None) -> TrainResult:
    """Algorithm 1 for one agent type (Table 4 label) and training type (F or FM).

    The first PDExplrStps steps are flown by the PD (with noise) and only fill the replay buffer; then TD3 flies y
    and z with Gaussian exploration noise, one TD3 update per environment step.  Every `validate_every` steps the
    current actor is scored on the validation set and the best one is kept; FM keeps the best actor of its moving
    phase only (validated on fixed and square episodes), so an FM agent is always one that has met moving targets.

    The env owns the schedule (`Curriculum`: target type and Algorithm 2 stage of each episode).  When the stage
    changes, a multistage agent's replay buffer is relabelled with the new stage's rewards (`RewardLabels`), so
    every minibatch carries the current stage's reward, unless `tc.relabel_buffer` is off (then stored rewards keep
    their own stage's).

    Beyond the paper, a cheaper schedule (decision 33): `tc.vehicles` UAVs in lockstep, a TD3 update
    every `tc.update_every` transitions (the budget and every schedule count transitions); with
    `tc.privileged_critic`, an asymmetric actor-critic: the critics also see the world's `privileged()`.

    `world` is the world trained in (TrackingEnv's world=; the paper's by default), and its `validation` (if it has
    one; else itself) the one agent selection validates in; its `name` must be tc.fidelity, the name the run
    records (a world beyond the paper's comes from outside: ladder.world(tc.fidelity)).
    """
    agent_type = agent_of(agent_label)
    world = NominalWorld() if world is None else world
    if getattr(world, "name", None) != tc.fidelity:
        raise ValueError(f"TrainConfig.fidelity is {tc.fidelity!r} but the world given is {world!r}: train in "
                         f"world=ladder.world({tc.fidelity!r}), or set TrainConfig.fidelity to the world's name")
    curriculum = Curriculum(training, tc, env_cfg)     # raises on a training other than F or FM
    check_count("seed", seed, least=0)
    check_discount(env_cfg, td3_cfg.discount)
    extra = getattr(world, "privileged_dim", None) if tc.privileged_critic else 0
    if extra is None:
        raise ValueError(f"TrainConfig.privileged_critic needs a world that shows the critic what it drew "
                         f"(ladder.world('ranges')), got {world!r}")
    rng = np.random.default_rng([seed, 1])            # exploration noise, independent of the env's stream
    agent = TD3(state_dim(env_cfg), ACTION_DIM, MAX_ACTION, td3_cfg, seed=seed, critic_extra_dim=extra)
    env = TrackingEnv(tc.vehicles, curriculum, agent_type, env_cfg, reward_cfg, seed=seed, world=world)
    labels = RewardLabels(tc.total_steps) if agent_type.multistage and tc.relabel_buffer else None
    selection = Selection(validation_set(training, env_cfg, tc), tc, env_cfg, reward_cfg, agent,
                          getattr(world, "validation", world))
    run = _Run(run_name(agent_label, training, seed), training, tc, agent, env, labels, selection, rng, progress)
    while run.step < tc.total_steps:
        run.episode()
    selection.finish(agent, run.step, run.phase, env.stage, run.selectable)
    res = run.result
    res.actor_state, res.curve, res.best_step, res.best_score = (selection.actor_state, selection.curve,
                                                                 selection.best_step, selection.best_score)
    res.wall_s = time.perf_counter() - run.t0
    return res


class _Run:
    """Algorithm 1's loop, one episode (of every UAV, in lockstep) at a time; `step` counts transitions."""

    def __init__(self, name, training, tc, agent, env, labels, selection, rng, progress):
        self.name, self.training, self.tc, self.agent, self.env, self.labels = name, training, tc, agent, env, labels
        self.selection, self.rng, self.progress, self.result = selection, rng, progress, TrainResult(actor_state={})
        self.t0, self.step, self.episodes, self.next_val = time.perf_counter(), 0, 0, tc.validate_every
        self.owed = 0                                  # transitions not yet followed by their TD3 update
        self.buffer_stage, self.phase, self.selectable = None, "F", True   # buffer_stage: the stored rewards' stage

    def episode(self) -> None:
        tc, agent, env = self.tc, self.agent, self.env
        s, info = env.reset()                          # the curriculum picks targets and stage at env.env_steps
        self.episodes += env.n
        if self.labels is not None and env.stage != self.buffer_stage:
            if self.buffer_stage is not None:
                self.labels.relabel(env, agent.buffer, env.stage)      # Algorithm 2: the new stage's rewards
            self.buffer_stage = env.stage
        # FM's agent is selected among the actors that have flown moving targets only.
        self.selectable = self.training == "F" or env.episodes.moving
        self.phase = "M" if env.episodes.moving else "F"
        flying, p = np.ones(env.n, bool), self.privileged()    # the UAVs whose episode goes on; the critic's extra
        while flying.any() and self.step < tc.total_steps:
            room = tc.total_steps - self.step          # the budget is exact: no transition past it
            if room < env.n:
                flying &= np.cumsum(flying) <= room
            if self.step < tc.pd_explr_stps:           # Algorithm 1: PD exploration boost
                a = pd_action(info["O"], env.pd_gains, env.cfg)
                a = np.clip(a + self.rng.normal(0, tc.pd_explr_noise, a.shape), -1, 1)
            else:
                a = agent.explore(s, self.rng)
            s2, r, terminated, truncated, info = env.step(a, flying)
            check_finite(self.name, self.step + 1, observation=s2[flying], reward=r[flying])   # never train on a NaN
            p2 = self.privileged()                     # AddExperienceToBuffer (and the critic's extra at s and s')
            agent.buffer.add(s[flying], a[flying], s2[flying], r[flying], terminated[flying], p[flying], p2[flying])
            if self.labels is not None:
                self.labels.add(info, flying)
            before, self.step = self.step, self.step + int(np.count_nonzero(flying))
            s, p, flying = s2, p2, flying & ~(terminated | truncated)
            self.owed += max(self.step - max(before, tc.pd_explr_stps), 0)    # TD3 learns after the boost
            while self.owed >= tc.update_every:                  # Algorithm 1: TD3 update
                self.owed -= tc.update_every
                t_update = time.perf_counter()
                losses = agent.train()
                self.result.update_s += time.perf_counter() - t_update
                self.result.updates_per_stage[env.stage - 1] += 1
                check_finite(self.name, self.step, **losses)
            if self.step >= self.next_val:
                self.validate()

    def privileged(self) -> np.ndarray:
        """What only an asymmetric critic sees of each UAV's world now; (N, 0) for TD3's own critic."""
        return self.env.world.privileged() if self.agent.buffer.extra_dim else np.zeros((self.env.n, 0))

    def validate(self) -> None:
        self.next_val += self.tc.validate_every
        score = self.selection.validate(self.agent, self.step, self.phase, self.env.stage, self.selectable)
        if self.progress is not None:
            self.progress(step=self.step, episode=self.episodes, stage=self.env.stage, phase=self.phase,
                          score=score, best=self.selection.best_score, elapsed=time.perf_counter() - self.t0)


class Selection:
    """Agent selection (a decision; the paper selects agents but its procedure is lost): every
    `validate_every` env steps the current actor flies the seeded validation set, and the
    selectable actor with the least mean E is kept; the validations are the learning curve."""

    def __init__(self, episodes: EpisodeSet, tc: TrainConfig, env_cfg: EnvConfig, reward_cfg: rw.RewardConfig,
                 agent: TD3, world=None):
        self.episodes, self.tc, self.env_cfg, self.reward_cfg = episodes, tc, env_cfg, reward_cfg
        self.world = NominalWorld() if world is None else world         # the world validated in
        self.curve = []                       # rows: (env step, phase, stage, validation E cm)
        self.best_score, self.best_step = np.inf, 0
        self.actor_state = copy.deepcopy(agent.actor.state_dict())

    def validate(self, agent: TD3, step: int, phase: str, stage: int, selectable: bool) -> float:
        """Score the current actor at env step `step`; keep it if selectable and the best so far."""
        res = evaluate(actor_policy(agent), self.episodes, self.env_cfg.max_epsd_stps, self.tc.validation_seed,
                       env_cfg=self.env_cfg, reward_cfg=self.reward_cfg, world=self.world)
        score = float(res["E"].mean())
        self.curve.append((step, phase, stage, score))
        if selectable and score < self.best_score:
            self.best_score, self.best_step = score, step
            self.actor_state = copy.deepcopy(agent.actor.state_dict())
        return score

    def finish(self, agent: TD3, step: int, phase: str, stage: int, selectable: bool) -> None:
        """At the end of training: validate the last actor unless it just was; with no selectable
        validation at all (tiny budgets only) keep the last actor."""
        if not self.curve or self.curve[-1][0] != step:
            self.validate(agent, step, phase, stage, selectable)
        if self.best_score == np.inf:
            self.best_score, self.best_step = self.curve[-1][3], step
            self.actor_state = copy.deepcopy(agent.actor.state_dict())


def check_finite(run: str, step: int, **quantities) -> None:
    """Raise FloatingPointError naming the run, the env step and the quantity that is NaN or inf.

    Losses are checked after every update, so non-finite weights surface at the update that made them."""
    for name, value in quantities.items():
        if not np.all(np.isfinite(value)):
            raise FloatingPointError(f"run {run}: non-finite {name} at env step {step}")


def actor_policy(agent: TD3):
    """A TD3 actor as a policy of uavtrack.evaluate: the deterministic mu(s), no exploration noise."""
    return lambda s, O: agent.select_action(s)
