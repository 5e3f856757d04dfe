"""MRN, Meta-Reward-Net (Liu et al. 2022): PEBBLE whose reward model also learns, every
`meta_every_env_steps` while the budget lasts, from how well a critic trained on it explains
the labels (a bi-level update):

    θ'(φ) = θ − η ∇_θ L_Q(θ; r̂_φ)                                   (pseudo-update, η = critic lr)
    L_outer(φ) = w · Σ_i BT(Q'_i(s⁰_0, a⁰_0), Q'_i(s¹_0, a¹_0); y)  (i = 1, 2 the twin critics)

L_Q is the SAC critic loss on the batch with the reward r̄_φ(s, a) (the ensemble mean), and a
segment's score is the pseudo-updated critic's value of its first state and action, on the
most recent `queries_per_round` labelled pairs. φ takes one reward-optimiser step on
∇_φ L_outer; then the real critic, actor and α update on the new reward, and the buffer is
relabelled.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.func import functional_call

from agent.baselines.pebble import Batch, PEBBLEAgent
from agent.baselines.sac import SAC
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig
from agent.core.reward_learning import bradley_terry_loss


def meta_outer_loss(
    sac: SAC,
    batch: Batch,
    reward: torch.Tensor,
    next_value: torch.Tensor,
    first: tuple[torch.Tensor, torch.Tensor],
    second: tuple[torch.Tensor, torch.Tensor],
    targets: torch.Tensor,
    lr: float,
) -> torch.Tensor:
    """L_outer of the module docstring (without w), differentiable in `reward` (B,).

    `first` and `second` are the (state, action) each segment starts with, (M, D) and (M, A);
    `targets` (M,) the labels P(σ¹ ≻ σ⁰). The pseudo-update is one plain gradient step, kept
    in the graph (create_graph), through `torch.func.functional_call`; the critic's own
    parameters do not change.
    """
    params = dict(sac.critic.named_parameters())
    q = functional_call(sac.critic, params, (batch.obs, batch.action))
    inner = sac.critic_loss(q, reward, next_value)
    grads = torch.autograd.grad(inner, list(params.values()), create_graph=True)
    updated = {name: p - lr * g for (name, p), g in zip(params.items(), grads, strict=True)}
    q0 = functional_call(sac.critic, updated, first)  # (2, M)
    q1 = functional_call(sac.critic, updated, second)
    return bradley_terry_loss(q0, q1, targets)


class MRNAgent(PEBBLEAgent):
    def __init__(self, obs_dim: int, action_dim: int, config: AgentConfig) -> None:
        super().__init__(obs_dim, action_dim, config)
        self.next_meta_env_step = 0
        """Environment step of the next bi-level update (the next multiple of the interval
        after pre-training ends, as MRN's `step % num_meta_steps == 0`)."""

    def _schedule_meta(self) -> None:
        every = self.config.baseline.meta_every_env_steps
        self.next_meta_env_step = (self.env_step // every + 1) * every

    def _end_pretraining(self, buffer: ReplayBuffer) -> None:
        super()._end_pretraining(buffer)
        self._schedule_meta()

    def _reward_update(self, buffer: ReplayBuffer) -> dict[str, float]:
        budget_left = self.queries_asked < self.config.query.budget
        if not (budget_left and self.env_step >= self.next_meta_env_step):
            return super()._reward_update(buffer)
        self._schedule_meta()
        return self.meta_update(buffer)

    def _recent_pairs(self, buffer: ReplayBuffer) -> tuple[tuple, tuple, torch.Tensor]:
        """First (state, action) of both segments of the last `queries_per_round` labels."""
        first, second, targets, _ = self.labels.arrays()
        recent = slice(-self.config.query.queries_per_round, None)

        def start(starts: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
            return torch.as_tensor(buffer.obs[starts]), torch.as_tensor(buffer.actions[starts])

        return start(first[recent]), start(second[recent]), torch.as_tensor(targets[recent])

    def meta_update(self, buffer: ReplayBuffer) -> dict[str, float]:
        """The bi-level step (module docstring), then the regular SAC step on the new reward
        and a relabelling of the buffer."""
        c = self.config.baseline
        batch = self._sample(buffer)
        next_value = self.sac.soft_value(batch.next_obs)
        reward = self.reward_model(batch.obs, batch.action).mean(dim=0)
        first, second, targets = self._recent_pairs(buffer)
        outer = c.meta_outer_weight * meta_outer_loss(
            self.sac, batch, reward, next_value, first, second, targets, c.critic_lr
        )
        params = list(self.reward_model.parameters())
        for p, g in zip(params, torch.autograd.grad(outer, params), strict=True):
            p.grad = g
        self.reward_optim.step()
        self.reward_optim.zero_grad(set_to_none=True)
        new_reward = self.reward_model.mean_and_std(batch.obs, batch.action)[0]
        q = self.sac.critic(batch.obs, batch.action)
        loss = self.sac.critic_loss(q, new_reward, next_value)
        self.sac.critic_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.sac.critic_optim.step()
        metrics = self.sac.update_actor_and_alpha(batch.obs)
        if self.updates % c.target_every == 0:
            self.sac.update_target()
        self.updates += 1
        self.relabel(buffer)
        return {"value_loss": loss.item(), "meta_loss": outer.item(), **metrics}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "next_meta_env_step": self.next_meta_env_step}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.next_meta_env_step = state["next_meta_env_step"]
