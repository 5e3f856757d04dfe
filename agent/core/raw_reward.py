"""B-Pref's reward ensemble r̂_k(s, a) and its Bradley–Terry fit on the labelled pairs.

Shapes: K members, B transitions, M segments of T steps, D obs_dim, A action_dim.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from agent.core.buffer import ReplayBuffer
from agent.core.ensemble import EnsembleLinear
from agent.core.reward_learning import LabelledPairs, bradley_terry_loss

SEGMENT_CHUNK = 512
"""Segments per forward pass when scoring many (bounds memory, not results)."""


class RewardEnsemble(nn.Module):
    """K MLPs on [s, a]: Linear → LeakyReLU, `layers` times, then Linear → tanh, so r̂ ∈ (−1, 1).

    One batched matmul runs every member (`EnsembleLinear`).
    """

    def __init__(
        self, members: int, obs_dim: int, action_dim: int, hidden: int, layers: int
    ) -> None:
        super().__init__()
        self.members = members
        sizes = [obs_dim + action_dim] + [hidden] * layers + [1]
        self.layers = nn.ModuleList(
            EnsembleLinear(members, a, b) for a, b in itertools.pairwise(sizes)
        )

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """obs (B, D), action (B, A) shared by all members, or (K, B, ·) each -> r̂ (K, B)."""
        x = torch.cat([obs, action], dim=-1)
        for layer in self.layers[:-1]:
            x = F.leaky_relu(layer(x))
        return torch.tanh(self.layers[-1](x).squeeze(-1))

    def segment_returns(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """R_k(σ) = Σ_t r̂_k(s_t, a_t); obs (M, T, D), actions (M, T, A) shared -> (K, M);
        or (K, M, T, ·), each member its own segments."""
        m, t = obs.shape[-3], obs.shape[-2]
        flat = (*obs.shape[:-3], m * t)
        rewards = self(obs.reshape(*flat, obs.shape[-1]), actions.reshape(*flat, actions.shape[-1]))
        return rewards.view(self.members, m, t).sum(dim=-1)

    @torch.no_grad()
    def buffer_segment_returns(
        self, buffer: ReplayBuffer, starts: np.ndarray, length: int
    ) -> torch.Tensor:
        """Every member's return of the buffer segments at `starts`: (K, M)."""
        out = [torch.zeros(self.members, 0)]
        for begin in range(0, len(starts), SEGMENT_CHUNK):
            obs, actions = buffer.segment_arrays(starts[begin : begin + SEGMENT_CHUNK], length)
            out.append(self.segment_returns(torch.as_tensor(obs), torch.as_tensor(actions)))
        return torch.cat(out, dim=1)

    @torch.no_grad()
    def mean_and_std(
        self, obs: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Ensemble mean and std (over members, ddof 0 as RUNE's NumPy code) of r̂: (B,) each."""
        rewards = self(obs, action)
        mean = rewards.mean(dim=0)
        return mean, (rewards - mean).square().mean(dim=0).sqrt()


def fit_reward_ensemble(
    model: RewardEnsemble,
    optim: torch.optim.Optimizer,
    labels: LabelledPairs,
    buffer: ReplayBuffer,
    epochs: int,
    batch: int,
    rng: np.random.Generator,
    stop_accuracy: float = 0.97,
) -> dict[str, float]:
    """Passes over all labels, each member in its own random order (B-Pref), minimising the
    sum over members of the Bradley–Terry loss, until the members' mean training accuracy
    exceeds `stop_accuracy` or after `epochs` passes. Ties count ½ in the loss and are left out
    of the accuracy. Returns the passes made, the last pass's accuracy and mean member loss."""
    first, second, targets, _ = labels.arrays()
    n, k, length = len(targets), model.members, labels.length
    accuracy, loss_sum, passes = 0.0, 0.0, 0
    for passes in range(1, epochs + 1):  # noqa: B007 (reported below)
        orders = np.stack([rng.permutation(n) for _ in range(k)])  # (K, n)
        correct, decided, loss_sum = 0.0, 0, 0.0
        for begin in range(0, n, batch):
            idx = orders[:, begin : begin + batch]  # (K, b)
            b = idx.shape[1]
            starts = np.concatenate([first[idx].ravel(), second[idx].ravel()])
            obs, actions = buffer.segment_arrays(starts, length)
            obs = torch.as_tensor(obs).view(2, k, b, length, -1)
            actions = torch.as_tensor(actions).view(2, k, b, length, -1)
            r0 = model.segment_returns(obs[0], actions[0])  # (K, b)
            r1 = model.segment_returns(obs[1], actions[1])
            target = torch.as_tensor(targets[idx])  # (K, b)
            loss = bradley_terry_loss(r0, r1, target)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            loss_sum += loss.item() * b / k
            sure = target != 0.5
            correct += ((r1 > r0).float() == target)[sure].float().sum().item()
            decided += int(sure.sum().item())
        accuracy = correct / decided if decided else 1.0
        if accuracy > stop_accuracy:
            break
    return {"reward_epochs": passes, "reward_train_accuracy": accuracy, "reward_loss": loss_sum / n}
