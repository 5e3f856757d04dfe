import math

import numpy as np
import pytest
import torch

from agent.core.reward_learning import LabelledPairs, bradley_terry_loss
from agent.preferences import Answer, Choice, QueryPair, Segment


def _grads(first: float, second: float, target: float):
    r0 = torch.tensor([[first]], requires_grad=True)
    r1 = torch.tensor([[second]], requires_grad=True)
    bradley_terry_loss(r0, r1, torch.tensor([target])).backward()
    return r0.grad.item(), r1.grad.item()


@pytest.mark.parametrize(("first", "second"), [(0.0, 0.0), (2.0, -1.0), (-3.0, 4.0)])
def test_gradient_descent_raises_the_preferred_segments_return(first, second):
    g0, g1 = _grads(first, second, target=1.0)  # σ¹ preferred
    assert g1 < 0 < g0  # a step against the gradient raises R(σ¹) and lowers R(σ⁰)
    g0, g1 = _grads(first, second, target=0.0)  # σ⁰ preferred
    assert g0 < 0 < g1


def test_a_tie_pulls_the_two_returns_together():
    g0, g1 = _grads(2.0, -1.0, target=0.5)
    assert g0 > 0 > g1
    g0, g1 = _grads(1.0, 1.0, target=0.5)
    assert g0 == pytest.approx(0.0) and g1 == pytest.approx(0.0)


def test_loss_matches_the_bradley_terry_likelihood():
    r0, r1 = torch.tensor([[1.0, 0.0]]), torch.tensor([[3.0, 0.0]])
    loss = bradley_terry_loss(r0, r1, torch.tensor([1.0, 0.0]))
    p = torch.sigmoid(torch.tensor([2.0, 0.0]))
    expected = -(torch.log(p[0]) + torch.log(1 - p[1])) / 2
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_label_noise_gives_the_flipped_answer_likelihood():
    r0, r1 = torch.tensor([[1.0, 0.0, 0.5]]), torch.tensor([[3.0, 0.0, -1.0]])
    targets = torch.tensor([1.0, 0.0, 0.5])
    p = 0.1 + 0.8 * torch.sigmoid(r1 - r0)[0]  # P(label says σ¹) when 10% of answers flip
    expected = -(torch.log(p[0]) + torch.log(1 - p[1]) + 0.5 * torch.log(p[2] * (1 - p[2]))) / 3
    loss = bradley_terry_loss(r0, r1, targets, label_noise=0.1)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert bradley_terry_loss(r0, r1, targets, label_noise=0.0) == bradley_terry_loss(
        r0, r1, targets
    )


def test_label_noise_bounds_what_a_contradicted_answer_costs_and_pulls():
    def loss_and_pull(margin: float, noise: float) -> tuple[float, float]:
        r1 = torch.tensor([[-margin]], requires_grad=True)  # the heads rank σ¹ far below σ⁰
        loss = bradley_terry_loss(torch.zeros(1, 1), r1, torch.tensor([1.0]), label_noise=noise)
        loss.backward()
        return loss.item(), -r1.grad.item()

    plain_loss, plain_pull = loss_and_pull(40.0, 0.0)
    noisy_loss, noisy_pull = loss_and_pull(40.0, 0.1)
    assert plain_loss == pytest.approx(40.0, rel=1e-3) and plain_pull == pytest.approx(1.0)
    assert noisy_loss == pytest.approx(-math.log(0.1), rel=1e-3) and 0 < noisy_pull < 1e-12
    _, near_pull = loss_and_pull(0.0, 0.1)  # undecided heads are still pulled:
    assert near_pull == pytest.approx(0.8 * 0.25 / 0.5)  # (1 − 2ε) σ(1 − σ) / p at σ = p = ½
    assert loss_and_pull(0.0, 0.0)[1] == pytest.approx(0.5)  # plain BT: σ(1 − σ) / σ


def test_bootstrap_weights_select_what_each_member_fits():
    r0 = torch.zeros(2, 2, requires_grad=True)
    r1 = torch.zeros(2, 2)
    weights = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    bradley_terry_loss(r0, r1, torch.tensor([1.0, 1.0]), weights).backward()
    assert r0.grad[0, 1] == 0 and r0.grad[1, 0] == 0
    assert r0.grad[0, 0] > 0 and r0.grad[1, 1] > 0


def test_labelled_pairs_keep_targets_and_drop_skips():
    labels = LabelledPairs(members=5, seed=0)
    pair = QueryPair(0, Segment(0, 10), Segment(50, 10))
    assert labels.add(pair, Answer(0, Choice.SECOND))
    assert labels.add(QueryPair(1, Segment(5, 10), Segment(60, 10)), Answer(1, Choice.EQUAL))
    assert not labels.add(QueryPair(2, Segment(6, 10), Segment(70, 10)), Answer(2, Choice.SKIP))
    first, second, targets, counts = labels.arrays()
    np.testing.assert_array_equal(first, [0, 5])
    np.testing.assert_array_equal(second, [50, 60])
    np.testing.assert_array_equal(targets, [1.0, 0.5])
    assert counts.shape == (5, 2) and (counts.sum(axis=0) >= 1).all()


def test_bootstrap_counts_are_poisson_one_on_average():
    labels = LabelledPairs(members=5, seed=3)
    for i in range(2000):
        labels.add(QueryPair(i, Segment(i, 4), Segment(i + 1, 4)), Answer(i, Choice.FIRST))
    counts = labels.arrays()[3]
    assert counts.mean() == pytest.approx(1.0, abs=0.05)
    assert 0.3 < (counts == 0).mean() < 0.4  # e^-1 ≈ 0.37 of draws leave a pair out
