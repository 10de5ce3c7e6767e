"""The TD3 update written the plain way, as Fujimoto's `TD3.py` writes it: torch.nn
modules, torch.optim.Adam and autograd, every hyper-parameter read from td3.TD3Config.

Not on the reading path: td3.py is the update that trains.  This one is its
yardstick, in two places: `test_uavtrack.py` checks that td3.TD3.train (gradients
written out by hand, nets.py) computes the same iterations, and the benchmark
(experiments/benchmark.py) times the two against each other.  fp32 only.
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F

import td3


class Actor(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, hidden: int, max_action: float):
        super().__init__()
        self.l1 = nn.Linear(state_dim, hidden)
        self.l2 = nn.Linear(hidden, hidden)
        self.l3 = nn.Linear(hidden, action_dim)
        self.max_action = max_action

    def forward(self, state):
        a = F.relu(self.l1(state))
        a = F.relu(self.l2(a))
        return self.max_action * torch.tanh(self.l3(a))


class Critic(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, hidden: int):
        super().__init__()
        self.l1 = nn.Linear(state_dim + action_dim, hidden)     # Q1
        self.l2 = nn.Linear(hidden, hidden)
        self.l3 = nn.Linear(hidden, 1)
        self.l4 = nn.Linear(state_dim + action_dim, hidden)     # Q2
        self.l5 = nn.Linear(hidden, hidden)
        self.l6 = nn.Linear(hidden, 1)

    def forward(self, state, action):
        sa = torch.cat([state, action], 1)
        return self.Q1(state, action), self.l6(F.relu(self.l5(F.relu(self.l4(sa)))))

    def Q1(self, state, action):
        sa = torch.cat([state, action], 1)
        return self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))


class ReferenceTD3:
    """A copy of a td3.TD3 agent in this form: its weights, its replay buffer (shared, not copied)
    and a copy of its random generator, so that both draw the same minibatches and noise."""

    def __init__(self, agent: td3.TD3):
        cfg, sd, ad, m = agent.cfg, agent.state_dim, agent.buffer.action_dim, agent.max_action
        cd = agent.critic_dim                        # the critics' state: the actor's, and what only they see
        if cfg.bf16_hidden:
            raise ValueError("the reference update is fp32 only: TD3Config(bf16_hidden=True) has no reference")
        self.cfg, self.max_action, self.buffer, self.total_it = cfg, m, agent.buffer, agent.total_it
        self.generator = torch.Generator()
        self.generator.set_state(agent.generator.get_state())
        with torch.random.fork_rng():                # nn.Linear's own initialisation is overwritten below
            self.actor, self.critic = Actor(sd, ad, cfg.hidden, m), Critic(cd, ad, cfg.hidden)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        for mine, theirs in ((self.actor, agent.actor), (self.actor_target, agent.actor_target),
                             (self.critic, agent.critic), (self.critic_target, agent.critic_target)):
            load_stacked(mine, theirs)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)

    def train(self) -> dict:
        cfg, m = self.cfg, self.max_action
        self.total_it += 1
        batch = self.buffer.sample(cfg.batch_size, self.generator)
        state, action, next_state, reward, not_done = (batch.state, batch.action, batch.next_state,
                                                       batch.reward, batch.not_done)
        critic_state, next_critic_state = batch.critic_state, batch.next_critic_state

        with torch.no_grad():
            # Target policy smoothing: clipped noise on the target actor's action.
            noise = (torch.randn(action.shape, generator=self.generator) * (cfg.policy_noise * m)
                     ).clamp(-cfg.noise_clip * m, cfg.noise_clip * m)
            next_action = (self.actor_target(next_state) + noise).clamp(-m, m)
            # Clipped double-Q target.
            target_Q1, target_Q2 = self.critic_target(next_critic_state, next_action)
            target_Q = reward + not_done * cfg.discount * torch.min(target_Q1, target_Q2)

        # Critic step.
        current_Q1, current_Q2 = self.critic(critic_state, action)
        critic_loss = F.mse_loss(current_Q1, target_Q) + F.mse_loss(current_Q2, target_Q)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        out = {"critic_loss": critic_loss.item()}

        # Delayed policy update.
        if self.total_it % cfg.policy_delay == 0:
            actor_loss = -self.critic.Q1(critic_state, self.actor(state)).mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            # Soft target updates.
            for net, target in ((self.critic, self.critic_target), (self.actor, self.actor_target)):
                for param, target_param in zip(net.parameters(), target.parameters()):
                    target_param.data.copy_(cfg.tau * param.data + (1 - cfg.tau) * target_param.data)
            out["actor_loss"] = actor_loss.item()
        return out


def load_stacked(module: nn.Module, net) -> None:
    """Copy a nets.StackedMLP's weights into `module`'s nn.Linear layers, network by network:
    StackedMLP keeps W (G, in, out) and b (G, 1, out) for x W + b, nn.Linear W^T (out, in) and b (out,)."""
    linears = [layer for layer in module.modules() if isinstance(layer, nn.Linear)]
    per_net = len(net.weights)
    with torch.no_grad():
        for k, layer in enumerate(linears):
            g, l = divmod(k, per_net)
            layer.weight.copy_(net.weights[l][g].T)
            layer.bias.copy_(net.biases[l][g, 0])
