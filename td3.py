"""TD3: Twin Delayed Deep Deterministic policy gradient (Fujimoto et al., 2018).

Depends on nothing of uavtrack's but nets.py: any continuous-control environment with Gymnasium's `reset`/`step`
can be trained with it (see README).  `TD3.train` reads in the algorithm's order: target policy smoothing ->
clipped double-Q target -> critic step -> delayed actor step -> soft target updates.  Endings follow Gymnasium: a
transition stores `terminated` (no bootstrap), never `truncated` (a time limit: bootstrap from the next state).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, asdict
from typing import NamedTuple

import numpy as np
import torch

from nets import Adam, StackedMLP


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
    bf16_hidden: bool = False    # opt-in: hidden-layer matmuls in bfloat16 (AMX), faster updates; docs/performance.md


class Actor(StackedMLP):
    """mu(s) = max_action * tanh(MLP(s)): state_dim -> hidden -> hidden -> action_dim."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int, max_action: float, generator, bf16=False):
        super().__init__([state_dim, hidden, hidden, action_dim], 1, generator, bf16)
        self.max_action = max_action
        self._mlp_out = self._action = None          # the last call's MLP output and action, for backward

    def __call__(self, state: torch.Tensor) -> torch.Tensor:
        """Actions (B, action_dim) for states (B, state_dim)."""
        self._mlp_out = self.forward(state)
        self._action = self.max_action * torch.tanh(self._mlp_out[0])
        return self._action

    def backward_from_action(self, action: torch.Tensor, grad_action: torch.Tensor) -> None:
        """Parameter gradients from d loss / d action of the call that returned `action`
        (d tanh(z)/dz = 1 - tanh^2); raises if the actor ran again since."""
        if action is not self._action:
            raise RuntimeError("Actor.backward_from_action: `action` is not what the actor's last call "
                               "returned; the actor ran again in between (call backward before the next call)")
        a, m = self._action, self.max_action
        self.backward(self._mlp_out, (grad_action * (m - a * a / m))[None])


