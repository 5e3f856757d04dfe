"""Choosing which segment pairs to ask about (`select_queries`) and the scores it ranks by.

All scores take the members' segment returns R_k(σ⁰), R_k(σ¹) of M candidate pairs, shape
(K, M), and work on p_k = sigmoid(R_k(σ¹) − R_k(σ⁰)), which no per-member offset changes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch

from agent.core.buffer import ReplayBuffer, pairs_among
from agent.core.config import QueryConfig
from agent.core.uncertainty import preference_probabilities
from agent.preferences import QueryPair, Segment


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


# --- the same questions for every learner --------------------------------------------------
# `returns_of(starts, length)` gives each reward member's return of the segments starting at
# buffer indices `starts`, shape (K, len(starts)): UBP2's latent reward heads or the baselines'
# (s, a) ensemble. What follows only needs that.
SegmentReturns = Callable[[np.ndarray, int], torch.Tensor]


def propose_queries(
    buffer: ReplayBuffer,
    returns_of: SegmentReturns,
    method: str,
    count: int,
    query: QueryConfig,
    first_query_id: int,
    rng: np.random.Generator,
    since: int = 0,
) -> list[QueryPair]:
    """Draw `candidates_per_query` × `count` pairs from the buffer (from transition `since`
    on; the whole buffer by default), the share `query.top_pairs` of them with both segments
    among the top of the predicted return (`top_pairs`), and keep the global top `count` by
    `method` (`select_queries`), as numbered `QueryPair`s."""
    length = query.segment_length
    candidates = count * query.candidates_per_query
    at_top = round(candidates * query.top_pairs)
    first, second = buffer.sample_pairs(candidates - at_top, length, rng, since)
    if at_top:
        top_first, top_second = top_pairs(
            buffer, returns_of, at_top, length, query.top_quantile, rng, since
        )
        first, second = np.concatenate([first, top_first]), np.concatenate([second, top_second])
    candidates = len(first)
    if candidates == 0:
        return []
    returns = returns_of(np.concatenate([first, second]), length)
    r0, r1 = returns[:, :candidates], returns[:, candidates:]
    chosen, scores = select_queries(method, r0, r1, count, rng, query.promise_weight)
    spread = disagreement_score(preference_probabilities(r0, r1)).numpy()
    return [
        QueryPair(
            query_id=first_query_id + j,
            first=Segment(int(first[i]), length),
            second=Segment(int(second[i]), length),
            score=float(scores[i]),
            uncertainty=float(spread[i]),
        )
        for j, i in enumerate(chosen)
    ]


def top_pairs(
    buffer: ReplayBuffer,
    returns_of: SegmentReturns,
    count: int,
    length: int,
    quantile: float,
    rng: np.random.Generator,
    since: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """`count` pairs of different segments, both among the top `quantile` by ensemble-mean
    predicted return of a pool of 2 × `count` / `quantile` distinct random segments (the whole
    buffer's, from transition `since` on, where fewer fit): about 2 × `count` top segments,
    drawn as `ReplayBuffer.sample_pairs` draws, so each is in about one pair."""
    valid = buffer.valid_starts(length, since)
    if len(valid) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pool = rng.choice(valid, size=min(len(valid), math.ceil(2 * count / quantile)), replace=False)
    predicted = returns_of(pool, length).mean(0).float().numpy()
    kept = max(2, math.ceil(quantile * len(pool)))
    return pairs_among(pool[np.argsort(-predicted, kind="stable")[:kept]], count, rng)


def pair_disagreement(returns_of: SegmentReturns, pairs: Sequence[QueryPair]) -> np.ndarray:
    """Std over reward members of P(σ¹ ≻ σ⁰) for `pairs`."""
    if not pairs:
        return np.zeros(0)
    length = pairs[0].first.length
    starts = np.asarray([p.first.start for p in pairs] + [p.second.start for p in pairs])
    returns = returns_of(starts, length)
    m = len(pairs)
    return disagreement_score(preference_probabilities(returns[:, :m], returns[:, m:])).numpy()


def reward_accuracy(
    buffer: ReplayBuffer,
    returns_of: SegmentReturns,
    first: np.ndarray,
    second: np.ndarray,
    length: int,
) -> float:
    """Agreement of the ensemble-mean segment return with the true one on pairs (ties
    excluded)."""
    if len(first) == 0:
        return float("nan")
    starts = np.concatenate([first, second])
    predicted = returns_of(starts, length).mean(0).float().numpy()
    true = buffer.oracle_segment_returns(starts, length)
    m = len(first)
    true_diff, pred_diff = true[m:] - true[:m], predicted[m:] - predicted[:m]
    decided = np.abs(true_diff) > 1e-6
    if not decided.any():
        return float("nan")
    return float(np.mean(np.sign(true_diff[decided]) == np.sign(pred_diff[decided])))
