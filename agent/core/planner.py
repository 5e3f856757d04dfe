"""Optimistic MPPI over the learned latent model (TD-MPC2's planner with UBP2's score).

    J(τ) = Σ_{t<H} γ^t [ r̄(z_t, a_t) + β_r u_r,t + β_d u_d,t ] + γ^H [ V̄(z_H) + β_v u_v ]

Imagined latents follow the mean of the dynamics members; u_d is their spread at each step.
u_r,t is the Jensen–Rényi divergence of the members' preference for the candidate's discounted
return up to step t over the population-mean candidate (agent/core/uncertainty.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from agent.core.bonus import Betas, PlanStatistics
from agent.core.config import PlannerConfig
from agent.core.uncertainty import dynamics_disagreement, reward_uncertainty, value_disagreement
from agent.core.world_model import WorldModel


@dataclass(frozen=True)
class TrajectoryScores:
    """Per candidate (N,): the score J and its parts."""

    total: torch.Tensor
    predicted_return: torch.Tensor
    bonus_r: torch.Tensor
    bonus_d: torch.Tensor
    bonus_v: torch.Tensor


@dataclass(frozen=True)
class PlanNoise:
    """Every random draw of one planning step, made before it so the refinement is a pure
    function (compiled whole, and equal to its eager form for the same draws)."""

    samples: torch.Tensor
    """(iterations, H, samples, A): standard normal draws for the MPPI samples."""
    policy: torch.Tensor
    """(H, policy_trajectories, A): the policy prior's draws along its trajectories."""
    terminal: torch.Tensor
    """(iterations, N, A): the policy's draws for the terminal action of every candidate."""

    @classmethod
    def draw(cls, config: PlannerConfig, action_dim: int) -> PlanNoise:
        c = config
        n = c.samples + c.policy_trajectories
        return cls(
            torch.randn(c.iterations, c.horizon, c.samples, action_dim),
            torch.randn(c.horizon, c.policy_trajectories, action_dim),
            torch.randn(c.iterations, n, action_dim),
        )


@dataclass(frozen=True)
class Refined:
    """The outcome of one planning step's MPPI iterations."""

    mean: torch.Tensor
    """(H, A): the refined action-sequence mean (the next step's warm start)."""
    std: torch.Tensor
    """(H, A): its std, within [min_std, max_std]."""
    elite_actions: torch.Tensor
    """(H, elites, A): the last iteration's elites."""
    weights: torch.Tensor
    """(elites,): their softmax weights."""
    scores: TrajectoryScores
    """The last iteration's scores of every candidate."""


