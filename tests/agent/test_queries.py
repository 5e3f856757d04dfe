from dataclasses import replace

import numpy as np
import pytest
import torch

from agent.core.buffer import ReplayBuffer
from agent.core.config import QueryConfig
from agent.core.queries import (
    disagreement_score,
    entropy_score,
    optimistic_score,
    propose_queries,
    select_queries,
    top_pairs,
)
from agent.envs.types import EpisodeContext, OracleFeedback, StepResult


@pytest.fixture
def returns():
    torch.manual_seed(0)
    return torch.randn(5, 200) * 2, torch.randn(5, 200) * 2


def _documented_optimistic(r0: np.ndarray, r1: np.ndarray, kappa: float) -> np.ndarray:
    p = 1 / (1 + np.exp(-(r1 - r0)))
    mean = p.mean(0)
    best = np.maximum(r0.mean(0), r1.mean(0))
    promise = (best - best.min()) / (best.max() - best.min())
    return np.minimum(mean, 1 - mean) + p.std(0, ddof=1) + kappa * promise


@pytest.mark.parametrize("method", ["optimistic", "disagreement", "entropy"])
def test_select_queries_returns_the_top_k_by_its_documented_score(method, returns):
    r0, r1 = returns
    chosen, scores = select_queries(method, r0, r1, k=10, rng=np.random.default_rng(0))
    p = 1 / (1 + np.exp(-(r1.numpy() - r0.numpy())))
    expected = {
        "optimistic": _documented_optimistic(r0.numpy(), r1.numpy(), 0.5),
        "disagreement": p.std(0, ddof=1),
        "entropy": -(p * np.log(p) + (1 - p) * np.log(1 - p)).mean(0),
    }[method]
    np.testing.assert_allclose(scores, expected, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(np.sort(chosen), np.sort(np.argsort(-expected)[:10]))
    assert list(chosen) == sorted(chosen, key=lambda i: -scores[i])  # best first


def test_uniform_selection_returns_k_distinct_candidates(returns):
    r0, r1 = returns
    chosen, _ = select_queries("uniform", r0, r1, k=50, rng=np.random.default_rng(1))
    assert len(set(chosen.tolist())) == 50
    other, _ = select_queries("uniform", r0, r1, k=50, rng=np.random.default_rng(2))
    assert set(chosen.tolist()) != set(other.tolist())


def test_scores_ignore_a_per_member_reward_offset(returns):
    r0, r1 = returns
    offset = torch.tensor([[3.0], [-2.0], [0.0], [7.0], [1.0]])
    for score in (
        lambda a, b: optimistic_score(a, b, 0.5),
        lambda a, b: disagreement_score(torch.sigmoid(b - a)),
        lambda a, b: entropy_score(torch.sigmoid(b - a)),
    ):
        torch.testing.assert_close(
            score(r0 + offset, r1 + offset), score(r0, r1), atol=1e-5, rtol=1e-5
        )


def test_optimistic_score_prefers_promising_pairs_among_equally_uncertain_ones():
    # Two pairs with identical member disagreement; the second pair's better segment has a
    # higher predicted return.
    r0 = torch.tensor([[0.0, 10.0], [0.0, 10.0]])
    r1 = torch.tensor([[1.0, 11.0], [-1.0, 9.0]])
    scores = optimistic_score(r0, r1, promise_weight=0.5)
    assert scores[1] > scores[0]
    assert optimistic_score(r0, r1, promise_weight=0.0)[0] == pytest.approx(scores[0].item())


def test_k_larger_than_candidates_returns_all(returns):
    r0, r1 = returns
    chosen, _ = select_queries("entropy", r0[:, :5], r1[:, :5], k=10, rng=np.random.default_rng(0))
    assert sorted(chosen.tolist()) == [0, 1, 2, 3, 4]


def test_a_segment_is_never_paired_with_itself():
    buffer = ReplayBuffer(13, 2, 1, 1)
    for _ in range(13):  # one episode: 4 segments of length 10 fit
        result = StepResult(np.zeros(2), False, 1, np.zeros(1), OracleFeedback(0.0, False))
        buffer.add(np.zeros(2), np.zeros(1), result, 0, EpisodeContext(0))
    first, second = buffer.sample_pairs(2000, 10, np.random.default_rng(0))
    assert len(first) == len(second) == 2000 and not (first == second).any()
    # otherwise uniform: every ordered pair of different segments is drawn
    assert set(zip(first.tolist(), second.tolist(), strict=True)) == {
        (a, b) for a in range(4) for b in range(4) if a != b
    }
    # one segment fits: no pair can be made
    assert len(buffer.sample_pairs(5, 13, np.random.default_rng(0))[0]) == 0


def test_pairs_can_be_drawn_from_the_later_part_of_the_buffer_only():
    buffer = ReplayBuffer(30, 2, 1, 1)
    for step in range(30):  # three episodes of 10 steps
        result = StepResult(np.zeros(2), False, 1, np.zeros(1), OracleFeedback(0.0, False))
        buffer.add(np.zeros(2), np.zeros(1), result, step // 10, EpisodeContext(0))
    assert buffer.valid_starts(5, since=12).tolist() == [12, 13, 14, 15, 20, 21, 22, 23, 24, 25]
    first, second = buffer.sample_pairs(500, 5, np.random.default_rng(0), since=12)
    drawn = set(first.tolist()) | set(second.tolist())
    assert drawn == set(buffer.valid_starts(5, since=12).tolist())
    assert len(buffer.valid_starts(5, since=27)) == 0  # nothing fits after 27


def _one_episode(steps: int) -> ReplayBuffer:
    buffer = ReplayBuffer(steps, 2, 1, 1)
    for _ in range(steps):
        result = StepResult(np.zeros(2), False, 1, np.zeros(1), OracleFeedback(0.0, False))
        buffer.add(np.zeros(2), np.zeros(1), result, 0, EpisodeContext(0))
    return buffer


def _flat_at_the_top(starts: np.ndarray, length: int) -> torch.Tensor:
    """Three members whose predicted return climbs with the start index and is flat (and
    agreed on) from start 900 on, as the learned reward is above a part-shut door."""
    base = torch.as_tensor(np.minimum(starts, 900) / 100.0, dtype=torch.float32)
    wobble = torch.as_tensor(np.sin(starts), dtype=torch.float32) * (torch.as_tensor(starts) < 900)
    return torch.stack([base + 0.3 * wobble, base - 0.3 * wobble, base])


def test_top_pairs_pair_only_segments_from_the_top_of_the_predicted_return():
    buffer = _one_episode(110)  # 101 starts for segments of 10 steps
    rng = np.random.default_rng(0)
    first, second = top_pairs(buffer, _flat_at_the_top, 5, 10, 0.1, rng)
    # the pool is all 101 starts (fewer than 2 × 5 / 0.1 fit); its top 11 are starts 90..100
    assert len(first) == len(second) == 5 and not (first == second).any()
    assert set(first.tolist()) | set(second.tolist()) <= set(range(90, 101))
    # from the later part of the buffer only, as the random pairs can be
    first, second = top_pairs(buffer, _flat_at_the_top, 50, 10, 0.5, rng, since=60)
    assert min(first.min(), second.min()) >= 60
    assert len(top_pairs(_one_episode(10), _flat_at_the_top, 5, 10, 0.1, rng)[0]) == 0


def test_top_pairs_let_a_round_ask_about_the_best_segments_against_each_other():
    buffer = _one_episode(1010)  # starts 0..1000; the top tenth (900 on) is flat
    query = QueryConfig(segment_length=10, candidates_per_query=10)

    def both_at_top(share: float) -> int:
        pairs = propose_queries(
            buffer,
            _flat_at_the_top,
            "optimistic",
            20,
            replace(query, top_pairs=share),
            0,
            np.random.default_rng(1),
        )
        assert len(pairs) == 20 and [p.query_id for p in pairs] == list(range(20))
        return sum(p.first.start >= 900 and p.second.start >= 900 for p in pairs)

    # 200 random candidates hold about two pairs of top segments; half of them drawn at the
    # top hold 100, and the optimistic score ranks those coin flips (nearly all) first
    assert both_at_top(0.0) <= 3
    assert both_at_top(0.5) >= 15
