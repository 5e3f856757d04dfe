"""Choosing which segment pairs to ask about (`select_queries`) and the scores it ranks by.

All scores take the members' segment returns R_k(σ⁰), R_k(σ¹) of M candidate pairs, shape
(K, M), and work on p_k = sigmoid(R_k(σ¹) − R_k(σ⁰)), which no per-member offset changes.
"""

from __future__ import annotations

import numpy as np
import torch

from agent.core.uncertainty import preference_probabilities


def disagreement_score(p: torch.Tensor) -> torch.Tensor:
    """Std over members of p_k; (K, M) -> (M,)."""
    return p.std(dim=0)


def entropy_score(p: torch.Tensor) -> torch.Tensor:
    """Mean over members of the binary entropy of p_k; (K, M) -> (M,)."""
    q = p.clamp(1e-6, 1 - 1e-6)
    return -(q * q.log() + (1 - q) * (1 - q).log()).mean(dim=0)


def optimistic_score(
    first_returns: torch.Tensor, second_returns: torch.Tensor, promise_weight: float
) -> torch.Tensor:
    """UBP2's optimistic score of candidate pairs; (K, M) each -> (M,).

        score = min(p̄, 1 − p̄) + std_k p_k + κ · promise

    The first two terms are an upper confidence bound on how close the answer is to a coin flip
    (an informative question); `promise` ∈ [0, 1] is the ensemble-mean predicted return of the
    better segment of the pair, min-max normalised over the candidates (which also removes the
    unidentifiable common offset). κ = `promise_weight` trades information for promise: ask about
    behaviour that may be good, where a label helps the policy most.
    """
    p = preference_probabilities(first_returns, second_returns)
    mean = p.mean(dim=0)
    best = torch.maximum(first_returns.mean(dim=0), second_returns.mean(dim=0))
    span = (best.max() - best.min()).clamp_min(1e-8)
    promise = (best - best.min()) / span
    return torch.minimum(mean, 1 - mean) + p.std(dim=0) + promise_weight * promise


def score_pairs(
    method: str, first_returns: torch.Tensor, second_returns: torch.Tensor, promise_weight: float
) -> torch.Tensor:
    """The ranking score of `method` (uniform scores every pair 0)."""
    p = preference_probabilities(first_returns, second_returns)
    if method == "optimistic":
        return optimistic_score(first_returns, second_returns, promise_weight)
    if method == "disagreement":
        return disagreement_score(p)
    if method == "entropy":
        return entropy_score(p)
    if method == "uniform":
        return torch.zeros(p.shape[1])
    raise ValueError(f"unknown query method {method!r}")


def select_queries(
    method: str,
    first_returns: torch.Tensor,
    second_returns: torch.Tensor,
    k: int,
    rng: np.random.Generator,
    promise_weight: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the k candidates to ask (best first) and every candidate's score.

    Candidates come from across the whole replay buffer, so this is a global top-k. 'uniform'
    returns k candidates at random.
    """
    m = first_returns.shape[1]
    k = min(k, m)
    scores = score_pairs(method, first_returns, second_returns, promise_weight).float().numpy()
    if method == "uniform":
        return rng.choice(m, size=k, replace=False), scores
    order = np.argsort(-scores, kind="stable")
    return order[:k], scores
