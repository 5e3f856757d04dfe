"""Reward learning from preferences: labelled pairs with per-member bootstraps, the BT loss."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from agent.preferences import Answer, QueryPair


def bradley_terry_loss(
    first_returns: torch.Tensor,
    second_returns: torch.Tensor,
    targets: torch.Tensor,
    weights: torch.Tensor | None = None,
    label_noise: float = 0.0,
) -> torch.Tensor:
    """Cross-entropy of P(σ¹ ≻ σ⁰) = sigmoid(R¹ − R⁰) against targets (1 = σ¹, 0 = σ⁰, ½ tie).

    Returns (K, B) per member, targets (B,), weights (K, B) bootstrap counts (None = all 1).
    The loss is the weighted mean over pairs, summed over members (each member its own fit).

    `label_noise` ε > 0 models a teacher that flips each answer with probability ε: the label
    says σ¹ with probability ε + (1 − 2ε) · sigmoid(R¹ − R⁰). A label the members contradict by
    a wide margin then costs at most −log ε and its gradient fades to 0, where plain BT's keeps
    pulling however wide the margin; ε = 0 is plain Bradley–Terry.
    """
    logits = second_returns - first_returns
    targets = targets.expand_as(logits)
    if label_noise > 0:
        log_eps = torch.full_like(logits, math.log(label_noise))
        log_keep = math.log1p(-2.0 * label_noise)
        log_second = torch.logaddexp(log_eps, log_keep + F.logsigmoid(logits))
        log_first = torch.logaddexp(log_eps, log_keep + F.logsigmoid(-logits))
        losses = -(targets * log_second + (1.0 - targets) * log_first)
    else:
        losses = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    if weights is None:
        return losses.mean(dim=1).sum()
    return ((losses * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1.0)).sum()


class LabelledPairs:
    """Every answered, non-skipped query, with an online Poisson(1) bootstrap per member."""

    def __init__(self, members: int, seed: int) -> None:
        self.members = members
        self._rng = np.random.default_rng(seed)
        self.first: list[int] = []
        self.second: list[int] = []
        self.targets: list[float] = []
        self.counts: list[np.ndarray] = []
        self.query_ids: list[int] = []
        self.length = 0
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.targets)

    def add(self, pair: QueryPair, answer: Answer) -> bool:
        """Keep the answer if it carries a target; return whether it did."""
        target = answer.choice.target
        if target is None:
            return False
        if self.length and pair.first.length != self.length:
            raise ValueError("all labelled segments must have one length")
        self.length = pair.first.length
        self.first.append(pair.first.start)
        self.second.append(pair.second.start)
        self.targets.append(target)
        # Each member sees each pair a Poisson(1) number of times (an online bootstrap); at
        # least one member sees every pair so no label is wasted.
        counts = self._rng.poisson(1.0, size=self.members).astype(np.float32)
        if counts.sum() == 0:
            counts[self._rng.integers(self.members)] = 1.0
        self.counts.append(counts)
        self.query_ids.append(answer.query_id)
        return True

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """first starts (M,), second starts (M,), targets (M,), bootstrap counts (K, M).

        Built once per new label (every joint update reads them)."""
        if self._arrays is None or len(self._arrays[2]) != len(self.targets):
            self._arrays = (
                np.asarray(self.first, np.int64),
                np.asarray(self.second, np.int64),
                np.asarray(self.targets, np.float32),
                np.stack(self.counts, axis=1)
                if self.counts
                else np.zeros((self.members, 0), np.float32),
            )
        return self._arrays

    def state_dict(self) -> dict:
        return {
            "first": list(self.first),
            "second": list(self.second),
            "targets": list(self.targets),
            "counts": [c.tolist() for c in self.counts],
            "query_ids": list(self.query_ids),
            "length": self.length,
            "rng": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        self.first, self.second = list(state["first"]), list(state["second"])
        self.targets = list(state["targets"])
        self.counts = [np.asarray(c, np.float32) for c in state["counts"]]
        self.query_ids = list(state["query_ids"])
        self.length = state["length"]
        self._arrays = None
        self._rng.bit_generator.state = state["rng"]
