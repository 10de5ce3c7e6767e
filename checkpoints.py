"""A trained agent from disk in one call: `load_agent(path)` turns a run's selected actor
(results/<grid>/runs/<run>/actor.pt, committed with the results) into a policy, with the
EnvConfig it needs and its labels, ready for paper_tests.score:

    agent = checkpoints.load_agent("results/paper20/runs/MLAE-F-s14")
    rows = paper_tests.score(agent.policy, env_cfg=agent.env_cfg, **agent.labels)

A checkpoint (written by experiments.store.save_checkpoint) is a torch dict: the actor's flat
parameters, its run's labels and whole settings, the results version.  This module owns reading
it and rebuilding the run's configs from its settings, so the reading path loads an agent
without the experiment machinery (which imports these from here).
"""
from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import rewards as rw
import training as trn
import uavtrack as ut
from td3 import TD3, TD3Config

# 2: networks in nets.py (flat parameter vectors; format 1 was torch.nn state dicts)
# 3: a checkpoint carries its run's settings and results version
CHECKPOINT_FORMAT = 3
ACTOR_FILE = "actor.pt"              # a run folder's selected actor


class CheckpointError(ValueError):
    """A path that holds no readable uavtrack checkpoint; the message names the path and why."""


def read_checkpoint(path) -> dict:
    """A checkpoint file's dict, checked for being one of this format; else CheckpointError."""
    import torch
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, weights_only=True)
    except Exception as e:               # truncated, corrupt, or not a torch file at all
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(e).__name__})") from None
    if not (isinstance(ckpt, dict) and {"actor", "agent", "training", "seed"} <= set(ckpt)):
        raise CheckpointError(f"{path} is not a uavtrack checkpoint")
    if ckpt.get("format") != CHECKPOINT_FORMAT or "settings" not in ckpt:
        raise CheckpointError(f"{path} was written by an incompatible version of uavtrack (checkpoint format "
                              f"{ckpt.get('format', 1)}, expected {CHECKPOINT_FORMAT})")
    return ckpt


def normalise_settings(settings: dict) -> dict:
    """A run's settings in today's layout, so that runs stored by older code compare with today's
    jobs: Algorithm 2's stage_fractions moved from reward_cfg to train_cfg; a config field added
    since takes its default (a new field's default always reproduces the code before it)."""
    s = copy.deepcopy(settings)
    if "stage_fractions" in s.get("reward_cfg", {}):
        s.setdefault("train_cfg", {}).setdefault("stage_fractions", s["reward_cfg"].pop("stage_fractions"))
    for key, cls in (("train_cfg", trn.TrainConfig), ("reward_cfg", rw.RewardConfig), ("env_cfg", ut.EnvConfig)):
        if key in s:
            for field, default in json.loads(json.dumps(asdict(cls()))).items():
                s[key].setdefault(field, default)
    s.setdefault("hidden", TD3Config().hidden)          # the networks' width, recorded since --hidden
    s.setdefault("batch_size", TD3Config().batch_size)  # TD3's minibatch, recorded since --batch-size
    return s


def configs(settings: dict) -> tuple:
    """(TrainConfig, RewardConfig, EnvConfig, TD3Config) rebuilt from a run's settings."""
    s = normalise_settings(settings)
    fields = lambda d: {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return (trn.TrainConfig(**fields(s["train_cfg"])), rw.RewardConfig(**fields(s["reward_cfg"])),
            ut.EnvConfig(**fields(s["env_cfg"])), TD3Config(hidden=s["hidden"], batch_size=s["batch_size"],
                                                                   bf16_hidden=s["bf16"]))


def arm_label(agent: str, tc: trn.TrainConfig, env_cfg: ut.EnvConfig) -> str:
    """An agent's label in the tables: its Table 4 label, marked when it was trained in another world
    (agent@rung, TrainConfig.fidelity) or with past actions in its state (+hK, EnvConfig.action_history)
    and past states (+sJ, EnvConfig.state_history), so that it never pools with the agents of the nominal world."""
    label = agent if tc.fidelity == "nominal" else f"{agent}@{tc.fidelity}"
    label += f"+h{env_cfg.action_history}" if env_cfg.action_history else ""
    return label + (f"+s{env_cfg.state_history}" if env_cfg.state_history else "")


@dataclass(frozen=True)
class Agent:
    """A stored run's selected actor, ready to fly."""
    policy: object                  # batched: policy(s (N, state_dim), O (N, 9)) -> actions (N, 2), noise-free
    env_cfg: ut.EnvConfig           # the run's: its action_history sets the state the policy is given
    agent: str                      # arm_label: the Table 4 label, marked when trained in another world
    training: str                   # F or FM
    seed: int                       # the training seed
    path: Path                      # the checkpoint it was read from

    @property
    def labels(self) -> dict:
        """The row labels of paper_tests.score (agent, training, seed)."""
        return {"agent": self.agent, "training": self.training, "seed": self.seed}


def parse_run_name(name: str) -> tuple[str, str, int]:
    """(agent, training, seed) of a run_name."""
    agent, training, seed = name.split("-")
    if not seed.startswith("s") or not seed[1:].isdigit():
        raise ValueError(f"{name!r} is not a run name (agent-training-sSEED)")
    return agent, training, int(seed[1:])


def load_actor(actor_state: dict, td3_cfg: TD3Config = TD3Config(), env_cfg: ut.EnvConfig = ut.EnvConfig()) -> TD3:
    """A TD3 agent holding a selected actor, for evaluation (no replay buffer to speak of); `env_cfg`
    the run's (its action_history sets the state size)."""
    agent = TD3(ut.state_dim(env_cfg), ut.ACTION_DIM, ut.MAX_ACTION, replace(td3_cfg, buffer_size=1))
    agent.actor.load_state_dict(actor_state)
    return agent


def load_agent(path) -> Agent:
    """The selected actor of a run as a policy: `path` is a run folder (results/<grid>/runs/<run>,
    holding actor.pt) or an actor.pt file.  A missing path, a folder without actor.pt, or a file
    that is not a checkpoint of this format raises one CheckpointError naming the path."""
    path = Path(path)
    if path.is_dir():
        if not (path / ACTOR_FILE).is_file():
            raise CheckpointError(f"{path} is not a run folder: it holds no {ACTOR_FILE} "
                                  f"(give results/<grid>/runs/<run> or its {ACTOR_FILE})")
        path = path / ACTOR_FILE
    elif not path.exists():
        raise CheckpointError(f"{path} does not exist (give a run folder results/<grid>/runs/<run> or its {ACTOR_FILE})")
    ckpt = read_checkpoint(path)
    try:
        tc, _, env_cfg, td3_cfg = configs(ckpt["settings"])
        actor = load_actor(ckpt["actor"], td3_cfg, env_cfg)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:     # settings or parameters that do not fit
        raise CheckpointError(f"{path} holds an actor that cannot be rebuilt ({type(e).__name__}: {e})") from None
    return Agent(trn.actor_policy(actor), env_cfg, arm_label(ckpt["agent"], tc, env_cfg), ckpt["training"],
                 int(ckpt["seed"]), path)
