"""PEBBLE's unsupervised pre-training reward: a k-nearest-neighbour state-entropy estimate."""

from __future__ import annotations

import torch


def knn_state_entropy(states: torch.Tensor, reference: torch.Tensor, k: int) -> torch.Tensor:
    """r_int(s) = ‖s − s^(k)‖₂, the distance to the k-th nearest neighbour of s in `reference`.

    `reference` (N, D) holds the states (B, D) themselves (PEBBLE uses the whole replay buffer),
    so this is the (k + 1)-th smallest distance: the smallest is a state's own 0. Returns (B,).
    A state in a sparsely visited region is far from its neighbours and earns more.
    """
    assert states.dim() == 2 and reference.dim() == 2 and states.shape[1] == reference.shape[1]
    rank = min(k + 1, reference.shape[0])
    distances = torch.cdist(states, reference)
    # topk of the k + 1 smallest is about 5x faster on CPU than kthvalue over a large buffer.
    return distances.topk(rank, dim=1, largest=False).values[:, -1]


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
