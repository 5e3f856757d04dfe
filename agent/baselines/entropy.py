"""The running scale of PEBBLE's unsupervised pre-training reward (the k-NN state-entropy
estimate itself is `agent.core.uncertainty.knn_state_entropy`, shared with UBP2's novelty term)."""

from __future__ import annotations

import torch


class RunningMeanStd:
    """Running mean and variance of a stream of batches (Chan et al.'s parallel update).

    PEBBLE divides the state-entropy reward by the running std so its scale stays near 1.
    """

    def __init__(self) -> None:
        self.mean = 0.0
        self.var = 1.0
        self.count = 1e-4

    def update(self, x: torch.Tensor) -> None:
        n = x.numel()
        batch_mean, batch_var = x.mean().item(), x.var(unbiased=False).item()
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.var = (
            self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        ) / total
        self.count = total

    @property
    def std(self) -> float:
        return max(self.var, 1e-12) ** 0.5

    def state_dict(self) -> dict:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var, self.count = state["mean"], state["var"], state["count"]