class OptimisticMPPI:
    """Plans with `model`, which may be a bf16 copy of the learned model (see UBP2Agent).

    One planning step is `refine`, a pure function of the start latent, the warm start and the
    step's random draws (`PlanNoise`); with `compile` it runs as one compiled graph, which
    removes the eager work and the graph entry between MPPI iterations (docs/benchmarks.md).
    """

    def __init__(
        self, model: WorldModel, config: PlannerConfig, discount: float, compile: bool = False
    ) -> None:
        self.model = model
        self.config = config
        self.discount = discount
        self.dtype = next(model.parameters()).dtype
        self._previous_mean: torch.Tensor | None = None
        # Fixed shapes and β passed as a tensor, so the compiled graph is built once.
        self._refine = torch.compile(self.refine, dynamic=False) if compile else self.refine

    def reset(self) -> None:
        """Forget the warm start (call at the start of an episode)."""
        self._previous_mean = None

    def score(
        self,
        z: torch.Tensor,
        actions: torch.Tensor,
        betas: torch.Tensor,
        terminal_noise: torch.Tensor | None = None,
    ) -> TrajectoryScores:
        """Score candidates: z (N, L), actions (H, N, A), betas (3,) holding β_r, β_d, β_v;
        `terminal_noise` (N, A) is the policy's draw for the terminal action (None: drawn here).
        """
        model, gamma = self.model, self.discount
        horizon, n, _ = actions.shape
        assert z.shape[0] == n, (z.shape, actions.shape)
        predicted = torch.zeros(n)
        bonus_r = torch.zeros(n)
        bonus_d = torch.zeros(n)
        member_returns = None
        discount = 1.0
        for t in range(horizon):
            rewards = model.reward(z, actions[t]).float()  # (K_r, N)
            member_returns = discount * rewards + (
                0.0 if member_returns is None else member_returns
            )
            next_latents = model.next(z, actions[t])  # (K_d, N, L)
            predicted += discount * rewards.mean(0)
            bonus_r += discount * reward_uncertainty(member_returns)
            if next_latents.shape[0] > 1:
                bonus_d += discount * dynamics_disagreement(next_latents.float())
            z = next_latents.mean(0)
            discount *= gamma
        values = model.Q(z, model.pi(z, eps=terminal_noise)[0]).float()  # (K_q, N)
        predicted += discount * values.mean(0)
        bonus_v = discount * value_disagreement(values)
        total = predicted + betas[0] * bonus_r + betas[1] * bonus_d + betas[2] * bonus_v
        return TrajectoryScores(total, predicted, bonus_r, bonus_d, bonus_v)

    def refine(
        self, z0: torch.Tensor, mean: torch.Tensor, noise: PlanNoise, betas: torch.Tensor
    ) -> Refined:
        """The MPPI iterations of one step from latent z0 (1, L) and warm-start mean (H, A)."""
        c, model, dtype = self.config, self.model, self.dtype
        horizon, action_dim = c.horizon, model.action_dim
        n_pi, n = c.policy_trajectories, c.samples + c.policy_trajectories
        policy_actions = []
        z = z0.expand(n_pi, -1)
        for t in range(horizon if n_pi > 0 else 0):
            policy_actions.append(model.pi(z, eps=noise.policy[t].to(dtype))[0].float())
            if t < horizon - 1:
                z = model.next(z, policy_actions[t].to(dtype)).mean(0)
        policy_block = torch.stack(policy_actions) if n_pi else None  # (H, n_pi, A)
        std = torch.full((horizon, action_dim), c.max_std)
        z_all = z0.expand(n, -1).contiguous()
        for i in range(c.iterations):
            sampled = (mean[:, None] + std[:, None] * noise.samples[i]).clamp(-1.0, 1.0)
            actions = sampled if policy_block is None else torch.cat([policy_block, sampled], 1)
            scores = self.score(z_all, actions.to(dtype), betas, noise.terminal[i].to(dtype))
            elite_values, elite_idx = torch.topk(scores.total.float(), c.elites)
            elite_actions = actions[:, elite_idx]
            weights = torch.exp(c.temperature * (elite_values - elite_values.max()))
            weights = weights / weights.sum()
            mean = (weights[None, :, None] * elite_actions).sum(1)
            spread = (weights[None, :, None] * (elite_actions - mean[:, None]).square()).sum(1)
            std = spread.sqrt().clamp(c.min_std, c.max_std)
        return Refined(mean, std, elite_actions, weights, scores)

    @torch.no_grad()
    def plan(
        self, obs: np.ndarray, betas: Betas, explore: bool = True
    ) -> tuple[np.ndarray, PlanStatistics]:
        """One MPC step: refine the action-sequence distribution, return its first action."""
        c, model, dtype = self.config, self.model, self.dtype
        beta_tensor = torch.tensor([betas.r, betas.d, betas.v])
        z0 = model.encode(torch.as_tensor(obs, dtype=dtype)[None])
        mean = torch.zeros(c.horizon, model.action_dim)
        if self._previous_mean is not None:
            mean[:-1] = self._previous_mean[1:]
        noise = PlanNoise.draw(c, model.action_dim)
        refined = self._refine(z0, mean, noise, beta_tensor)
        choice = torch.multinomial(refined.weights, 1).item()
        action = refined.elite_actions[0, choice]
        if explore:
            action = (action + refined.std[0] * torch.randn(model.action_dim)).clamp(-1.0, 1.0)
        policy_std = model.pi(z0)[2].float().mean().item()
        self._previous_mean = refined.mean
        scores = refined.scores
        stats = PlanStatistics(
            return_spread=scores.predicted_return.float().std().item(),
            bonus_r=scores.bonus_r.mean().item(),
            bonus_d=scores.bonus_d.mean().item(),
            bonus_v=scores.bonus_v.mean().item(),
            policy_std=policy_std,
        )
        return action.numpy().astype(np.float64), stats
