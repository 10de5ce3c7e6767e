"""TD3: Twin Delayed Deep Deterministic policy gradient (Fujimoto et al., 2018).

Depends on nothing of uavtrack's: any continuous-control environment with
Gymnasium's `reset`/`step` can be trained with it (see README).  The update in
`TD3.train` reads in the order of the TD3 algorithm:
target policy smoothing -> clipped double-Q target -> critic step ->
delayed actor step -> soft target updates.

Ending semantics follow Gymnasium: a transition stores `terminated` (a true
terminal: no bootstrap) and never `truncated` (a time limit: bootstrap from
the next state as usual).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, asdict

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class TD3Config:
    hidden: int = 256            # paper Table 3 (via text): two hidden layers of 256
    actor_lr: float = 3e-4       # Fujimoto default (paper: "the standards used by researchers")
    critic_lr: float = 3e-4      # Fujimoto default
    batch_size: int = 256        # Fujimoto default
    discount: float = 0.99       # Fujimoto default, gamma
    tau: float = 0.005           # Fujimoto default, soft target update rate
    policy_noise: float = 0.2    # Fujimoto default, target smoothing noise (x max_action)
    noise_clip: float = 0.5      # Fujimoto default (x max_action)
    policy_delay: int = 2        # Fujimoto default, critic updates per actor update
    expl_noise: float = 0.1      # Fujimoto default, Gaussian exploration noise (x max_action)
    buffer_size: int = 1_000_000  # Fujimoto default


class Actor(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, hidden: int, max_action: float):
        super().__init__()
        self.l1, self.l2 = nn.Linear(state_dim, hidden), nn.Linear(hidden, hidden)
        self.l3 = nn.Linear(hidden, action_dim)
        self.max_action = max_action

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        a = F.relu(self.l1(state))
        a = F.relu(self.l2(a))
        return self.max_action * torch.tanh(self.l3(a))


class TwinCritic(nn.Module):
    """Q1 and Q2 as one network with stacked weights: each layer is one batched
    matmul for the pair instead of two (faster on CPU, same mathematics)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int):
        super().__init__()
        sizes = [state_dim + action_dim, hidden, hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            # Two independent nn.Linear initialisations, stacked as (2, in, out).
            layers = [nn.Linear(fan_in, fan_out) for _ in range(2)]
            self.weights.append(nn.Parameter(torch.stack([l.weight.T.detach() for l in layers])))
            self.biases.append(nn.Parameter(torch.stack([l.bias.detach()[None] for l in layers])))

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(Q1, Q2) stacked: shape (2, B, 1)."""
        h = torch.cat([state, action], dim=1).expand(2, -1, -1)     # (2, B, in)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = F.relu(h)
        return h

    def q1(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.forward(state, action)[0]


class ReplayBuffer:
    """Ring buffer in preallocated torch tensors (no per-sample numpy -> torch copies)."""

    def __init__(self, state_dim: int, action_dim: int, size: int):
        self.size, self.ptr, self.count = size, 0, 0
        self.state = torch.zeros(size, state_dim)
        self.action = torch.zeros(size, action_dim)
        self.next_state = torch.zeros(size, state_dim)
        self.reward = torch.zeros(size, 1)
        self.not_done = torch.zeros(size, 1)

    def add(self, state, action, next_state, reward, terminated) -> None:
        """Add a batch of transitions (leading axis) or a single one."""
        s = torch.as_tensor(np.asarray(state, np.float32)).reshape(-1, self.state.shape[1])
        n = s.shape[0]
        idx = (self.ptr + torch.arange(n)) % self.size
        self.state[idx] = s
        self.action[idx] = torch.as_tensor(np.asarray(action, np.float32)).reshape(n, -1)
        self.next_state[idx] = torch.as_tensor(np.asarray(next_state, np.float32)).reshape(n, -1)
        self.reward[idx] = torch.as_tensor(np.asarray(reward, np.float32)).reshape(n, 1)
        self.not_done[idx] = 1.0 - torch.as_tensor(np.asarray(terminated, np.float32)).reshape(n, 1)
        self.ptr = (self.ptr + n) % self.size
        self.count = min(self.count + n, self.size)

    def sample(self, batch_size: int, generator: torch.Generator):
        idx = torch.randint(0, self.count, (batch_size,), generator=generator)
        return (self.state[idx], self.action[idx], self.next_state[idx],
                self.reward[idx], self.not_done[idx])


def _adam(params, lr: float) -> torch.optim.Adam:
    # fused Adam: one kernel for all parameters, ~2.5x faster than the default per-parameter loop on CPU.
    return torch.optim.Adam(params, lr=lr, fused=True)


class TD3:
    def __init__(self, state_dim: int, action_dim: int, max_action: float = 1.0,
                 cfg: TD3Config = TD3Config(), seed: int = 0):
        self.cfg, self.max_action = cfg, max_action
        self.generator = torch.Generator().manual_seed(seed)   # replay sampling and target noise
        with torch.random.fork_rng(devices=[]):                  # network initialisation from `seed`,
            torch.manual_seed(seed)                              # leaving the global generator untouched
            self.actor = Actor(state_dim, action_dim, cfg.hidden, max_action)
            self.critic = TwinCritic(state_dim, action_dim, cfg.hidden)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = _adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = _adam(self.critic.parameters(), cfg.critic_lr)
        for p in list(self.actor_target.parameters()) + list(self.critic_target.parameters()):
            p.requires_grad_(False)
        self.buffer = ReplayBuffer(state_dim, action_dim, cfg.buffer_size)
        self.total_it = 0

    @torch.no_grad()
    def select_action(self, state: np.ndarray) -> np.ndarray:
        """Deterministic policy mu(s) for one state (dim,) or a batch (N, dim)."""
        s = torch.as_tensor(np.asarray(state, np.float32))
        return self.actor(s.reshape(-1, s.shape[-1])).numpy().reshape(*s.shape[:-1], -1)

    def explore(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """mu(s) + Gaussian exploration noise, clipped to the action bounds."""
        a = self.select_action(state)
        a = a + rng.normal(0.0, self.cfg.expl_noise * self.max_action, size=a.shape)
        return np.clip(a, -self.max_action, self.max_action)

    def train(self) -> dict:
        """One TD3 iteration on a minibatch from the replay buffer; returns losses."""
        cfg = self.cfg
        self.total_it += 1
        state, action, next_state, reward, not_done = self.buffer.sample(cfg.batch_size, self.generator)

        with torch.no_grad():
            # Target policy smoothing: a' = clip(mu'(s') + clip(eps, -c, c), -max, max).
            noise = torch.randn(action.shape, generator=self.generator) * (cfg.policy_noise * self.max_action)
            noise = noise.clamp(-cfg.noise_clip * self.max_action, cfg.noise_clip * self.max_action)
            next_action = (self.actor_target(next_state) + noise).clamp(-self.max_action, self.max_action)
            # Clipped double-Q target: y = r + gamma (1 - terminated) min(Q1', Q2').
            target_q = self.critic_target(next_state, next_action).min(dim=0).values
            target_q = reward + not_done * cfg.discount * target_q

        # Critic step: both critics regress onto the same target.
        current_q = self.critic(state, action)                      # (2, B, 1)
        critic_loss = F.mse_loss(current_q, target_q.expand(2, -1, -1), reduction="none").mean(dim=(1, 2)).sum()
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        out = {"critic_loss": critic_loss.item()}

        # Delayed policy update: the actor and the targets move every policy_delay critic steps.
        if self.total_it % cfg.policy_delay == 0:
            for p in self.critic.parameters():        # the actor loss needs no critic gradients
                p.requires_grad_(False)
            actor_loss = -self.critic.q1(state, self.actor(state)).mean()
            self.actor_optimizer.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_optimizer.step()
            for p in self.critic.parameters():
                p.requires_grad_(True)
            # Soft target updates: theta' <- tau theta + (1 - tau) theta', one fused call per network.
            with torch.no_grad():
                torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), cfg.tau)
                torch._foreach_lerp_(list(self.actor_target.parameters()), list(self.actor.parameters()), cfg.tau)
            out["actor_loss"] = actor_loss.item()
        return out

    def state_dict(self) -> dict:
        """Networks, targets, optimisers, counters, config (a deep copy: it never aliases live state).

        The replay buffer is not included; unfinished runs restart from zero."""
        return copy.deepcopy({"config": asdict(self.cfg), "max_action": self.max_action, "total_it": self.total_it,
                "actor": self.actor.state_dict(), "actor_target": self.actor_target.state_dict(),
                "critic": self.critic.state_dict(), "critic_target": self.critic_target.state_dict(),
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(),
                "generator": self.generator.get_state()})

    def load_state_dict(self, d: dict) -> None:
        self.total_it = d["total_it"]
        for name in ("actor", "actor_target", "critic", "critic_target", "actor_optimizer", "critic_optimizer"):
            getattr(self, name).load_state_dict(d[name])
        self.generator.set_state(d["generator"])

    def save(self, path: str) -> None:
        torch.save(self.state_dict(), path)

    def load(self, path: str) -> None:
        self.load_state_dict(torch.load(path, weights_only=True))
