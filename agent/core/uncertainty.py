"""The three uncertainty terms of the UBP2 score J (docs/algorithm.md), and the k-NN state
novelty of PEBBLE's pre-training reward and UBP2's optional novelty term."""

from __future__ import annotations

import math

import torch

LOG2 = math.log(2.0)


def renyi2_entropy_bernoulli(p: torch.Tensor) -> torch.Tensor:
    """Rényi entropy of order 2 of Bernoulli(p): −log(p² + (1−p)²), in [0, log 2]."""
    return -torch.log(p.square() + (1.0 - p).square())


def jensen_renyi_divergence(p: torch.Tensor) -> torch.Tensor:
    """JRD of order 2 over ensemble members; `p` (K, ...) -> (...), values in [0, log 2].

    JRD = H₂(mean_k p_k) − mean_k H₂(p_k). Zero when all members agree; largest when they
    split between certain opposite answers.
    """
    return renyi2_entropy_bernoulli(p.mean(0)) - renyi2_entropy_bernoulli(p).mean(0)


def preference_probabilities(
    first_returns: torch.Tensor, second_returns: torch.Tensor
) -> torch.Tensor:
    """Bradley–Terry P(σ¹ ≻ σ⁰) = sigmoid(R(σ¹) − R(σ⁰)) per member; shapes (K, ...)."""
    return torch.sigmoid(second_returns - first_returns)


def reward_uncertainty(member_returns: torch.Tensor) -> torch.Tensor:
    """u_r of each candidate trajectory; `member_returns` (K_r, N) -> (N,).

    Each candidate is compared with a reference trajectory: the population mean of the N
    candidates, taken per member. P_k(candidate ≻ reference) = sigmoid(R_k − mean_n R_k), and u_r
    is the JRD over members. A constant added to one member's reward shifts R_k and its mean
    alike, so u_r does not change: the offset that preferences cannot identify never counts
    as uncertainty.
    """
    reference = member_returns.mean(dim=1, keepdim=True)
    return jensen_renyi_divergence(torch.sigmoid(member_returns - reference))


def member_std(x: torch.Tensor) -> torch.Tensor:
    """Unbiased std over dim 0 (members). `torch.std` over a short leading dim is about 50x
    slower on CPU than this."""
    centred = x - x.mean(dim=0, keepdim=True)
    return (centred.square().sum(dim=0) / max(x.shape[0] - 1, 1)).sqrt()


def dynamics_disagreement(next_latents: torch.Tensor) -> torch.Tensor:
    """u_d: std over dynamics members, averaged over latent dims; (K_d, N, L) -> (N,)."""
    return member_std(next_latents).mean(dim=-1)


def value_disagreement(values: torch.Tensor) -> torch.Tensor:
    """u_v: std over value members; (K_q, N) -> (N,)."""
    return member_std(values)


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
