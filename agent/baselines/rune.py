"""RUNE (Liang et al. 2022): PEBBLE plus an exploration bonus from reward uncertainty.

SAC learns from r̄(s, a) + β_t · std_k r̂_k(s, a), with β_t = β_0 (1 − ρ)^t and t the
environment step. β_t is logged in the `beta_r` column of metrics.csv.
"""

from __future__ import annotations

import torch

from agent.baselines.pebble import Batch, PEBBLEAgent
from agent.core.bonus import Betas


def rune_beta(beta0: float, decay: float, env_step: int) -> float:
    """β_t = β_0 (1 − ρ)^t."""
    return beta0 * (1.0 - decay) ** env_step


class RUNEAgent(PEBBLEAgent):
    @property
    def beta(self) -> float:
        c = self.config.baseline
        return rune_beta(c.rune_beta0, c.rune_decay, self.env_step)

    def _learned_reward(self, batch: Batch) -> torch.Tensor:
        return super()._learned_reward(batch) + self.beta * torch.as_tensor(
            self.reward_spread[batch.idx]
        )

    @property
    def betas(self) -> Betas:
        return Betas(self.beta, 0.0, 0.0)
