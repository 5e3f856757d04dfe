"""Soft actor-critic (Haarnoja et al. 2018) as B-Pref runs it: a tanh-Gaussian actor, twin
critics with a Polyak target copy, and a learned entropy temperature α.

Shapes: B batch, D obs_dim, A action_dim. Every reward the critic learns from is passed in, so
PEBBLE, RUNE and MRN decide what the reward is.
"""

from __future__ import annotations

import copy
import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn

from agent.core.config import BaselineConfig
from agent.core.ensemble import EnsembleLinear


def relu_mlp(in_features: int, hidden: int, out_features: int, layers: int) -> nn.Sequential:
    """Linear → ReLU, `layers` times, then a linear output; orthogonal weights, zero biases."""
    modules: list[nn.Module] = []
    size = in_features
    for _ in range(layers):
        modules += [nn.Linear(size, hidden), nn.ReLU()]
        size = hidden
    modules.append(nn.Linear(size, out_features))
    for module in modules:
        if isinstance(module, nn.Linear):
            nn.init.orthogonal_(module.weight)
            nn.init.zeros_(module.bias)
    return nn.Sequential(*modules)


class TanhGaussianActor(nn.Module):
    """π(a | s) = tanh(N(μ(s), σ(s)²)), log σ squashed into [log_std_min, log_std_max]."""

    def __init__(self, obs_dim: int, action_dim: int, config: BaselineConfig) -> None:
        super().__init__()
        self.trunk = relu_mlp(obs_dim, config.hidden_dim, 2 * action_dim, config.layers)
        self.log_std_bounds = (config.log_std_min, config.log_std_max)

    def forward(
        self, obs: torch.Tensor, deterministic: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, D) -> action (B, A) in (−1, 1), log π(a | s) (B,).

        log π = Σ_i [log N(u_i; μ_i, σ_i) − log(1 − tanh(u_i)²)], u the pre-tanh sample; the
        deterministic action is tanh(μ).
        """
        mean, log_std = self.trunk(obs).chunk(2, dim=-1)
        lo, hi = self.log_std_bounds
        log_std = lo + 0.5 * (hi - lo) * (torch.tanh(log_std) + 1.0)
        eps = torch.zeros_like(mean) if deterministic else torch.randn_like(mean)
        pre_tanh = mean + log_std.exp() * eps
        gaussian = (-0.5 * eps.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # log(1 − tanh(u)²) written stably: 2 (log 2 − u − softplus(−2u)).
        squash = (2 * (math.log(2.0) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)
        return torch.tanh(pre_tanh), gaussian - squash


class TwinCritic(nn.Module):
    """Q_1, Q_2 as one two-member ensemble: obs (B, D), action (B, A) -> (2, B)."""

    def __init__(self, obs_dim: int, action_dim: int, config: BaselineConfig) -> None:
        super().__init__()
        sizes = [obs_dim + action_dim] + [config.hidden_dim] * config.layers + [1]
        self.layers = nn.ModuleList(EnsembleLinear(2, a, b) for a, b in itertools.pairwise(sizes))
        with torch.no_grad():
            for layer in self.layers:
                for member in layer.weight:
                    nn.init.orthogonal_(member)
                layer.bias.zero_()

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, action], dim=-1)
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        return self.layers[-1](x).squeeze(-1)


class SAC:
    """The actor, the critics and α with their optimisers, and one SAC update step."""

    def __init__(self, obs_dim: int, action_dim: int, config: BaselineConfig) -> None:
        self.config = config
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.actor = TanhGaussianActor(obs_dim, action_dim, config)
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.log_alpha = torch.tensor(math.log(config.init_temperature), requires_grad=True)
        self.alpha_optim = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr)
        self.target_entropy = -float(action_dim)
        self.reset_critic()

    def reset_critic(self) -> None:
        """Fresh critics, target copy and critic optimiser (PEBBLE, after pre-training)."""
        self.critic = TwinCritic(self.obs_dim, self.action_dim, self.config)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=self.config.critic_lr)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return self.actor(obs, deterministic)[0]

    @torch.no_grad()
    def soft_value(self, next_obs: torch.Tensor) -> torch.Tensor:
        """V(s') = min_i Q̄_i(s', a') − α log π(a' | s'), a' ~ π(· | s'); (B, D) -> (B,)."""
        action, log_prob = self.actor(next_obs)
        return self.critic_target(next_obs, action).min(dim=0).values - self.alpha * log_prob

    def critic_loss(
        self, q: torch.Tensor, reward: torch.Tensor, next_value: torch.Tensor
    ) -> torch.Tensor:
        """Σ_i mean_B (Q_i(s, a) − [r + γ V(s')])²; q (2, B), reward and next_value (B,).

        Meta-World and the toy task only truncate (never terminate), so every step bootstraps.
        """
        target = reward + self.config.discount * next_value
        return (q - target).square().mean(dim=1).sum()

    def update(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        update_target: bool,
    ) -> dict[str, float]:
        """One critic step on `reward` (B,), one actor and α step, and the target update."""
        loss = self.critic_loss(self.critic(obs, action), reward, self.soft_value(next_obs))
        self.critic_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_optim.step()
        metrics = self.update_actor_and_alpha(obs)
        if update_target:
            self.update_target()
        return {"value_loss": loss.item(), **metrics}

    def update_actor_and_alpha(self, obs: torch.Tensor) -> dict[str, float]:
        """Actor: minimise mean[α log π(a|s) − min_i Q_i(s, a)], a ~ π reparameterised.
        α: minimise mean[α (−log π − target entropy)], so the entropy tracks −|A|."""
        action, log_prob = self.actor(obs)
        self.critic.requires_grad_(False)
        q = self.critic(obs, action).min(dim=0).values
        self.critic.requires_grad_(True)
        actor_loss = (self.alpha.detach() * log_prob - q).mean()
        self.actor_optim.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optim.step()
        alpha_loss = (self.alpha * (-log_prob.detach() - self.target_entropy)).mean()
        self.alpha_optim.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_optim.step()
        return {
            "pi_loss": actor_loss.item(),
            "pi_entropy": -log_prob.mean().item(),
            "alpha": self.alpha.item(),
        }

    @torch.no_grad()
    def update_target(self) -> None:
        for p, p_target in zip(
            self.critic.parameters(), self.critic_target.parameters(), strict=True
        ):
            p_target.lerp_(p, self.config.tau)

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "alpha_optim": self.alpha_optim.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.alpha_optim.load_state_dict(state["alpha_optim"])