class TwinCritic(StackedMLP):
    """Q1 and Q2 on [s, a]: two independent (state+action) -> hidden -> hidden -> 1 networks,
    stacked so that each layer is one batched matmul for the pair (no faster than two separate
    matmuls; kept because the pair is then one line per layer)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int, generator, bf16=False):
        super().__init__([state_dim + action_dim, hidden, hidden, 1], 2, generator, bf16)

    def __call__(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(Q1, Q2) stacked: shape (2, B, 1)."""
        return self.forward(torch.cat([state, action], dim=1))

    def q1(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.forward(torch.cat([state, action], dim=1), nets=1)[0]


class Minibatch(NamedTuple):
    state: torch.Tensor          # (B, state_dim): the actor's input
    action: torch.Tensor         # (B, action_dim)
    next_state: torch.Tensor     # (B, state_dim)
    reward: torch.Tensor         # (B, 1)
    not_done: torch.Tensor       # (B, 1): 1 - terminated
    state_action: torch.Tensor   # (B, state_dim + extra_dim + action_dim): [state | extra | action], the critics' input
    critic_state: torch.Tensor   # (B, state_dim + extra_dim): [state | extra], what the critics see of s
    next_critic_state: torch.Tensor   # (B, state_dim + extra_dim): [next_state | next_extra]


class ReplayBuffer:
    """Ring buffer of transitions, one preallocated row per transition:
    [state | extra | action | reward | not_done | next_state | next_extra], `extra` what only the critic
    sees (none by default).  A minibatch is one gather whose columns are the fields (one index op)."""

    def __init__(self, state_dim: int, action_dim: int, size: int, extra_dim: int = 0):
        self.size, self.ptr, self.count = size, 0, 0
        self.state_dim, self.action_dim, self.extra_dim = state_dim, action_dim, extra_dim
        self.rows = torch.zeros(size, 2 * (state_dim + extra_dim) + action_dim + 2)
        sd, ad, cd = state_dim, action_dim, state_dim + extra_dim
        self.columns = {"state": slice(0, sd), "action": slice(cd, cd + ad), "reward": slice(cd + ad, cd + ad + 1),
                        "not_done": slice(cd + ad + 1, cd + ad + 2), "next_state": slice(cd + ad + 2, cd + ad + 2 + sd),
                        "state_action": slice(0, cd + ad), "critic_state": slice(0, cd),
                        "next_critic_state": slice(cd + ad + 2, None)}      # a row's fields, as column slices

    def add(self, state, action, next_state, reward, terminated, extra=(), next_extra=()) -> None:
        """Add a batch of transitions (leading axis) or a single one; `extra` and `next_extra` the
        critic's own inputs at s and s' (extra_dim values each), if it has any."""
        s = np.asarray(state, np.float32).reshape(-1, self.state_dim)
        n = s.shape[0]
        e = [np.asarray(x, np.float32).reshape(n, self.extra_dim) for x in (extra, next_extra)]
        rows = np.concatenate([s, e[0], np.asarray(action, np.float32).reshape(n, self.action_dim),
                               np.asarray(reward, np.float32).reshape(n, 1),
                               1.0 - np.asarray(terminated, np.float32).reshape(n, 1),
                               np.asarray(next_state, np.float32).reshape(n, self.state_dim), e[1]], axis=1)
        idx = (self.ptr + np.arange(n)) % self.size
        if n == 1 or idx[-1] == idx[0] + n - 1:                    # contiguous: a slice copy
            self.rows[idx[0]:idx[0] + n] = torch.from_numpy(rows)
        else:
            self.rows[torch.from_numpy(idx)] = torch.from_numpy(rows)
        self.ptr = (self.ptr + n) % self.size
        self.count = min(self.count + n, self.size)

    def rewards(self) -> np.ndarray:
        """The stored rewards, in insertion order while the buffer has not wrapped, (count,)."""
        return self.rows[:self.count, self.columns["reward"]].numpy()[:, 0].copy()

    def set_rewards(self, reward: np.ndarray) -> None:
        """Relabel: replace the rewards of the stored transitions (rows 0..count-1), e.g. when
        a curriculum changes the reward function; states, actions and endings stay."""
        reward = np.asarray(reward, np.float32).reshape(-1)
        if reward.shape[0] != self.count:
            raise ValueError(f"{reward.shape[0]} rewards for {self.count} stored transitions")
        self.rows[:self.count, self.columns["reward"]] = torch.from_numpy(reward)[:, None]

    def sample(self, batch_size: int, generator: torch.Generator) -> Minibatch:
        """A uniform minibatch (with replacement) of the stored transitions."""
        batch = self.rows[torch.randint(0, self.count, (batch_size,), generator=generator)]
        return Minibatch(*(batch[:, self.columns[field]] for field in Minibatch._fields))


class TD3:
    """With `critic_extra_dim` > 0 an asymmetric actor-critic: the critics also see the transitions' `extra`."""

    def __init__(self, state_dim: int, action_dim: int, max_action: float = 1.0,
                 cfg: TD3Config = TD3Config(), seed: int = 0, critic_extra_dim: int = 0):
        self.cfg, self.max_action, self.state_dim = cfg, max_action, state_dim
        self.critic_dim = state_dim + critic_extra_dim          # the critics' state: the actor's, then the extra
        self.generator = torch.Generator().manual_seed(seed)   # replay sampling and target noise
        init = torch.Generator().manual_seed(seed)             # network initialisation
        self.actor = Actor(state_dim, action_dim, cfg.hidden, max_action, init, cfg.bf16_hidden)
        self.critic = TwinCritic(self.critic_dim, action_dim, cfg.hidden, init, cfg.bf16_hidden)
        self.actor_target, self.critic_target = self.actor.copy(), self.critic.copy()
        self.actor_optimizer = Adam(self.actor.flat, self.actor.grad, cfg.actor_lr)
        self.critic_optimizer = Adam(self.critic.flat, self.critic.grad, cfg.critic_lr)
        self.buffer = ReplayBuffer(state_dim, action_dim, cfg.buffer_size, critic_extra_dim)
        self.total_it = 0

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
        """One TD3 iteration on a minibatch from the replay buffer; returns losses.

        Gradients are written out (nets.py): for L = sum_k mean_B (Q_k - y)^2, dL/dQ_k = 2 (Q_k - y) / B; for the
        actor, L = -mean_B Q1(s, mu(s)), dL/dQ1 = -1 / B, back through Q1 to the action and on through mu."""
        cfg, m = self.cfg, self.max_action
        self.total_it += 1
        state, action, next_state, reward, not_done, state_action, critic_state, next_critic_state = \
            self.buffer.sample(cfg.batch_size, self.generator)
        B = state.shape[0]

        # Target policy smoothing: a' = clip(mu'(s') + clip(eps, -c, c), -max, max).
        noise = torch.randn(action.shape, generator=self.generator) * (cfg.policy_noise * m)
        noise = noise.clamp_(-cfg.noise_clip * m, cfg.noise_clip * m)
        next_action = (self.actor_target(next_state) + noise).clamp_(-m, m)
        # Clipped double-Q target: y = r + gamma (1 - terminated) min(Q1', Q2').
        target_q = self.critic_target(next_critic_state, next_action).amin(dim=0)
        target_q = torch.addcmul(reward, not_done, target_q, value=cfg.discount)

        # Critic step: both critics regress onto the same target.
        q = self.critic.forward(state_action)                                    # (2, B, 1)
        td_error = q - target_q
        critic_loss = td_error.square().sum() / B
        self.critic.backward(q, td_error.mul_(2.0 / B))
        self.critic_optimizer.step()
        out = {"critic_loss": critic_loss.item()}

        # Delayed policy update: the actor and the targets move every policy_delay critic steps.
        if self.total_it % cfg.policy_delay == 0:
            pi = self.actor(state)
            q1 = self.critic.q1(critic_state, pi)
            grad_x = self.critic.backward(q1, torch.full_like(q1, -1.0 / B)[None], param_grads=False,
                                          input_grad=True)                         # d(-mean Q1)/d[s, extra, a]
            self.actor.backward_from_action(pi, grad_x[0, :, self.critic_dim:])
            self.actor_optimizer.step()
            # Soft target updates: theta' <- tau theta + (1 - tau) theta', one vector op per network.
            self.critic_target.flat.lerp_(self.critic.flat, cfg.tau)
            self.actor_target.flat.lerp_(self.actor.flat, cfg.tau)
            out["actor_loss"] = -q1.mean().item()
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
