"""Online tuning of the bonus coefficients β_r, β_d, β_v (formula in docs/algorithm.md).

    β_x = clip(ρ_x · c_π · Ŝ / Û_x, 0, β_max)

- Ŝ: running mean of the spread (std over the planner's candidates) of the predicted return
  Σ γ^t r̄ + γ^H V̄: how strongly the learned reward already separates the candidates.
- Û_x: running peak of the mean bonus term B_x over candidates (B_r = Σ γ^t u_r,
  B_d = Σ γ^t u_d, B_v = γ^H u_v), decaying slowly. So β_x · B_x ≈ ρ_x · c_π · Ŝ · B_x / Û_x:
  the bonus can reorder candidates about as much as the reward does (times ρ_x) when the model
  is as uncertain as it has ever been, and fades as B_x falls below that peak.
- c_π ∈ [0, 1]: running mean of the policy prior's action std (capped at 1): optimism fades as
  the policy becomes sure of what to do.
- b ∈ [0, 1] (when `anneal_with_budget`): the fraction of the preference budget not yet
  asked, set by the trainer through `set_budget_left`; β_x is multiplied by it.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.core.config import BonusConfig

TERMS = ("r", "d", "v")


@dataclass(frozen=True)
class Betas:
    r: float
    d: float
    v: float


NO_BONUS = Betas(0.0, 0.0, 0.0)


@dataclass(frozen=True)
class PlanStatistics:
    """What one planning step reports to the tuner (means over the final candidates)."""

    return_spread: float
    bonus_r: float
    bonus_d: float
    bonus_v: float
    policy_std: float


class BonusTuner:
    def __init__(self, config: BonusConfig) -> None:
        self.config = config
        self.spread = 0.0
        self.peak = {x: 0.0 for x in TERMS}
        self.policy_uncertainty = 1.0
        self.budget_left = 1.0
        self.updates = 0

    def _enabled(self, term: str) -> bool:
        c = self.config
        return {"r": c.use_reward_bonus, "d": c.use_dynamics_bonus, "v": c.use_value_bonus}[term]

    def betas(self) -> Betas:
        c = self.config
        if c.mode == "fixed":
            values = {"r": c.beta_r, "d": c.beta_d, "v": c.beta_v}
        else:
            strength = {"r": c.strength_r, "d": c.strength_d, "v": c.strength_v}
            anneal = self.budget_left if c.anneal_with_budget else 1.0
            values = {}
            for x in TERMS:
                peak = self.peak[x]
                raw = (
                    strength[x] * anneal * self.policy_uncertainty * self.spread / peak
                    if peak > 1e-8
                    else 0.0
                )
                values[x] = min(max(raw, 0.0), c.beta_max)
        return Betas(**{x: values[x] if self._enabled(x) else 0.0 for x in TERMS})

    def set_budget_left(self, fraction: float) -> None:
        """Fraction of the preference budget not yet asked (1 at the start, 0 when spent)."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"budget fraction must be in [0, 1], got {fraction}")
        self.budget_left = fraction

    def observe(self, stats: PlanStatistics) -> None:
        c = self.config
        rate = 1.0 if self.updates == 0 else c.ema
        self.spread += rate * (stats.return_spread - self.spread)
        self.policy_uncertainty += rate * (min(stats.policy_std, 1.0) - self.policy_uncertainty)
        for x, value in zip(TERMS, (stats.bonus_r, stats.bonus_d, stats.bonus_v), strict=True):
            self.peak[x] = max(self.peak[x] * c.peak_decay, value)
        self.updates += 1

    def state_dict(self) -> dict:
        return {
            "spread": self.spread,
            "peak": dict(self.peak),
            "policy_uncertainty": self.policy_uncertainty,
            "budget_left": self.budget_left,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.spread = state["spread"]
        self.peak = dict(state["peak"])
        self.policy_uncertainty = state["policy_uncertainty"]
        self.budget_left = state.get("budget_left", 1.0)  # absent in checkpoints before it
        self.updates = state["updates"]
