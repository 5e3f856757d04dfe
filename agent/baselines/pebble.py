"""PEBBLE (Lee, Smith and Abbeel 2021) behind the trainer's agent interface (`UBP2Agent`'s).

- Acting: sample from the SAC actor (evaluation: its mean action tanh(μ)).
- Until the reward model has learned from labels, SAC learns from the k-NN state-entropy
  reward, divided by its running std (unsupervised pre-training).
- At the first reward fit: relabel the buffer, reset the critics, and run `reset_updates` SAC
  updates; from then on SAC learns from the ensemble-mean reward r̄(s, a).
- Every reward fit relabels the whole buffer; transitions added later are labelled by the
  current ensemble before they are used (B-Pref labels them when stored).
- Queries: uniform for the first round, then disagreement (std over members of P(σ¹ ≻ σ⁰))
  over `candidates_per_query` × k candidate pairs from the whole buffer.

Knows nothing about HTTP, files or the command line.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from agent.baselines.entropy import RunningMeanStd
from agent.baselines.sac import SAC
from agent.core import queries
from agent.core.bonus import NO_BONUS, Betas
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig
from agent.core.raw_reward import RewardEnsemble, fit_reward_ensemble
from agent.core.reward_learning import LabelledPairs
from agent.core.uncertainty import knn_state_entropy
from agent.preferences import QueryPair

RELABEL_CHUNK = 4096
"""Transitions per forward pass when relabelling the buffer."""


class Batch(NamedTuple):
    """Transitions of the buffer at indices `idx` (B,): obs (B, D), action (B, A), next obs."""

    idx: np.ndarray
    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor

    @staticmethod
    def of(buffer: ReplayBuffer, idx: np.ndarray) -> Batch:
        return Batch(
            idx,
            torch.as_tensor(buffer.obs[idx]),
            torch.as_tensor(buffer.actions[idx]),
            torch.as_tensor(buffer.next_obs[idx]),
        )


class PEBBLEAgent:
    def __init__(self, obs_dim: int, action_dim: int, config: AgentConfig) -> None:
        self.config = config
        c = config.baseline
        seed = config.run.seed
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.sac = SAC(obs_dim, action_dim, c)
        self.reward_model = RewardEnsemble(
            c.reward_members, obs_dim, action_dim, c.reward_hidden_dim, c.reward_layers
        )
        self.reward_optim = torch.optim.Adam(self.reward_model.parameters(), lr=c.reward_lr)
        self.labels = LabelledPairs(c.reward_members, seed + 1)
        self.entropy_scale = RunningMeanStd()
        self.reward_learned = False
        """False during unsupervised pre-training (before the first fit to labels)."""
        self.env_step = 0
        self.updates = 0
        self.queries_asked = 0
        self.last_fit: dict[str, float] = {}
        self.rewards = np.zeros(0, np.float32)
        """Ensemble-mean r̂ of buffer transitions [0, labelled), by buffer index."""
        self.reward_spread = np.zeros(0, np.float32)
        """Std over members of r̂ of the same transitions (RUNE's bonus)."""
        self.labelled = 0

    # --- acting -------------------------------------------------------------------------
    def plan(self, obs: np.ndarray) -> np.ndarray:
        """Acting while preferences are collected: a sample from the actor."""
        return self.policy_action(obs, explore=True)

    def policy_action(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        action = self.sac.act(torch.as_tensor(obs, dtype=torch.float32)[None], not explore)
        return action[0].numpy().astype(np.float64)

    def set_budget_left(self, fraction: float) -> None:
        """The baselines' exploration does not depend on the budget left (RUNE decays by step)."""

    def eval_action(self, obs: np.ndarray, planning: bool) -> np.ndarray:
        """Evaluation: the actor's mean action, whatever the phase."""
        return self.policy_action(obs, explore=False)

    def start_episode(self) -> None:
        pass

    @property
    def betas(self) -> Betas:
        return NO_BONUS

    # --- rewards of buffer transitions --------------------------------------------------
    def _label(self, buffer: ReplayBuffer, begin: int) -> None:
        """Label transitions [begin, buffer.size) with the current reward ensemble."""
        if len(self.rewards) < buffer.capacity:
            self.rewards = _grown(self.rewards, buffer.capacity)
            self.reward_spread = _grown(self.reward_spread, buffer.capacity)
        for start in range(begin, buffer.size, RELABEL_CHUNK):
            stop = min(start + RELABEL_CHUNK, buffer.size)
            mean, std = self.reward_model.mean_and_std(
                torch.as_tensor(buffer.obs[start:stop]), torch.as_tensor(buffer.actions[start:stop])
            )
            self.rewards[start:stop] = mean.numpy()
            self.reward_spread[start:stop] = std.numpy()
        self.labelled = buffer.size

    def relabel(self, buffer: ReplayBuffer) -> None:
        """Relabel the whole buffer with the current ensemble-mean reward (and spread)."""
        self._label(buffer, 0)

    def _learned_reward(self, batch: Batch) -> torch.Tensor:
        """What SAC learns from after pre-training: r̄(s, a), (B,)."""
        return torch.as_tensor(self.rewards[batch.idx])

    def _state_entropy_reward(self, batch: Batch, buffer: ReplayBuffer) -> torch.Tensor:
        """k-NN state entropy of the batch's states against the whole buffer, over its
        running std (PEBBLE's normalisation), (B,)."""
        reference = torch.as_tensor(buffer.obs[: buffer.size])
        entropy = knn_state_entropy(batch.obs, reference, self.config.baseline.knn_k)
        self.entropy_scale.update(entropy)
        return entropy / self.entropy_scale.std

    # --- learning -----------------------------------------------------------------------
    def _sample(self, buffer: ReplayBuffer) -> Batch:
        idx = self.rng.integers(buffer.size, size=self.config.baseline.batch_size)
        return Batch.of(buffer, idx)

    def _sac_update(self, batch: Batch, reward: torch.Tensor) -> dict[str, float]:
        update_target = self.updates % self.config.baseline.target_every == 0
        self.updates += 1
        return self.sac.update(batch.obs, batch.action, reward, batch.next_obs, update_target)

    def update(self, buffer: ReplayBuffer) -> dict[str, float]:
        """One SAC update: on the state-entropy reward during pre-training, on the learned
        reward afterwards. Returns detached metrics."""
        self.env_step = buffer.size * self.config.run.action_repeat
        if not self.reward_learned:
            batch = self._sample(buffer)
            reward = self._state_entropy_reward(batch, buffer)
            return {**self._sac_update(batch, reward), "intrinsic_reward": reward.mean().item()}
        self._label(buffer, self.labelled)
        return {**self._reward_update(buffer), "reward_loss": self.last_fit["reward_loss"]}

    def _reward_update(self, buffer: ReplayBuffer) -> dict[str, float]:
        batch = self._sample(buffer)
        return self._sac_update(batch, self._learned_reward(batch))

    def train_reward(self, buffer: ReplayBuffer) -> dict[str, float]:
        """Fit the reward ensemble to all labels (B-Pref: up to `reward_epochs` passes, stop
        above 97% accuracy), relabel the buffer, and end pre-training at the first fit."""
        if len(self.labels) == 0:
            return {"reward_epochs": 0, "reward_train_accuracy": float("nan")}
        c = self.config.baseline
        self.last_fit = fit_reward_ensemble(
            self.reward_model,
            self.reward_optim,
            self.labels,
            buffer,
            c.reward_epochs,
            c.reward_batch,
            self.rng,
        )
        self.relabel(buffer)
        if not self.reward_learned:
            self._end_pretraining(buffer)
        return self.last_fit

    def _end_pretraining(self, buffer: ReplayBuffer) -> None:
        """PEBBLE: the critic learned the intrinsic reward's values, so start it afresh and
        give it (and the actor) `reset_updates` updates on the learned reward."""
        c = self.config.baseline
        self.reward_learned = True
        self.env_step = buffer.size * self.config.run.action_repeat
        self.sac.reset_critic()
        for i in range(c.reset_updates):
            batch = self._sample(buffer)
            self.sac.update(
                batch.obs,
                batch.action,
                self._learned_reward(batch),
                batch.next_obs,
                update_target=i % c.target_every == 0,
            )

    # --- queries ------------------------------------------------------------------------
    def select_queries(
        self, buffer: ReplayBuffer, count: int, first_query_id: int, since: int = 0
    ) -> list[QueryPair]:
        """Global top `count` of `candidates_per_query` × `count` random pairs of the buffer
        (from transition `since` on) by the query method (uniform until the reward model has
        learned, as B-Pref's first round)."""
        q = self.config.query
        method = q.method if self.reward_learned else "uniform"
        pairs = queries.propose_queries(
            buffer, self._returns_of(buffer), method, count, q, first_query_id, self.rng, since
        )
        self.queries_asked += len(pairs)
        return pairs

    def _returns_of(self, buffer: ReplayBuffer):
        return lambda starts, length: self.reward_model.buffer_segment_returns(
            buffer, starts, length
        )

    def pair_disagreement(self, buffer: ReplayBuffer, pairs: Sequence[QueryPair]) -> np.ndarray:
        """Std over reward members of P(σ¹ ≻ σ⁰) for `pairs` under the current reward model."""
        return queries.pair_disagreement(self._returns_of(buffer), pairs)

    def reward_accuracy(
        self, buffer: ReplayBuffer, first: np.ndarray, second: np.ndarray, length: int
    ) -> float:
        """Agreement of the ensemble-mean reward with the true reward on pairs (ties excluded)."""
        return queries.reward_accuracy(buffer, self._returns_of(buffer), first, second, length)

    # --- checkpoints --------------------------------------------------------------------
    def state_dict(self) -> dict:
        n = self.labelled
        return {
            "sac": self.sac.state_dict(),
            "reward_model": self.reward_model.state_dict(),
            "reward_optim": self.reward_optim.state_dict(),
            "labels": self.labels.state_dict(),
            "entropy_scale": self.entropy_scale.state_dict(),
            "reward_learned": self.reward_learned,
            "env_step": self.env_step,
            "updates": self.updates,
            "queries_asked": self.queries_asked,
            "last_fit": dict(self.last_fit),
            "rewards": self.rewards[:n].copy(),
            "reward_spread": self.reward_spread[:n].copy(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.sac.load_state_dict(state["sac"])
        self.reward_model.load_state_dict(state["reward_model"])
        self.reward_optim.load_state_dict(state["reward_optim"])
        self.labels.load_state_dict(state["labels"])
        self.entropy_scale.load_state_dict(state["entropy_scale"])
        self.reward_learned = state["reward_learned"]
        self.env_step = state["env_step"]
        self.updates = state["updates"]
        self.queries_asked = state["queries_asked"]
        self.last_fit = dict(state["last_fit"])
        self.rewards = np.asarray(state["rewards"], np.float32).copy()
        self.reward_spread = np.asarray(state["reward_spread"], np.float32).copy()
        self.labelled = len(self.rewards)
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])


def _grown(values: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros(size, np.float32)
    out[: len(values)] = values
    return out
