"""A teacher that sees the world and a student that sees only its history (decision 35).

The teacher is TD3 (training.train's loop) whose state also holds the values of the world drawn for its episode
(`ladder.worlds.PRIVILEGED`, each over the top of its range): its actor and its critics see them.  Trained
over the range, it bounds what adaptation can give: how near one policy gets to each world's specialists
when it knows the world.  The student sees only the range design's state (its last 16 states and actions) and
is trained to act as the teacher would, on its own rollouts over the range, by DAgger (Ross et al., AISTATS
2011): the teacher flies the first batch of episodes, the student every later one, and every state the
student meets is labelled with the teacher's action there; the student regresses the labels (mean squared
error, Adam).  This is RMA's second phase (Kumar et al., RSS 2021) without the latent and RAPTOR's
meta-imitation (Eschmann et al., 2025) with one teacher that sees the world in place of one a world.

The student's actor is an ordinary actor (checkpoints.load_agent flies it); the teacher's needs the world's
values beside the state, so it flies through `teacher_policy` in a `Seen` world.  Nothing here is on the
paper's reading path: it plugs into training.train's loop and TrackingEnv from outside.  The commands that
train the arms and write their runs: experiments/adaptation.py.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

import checkpoints
import ladder
import ladder.fidelity as fd
import training as trn
import uavtrack as ut
from ladder.worlds import PRIVILEGED, MixedWorld, privileged_scale
from quad_dynamics import QuadConfig
from td3 import TD3

ROOT = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------- what the teacher sees

def told_values(fid: fd.Fidelity, n: int) -> np.ndarray:
    """PRIVILEGED's values (its units) of a world with no perturbation processes of its own (the paper's world,
    a rigid-body engine flying it), as the fidelity `fid` that stands for it gives them: its autopilot's lags,
    latency, frame period, odometry and misalignment; no thrust error, wind or odometry bias.  (N, 14)."""
    plant = fid.autopilot.plant(QuadConfig())
    v = (plant.tau_attitude_s, plant.tau_thrust_s, 0.0, fid.perception.latency_s, 1.0 / fid.perception.detection_rate_hz,
         fid.odometry.noise_mps, fid.odometry.bias_walk_mps_sqrt_s, fid.tag_pose.misalignment_rad)
    return np.column_stack([np.broadcast_to(x, n) for x in v] + [np.zeros((n, 6))])


def world_values(built, n: int, scale: np.ndarray, told: fd.Fidelity = fd.NOMINAL) -> np.ndarray:
    """The teacher's view of a batch's world (TrackingEnv.world, built at reset) at this step: PRIVILEGED's
    values over `scale` (the training range's privileged_scale), (N, 14).  A range's world and a rung's have
    them (the critic's `privileged`); a world without perturbation processes is told them by `told`."""
    if isinstance(built, MixedWorld):                     # a world per episode: each group's values, in their units
        raw = np.empty((built.n, len(PRIVILEGED)))
        for idx, w in built.groups:
            raw[idx] = w.privileged()
    elif hasattr(built, "privileged"):
        raw = built.privileged()
    else:
        raw = told_values(told, n)
    return raw / scale


class TeacherEnv(ut.TrackingEnv):
    """TrackingEnv whose state is followed by its world's values (world_values): the teacher's state."""

    def __init__(self, *args, scale: np.ndarray, **kwargs):
        super().__init__(*args, **kwargs)
        self.scale = scale

    def _state(self) -> np.ndarray:
        return np.concatenate([super()._state(), world_values(self.world, self.n, self.scale)],
                              axis=1).astype(np.float32)


class Seen:
    """A world (ladder.world's) whose batch world, built at each reset, is kept, so a policy flown in it can be
    shown the world's values (`values`) beside the state evaluate gives it: how the teacher is flown in
    uavtrack.evaluate, paper_tests.score and training.Selection, which know nothing of it.  `told`: what a
    world without perturbation processes is told it is (world_values).  Its blinking-camera copy (a test
    protocol's reading) keeps its batch world here too."""

    def __init__(self, world, scale: np.ndarray, told: fd.Fidelity = fd.NOMINAL, keeper: "Seen | None" = None):
        self.inner, self.scale, self.told, self.keeper, self.built = ladder.world(world), scale, told, keeper, None

    def __getattr__(self, name):                          # name, random, streams, privileged_dim: the world's
        return getattr(self.inner, name)

    def build(self, n, *args, **kwargs):
        built = self.inner.build(n, *args, **kwargs)
        (self.keeper or self).built = built
        return built

    def blinking(self, period_s: float, off_s: float) -> "Seen":
        return Seen(self.inner.blinking(period_s, off_s), self.scale, self.told, self.keeper or self)

    def values(self, n: int) -> np.ndarray:
        if self.built is None:
            raise RuntimeError("Seen.values before the world was built (a policy called before reset)")
        return world_values(self.built, n, self.scale, self.told)


class Seeing:
    """A TD3 agent whose actor sees the state and the world's values, as training.Selection's agent and as a
    policy (s, O) -> actions: the values come from the Seen world the episodes are flown in."""

    def __init__(self, agent, seen: Seen):
        self.agent, self.seen, self.actor = agent, seen, agent.actor

    def select_action(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, np.float32).reshape(-1, np.shape(s)[-1])
        return self.agent.select_action(np.concatenate([s, self.seen.values(len(s))], axis=1).astype(np.float32))

    def __call__(self, s, O):
        return self.select_action(s)


class _SeeingSelection(trn.Selection):
    """training.Selection of a teacher: it validates the actor with the validation world's values beside the state."""

    def __init__(self, *args, seen: Seen, **kwargs):
        super().__init__(*args, **kwargs)
        self.seen = seen

    def validate(self, agent, *args):
        return super().validate(Seeing(agent, self.seen), *args)     # (finish validates through this too)


def range_scale(world) -> np.ndarray:
    spec = getattr(ladder.world(world), "fidelity", None)
    if not isinstance(spec, ladder.ranges.Ranges):
        raise ValueError(f"a teacher is trained over a range (ladder.ranges.RANGES), got the world {world!r}")
    return privileged_scale(spec)


@trn._flushing_denormals
def train_teacher(agent_label: str, training: str, seed: int, tc: trn.TrainConfig, td3_cfg, env_cfg: ut.EnvConfig,
                  reward_cfg, progress=None) -> trn.TrainResult:
    """training.train's Algorithm 1 and selection, the state followed by the drawn world's values."""
    agent_type, world = trn.agent_of(agent_label), ladder.world(tc.fidelity)
    scale = range_scale(world)
    if tc.privileged_critic:
        raise ValueError("a teacher's critics see the world through its state: leave privileged_critic off")
    trn.check_count("seed", seed, least=0)
    ut.check_discount(env_cfg, td3_cfg.discount)
    rng = np.random.default_rng([seed, 1])
    agent = TD3(ut.state_dim(env_cfg) + len(PRIVILEGED), ut.ACTION_DIM, ut.MAX_ACTION, td3_cfg, seed=seed)
    env = TeacherEnv(tc.vehicles, trn.Curriculum(training, tc, env_cfg), agent_type, env_cfg, reward_cfg, seed=seed,
                     world=world, scale=scale)
    labels = trn.RewardLabels(tc.total_steps) if agent_type.multistage and tc.relabel_buffer else None
    seen = Seen(getattr(world, "validation", world), scale)
    selection = _SeeingSelection(trn.validation_set(training, env_cfg, tc), tc, env_cfg, reward_cfg, agent, seen,
                                 seen=seen)
    run = trn._Run(trn.run_name(agent_label, training, seed), training, tc, agent, env, labels, selection, rng,
                   progress)
    while run.step < tc.total_steps:
        run.episode()
    selection.finish(agent, run.step, run.phase, env.stage, run.selectable)
    res = run.result
    res.actor_state, res.curve, res.best_step, res.best_score = (selection.actor_state, selection.curve,
                                                                 selection.best_step, selection.best_score)
    res.wall_s = time.perf_counter() - run.t0
    return res


def actor_file(path) -> Path:
    """A run folder's actor.pt, or `path` itself if it is a file."""
    path = Path(path)
    return path / checkpoints.ACTOR_FILE if path.is_dir() else path


def load_teacher(path) -> tuple:
    """(TD3 agent holding the teacher's actor, its checkpoint) of a teacher run folder or its actor.pt; a
    checkpoint that is not a teacher's raises CheckpointError naming the path."""
    path = actor_file(path)
    ckpt = checkpoints.read_checkpoint(path)
    if "teacher" not in ckpt["settings"]:
        raise checkpoints.CheckpointError(f"{path} is not a teacher's checkpoint (python -m experiments.adaptation "
                                          "teacher writes them)")
    _, _, env_cfg, td3_cfg = checkpoints.configs(ckpt["settings"])
    agent = TD3(ut.state_dim(env_cfg) + len(PRIVILEGED), ut.ACTION_DIM, ut.MAX_ACTION,
                replace(td3_cfg, buffer_size=1))
    try:
        agent.actor.load_state_dict(ckpt["actor"])
    except (KeyError, ValueError, RuntimeError) as e:
        raise checkpoints.CheckpointError(f"{path}: the teacher's actor does not fit its settings' state (history "
                                          f"{env_cfg.state_history}, {len(PRIVILEGED)} world values): {e}") from None
    return agent, ckpt


def teacher_policy(path, world, told: fd.Fidelity = fd.NOMINAL) -> tuple:
    """(policy, the Seen world to fly it in, env_cfg, checkpoint) of a teacher, to fly in `world`."""
    agent, ckpt = load_teacher(path)
    tc, _, env_cfg, _ = checkpoints.configs(ckpt["settings"])
    seen = Seen(world, range_scale(tc.fidelity), told)
    return Seeing(agent, seen), seen, env_cfg, ckpt


# --------------------------------------------------------------------------- the student

class _Imitator:
    """A bare actor as training.Selection's agent."""

    def __init__(self, actor):
        self.actor = actor

    select_action = TD3.select_action                     # mu(s) of self.actor, for one state or a batch


def dagger_labels(student, teacher, s_aug: np.ndarray, state_dim: int, teacher_flies: bool) -> tuple:
    """One DAgger step: the action flown (the teacher's on the first batch, else the student's own) and the
    label of the student's state s_aug[:, :state_dim], the teacher's action on the whole state."""
    label = teacher.select_action(s_aug)
    flown = label if teacher_flies else student.select_action(s_aug[:, :state_dim])
    return flown, label


def imitation_step(actor, optimiser, states, labels, batch: int, generator) -> float:
    """One Adam step on the mean over a minibatch of |mu(s) - a_teacher|^2 (the actions' two entries summed)."""
    import torch
    idx = torch.randint(len(states), (batch,), generator=generator)
    s, a = states[idx], labels[idx]
    pi = actor(s)
    diff = pi - a
    actor.backward_from_action(pi, diff * (2.0 / batch))
    optimiser.step()
    return float(diff.square().sum() / batch)


@trn._flushing_denormals
def dagger(teacher, settings: dict, seed: int, world, scale: np.ndarray, steps: int = 50_000, vehicles: int = 32,
           lr: float = 1e-3, batch: int = 256, validate_every: int = 5_000, progress=None) -> tuple:
    """DAgger: a student of the run settings' state and width imitates `teacher` (select_action on the state
    followed by the world's values over `scale`) in `world`: `steps` transitions of `vehicles` UAVs in lockstep
    (F's fixed targets, RP starts, the whole 200 steps unless the UAV leaves the area), one Adam step per
    transition on the aggregated labels; every `validate_every` transitions the student flies the validation
    episodes of the settings and the best is kept (training.Selection).  Returns (TrainResult, TrainConfig)."""
    import torch
    from nets import Adam
    from td3 import Actor
    for name, v in (("steps", steps), ("vehicles", vehicles), ("batch", batch), ("seed", seed),
                    ("validate_every", validate_every)):
        trn.check_count(name, v, least=0 if name == "seed" else 1)
    trn.check_real("lr", lr)
    tc, reward_cfg, env_cfg, td3_cfg = checkpoints.configs(settings)
    tc = replace(tc, total_steps=steps, pd_explr_stps=0, vehicles=vehicles, validate_every=validate_every)
    d = ut.state_dim(env_cfg)
    generator = torch.Generator().manual_seed(seed)
    student = Actor(d, ut.ACTION_DIM, td3_cfg.hidden, ut.MAX_ACTION, torch.Generator().manual_seed(seed))
    optimiser = Adam(student.flat, student.grad, lr)
    imitator = _Imitator(student)
    env = TeacherEnv(vehicles, trn.Curriculum("F", tc, env_cfg), None, env_cfg, reward_cfg, seed=seed, world=world,
                     scale=scale)
    selection = trn.Selection(trn.validation_set("F", env_cfg, tc), tc, env_cfg, reward_cfg, imitator,
                              getattr(world, "validation", world))
    S, A = torch.zeros((steps, d)), torch.zeros((steps, ut.ACTION_DIM))
    res, t0, step, batches, next_val = trn.TrainResult(actor_state={}), time.perf_counter(), 0, 0, validate_every
    while step < steps:
        s_aug, info = env.reset()
        flying = np.ones(env.n, bool)
        while flying.any() and step < steps:
            flying &= np.cumsum(flying) <= steps - step            # the budget is exact
            a, label = dagger_labels(imitator, teacher, s_aug, d, teacher_flies=batches == 0)
            k = int(np.count_nonzero(flying))
            S[step:step + k], A[step:step + k] = torch.as_tensor(s_aug[flying, :d]), torch.as_tensor(label[flying])
            s_aug, _, _, truncated, info = env.step(a, flying)
            for _ in range(k):
                step += 1
                t_update = time.perf_counter()
                imitation_step(student, optimiser, S[:step], A[:step], batch, generator)
                res.update_s += time.perf_counter() - t_update
                res.updates_per_stage[0] += 1
            # Tests fly the whole horizon (no success ending): so does the student, until it leaves the area.
            flying &= ~info["area_exceeded"] & ~truncated
            if step >= next_val:
                next_val += validate_every
                score = selection.validate(imitator, step, "F", 1, True)
                if progress is not None:
                    progress(step=step, episode=batches * vehicles, stage=1, phase="F", score=score,
                             best=selection.best_score, elapsed=time.perf_counter() - t0)
        batches += 1
    selection.finish(imitator, step, "F", 1, True)
    res.actor_state, res.curve, res.best_step, res.best_score = (selection.actor_state, selection.curve,
                                                                 selection.best_step, selection.best_score)
    res.wall_s = time.perf_counter() - t0
    return res, tc


def train_student(teacher_path, seed: int, steps: int = 50_000, vehicles: int = 32, lr: float = 1e-3,
                  batch: int = 256, validate_every: int = 5_000, progress=None) -> tuple:
    """`dagger` of a teacher run (its folder or actor.pt) over its range.  Returns (TrainResult, the student's
    settings: the teacher's, its schedule replaced, and what it imitated)."""
    teacher, ckpt = load_teacher(teacher_path)
    tc = checkpoints.configs(ckpt["settings"])[0]
    world = ladder.world(tc.fidelity)
    res, tc = dagger(teacher, ckpt["settings"], seed, world, range_scale(world), steps, vehicles, lr, batch,
                     validate_every, progress)
    teacher_file = actor_file(teacher_path)
    where = teacher_file.resolve()
    settings = {k: v for k, v in ckpt["settings"].items() if k != "teacher"}
    settings["train_cfg"] = json.loads(json.dumps(asdict(tc)))
    settings["student"] = {"teacher": str(where.relative_to(ROOT)) if where.is_relative_to(ROOT) else str(where),
                           "teacher_sha256": hashlib.sha256(teacher_file.read_bytes()).hexdigest(),
                           "steps": steps, "vehicles": vehicles, "lr": lr, "batch": batch,
                           "rule": "DAgger: the teacher flies the first batch, the student every later one"}
    return res, settings


def imitation_gap(teacher_path, student_path, n: int = 16, steps: int = 100, seed: int = 123) -> dict:
    """How far the student is from its teacher on its own states, and how much the teacher leans on the world's
    values: the student flies n episodes of its range (F, seeded by `seed`) and on each of its states the rms
    over states and both actions (the action's units, +-1) of: the teacher's action; the student's less the
    teacher's; the teacher's less the teacher's shown another episode's values (all 14, the 8 drawn constants
    alone, the 6 per-step wind and odometry-bias values alone; episode i shown episode i + 1's)."""
    teacher, ckpt = load_teacher(teacher_path)
    student = checkpoints.load_agent(student_path)
    tc, reward_cfg, env_cfg, _ = checkpoints.configs(ckpt["settings"])
    world = ladder.world(tc.fidelity)
    env = TeacherEnv(n, trn.Curriculum("F", tc, env_cfg), None, env_cfg, reward_cfg, seed=seed, world=world,
                     scale=range_scale(world))
    d, other = ut.state_dim(env_cfg), np.roll(np.arange(n), -1)
    parts = {"all": slice(d, None), "constants": slice(d, d + 8), "wind_and_bias": slice(d + 8, None)}
    sums = dict.fromkeys(["teacher", "student_less_teacher", *parts], 0.0)
    s, _ = env.reset()
    for _ in range(steps):
        a_t, a_s = teacher.select_action(s), student.policy(s[:, :d], None)
        sums["teacher"] += float(np.sum(a_t ** 2))
        sums["student_less_teacher"] += float(np.sum((a_s - a_t) ** 2))
        for name, cols in parts.items():
            swapped = s.copy()
            swapped[:, cols] = s[other, cols]
            sums[name] += float(np.sum((teacher.select_action(swapped) - a_t) ** 2))
        s, *_ = env.step(a_s)
    return {k: float(np.sqrt(v / (n * steps * ut.ACTION_DIM))) for k, v in sums.items()}
