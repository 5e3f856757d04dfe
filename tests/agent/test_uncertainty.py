import math

import torch

from agent.core.uncertainty import (
    dynamics_disagreement,
    jensen_renyi_divergence,
    member_std,
    renyi2_entropy_bernoulli,
    reward_uncertainty,
    value_disagreement,
)

LOG2 = math.log(2.0)


def test_renyi2_entropy_of_a_bernoulli():
    p = torch.tensor([0.0, 0.5, 1.0, 0.2])
    expected = -torch.log(p**2 + (1 - p) ** 2)
    torch.testing.assert_close(renyi2_entropy_bernoulli(p), expected)
    assert renyi2_entropy_bernoulli(torch.tensor(0.5)).item() == pytest_approx(LOG2)


def pytest_approx(x):
    import pytest

    return pytest.approx(x, abs=1e-6)


def test_jrd_is_zero_when_members_agree():
    p = torch.rand(1, 100).expand(5, 100)
    torch.testing.assert_close(jensen_renyi_divergence(p), torch.zeros(100), atol=1e-6, rtol=0)


def test_jrd_lies_in_0_log2_and_reaches_log2_for_opposite_certain_members():
    torch.manual_seed(0)
    p = torch.rand(5, 10_000) ** torch.rand(1, 10_000).mul(8)  # many shapes of disagreement
    jrd = jensen_renyi_divergence(p)
    assert jrd.min() >= -1e-6 and jrd.max() <= LOG2 + 1e-6
    split = torch.tensor([[0.0], [1.0]])
    assert jensen_renyi_divergence(split).item() == pytest_approx(LOG2)


def test_jrd_grows_with_disagreement():
    close = torch.tensor([[0.45], [0.55]])
    far = torch.tensor([[0.1], [0.9]])
    assert jensen_renyi_divergence(far) > jensen_renyi_divergence(close) > 0


def test_reward_uncertainty_ignores_a_constant_offset_in_one_member():
    torch.manual_seed(1)
    returns = torch.randn(5, 64) * 3
    shifted = returns.clone()
    shifted[2] += 17.0
    torch.testing.assert_close(reward_uncertainty(shifted), reward_uncertainty(returns))
    assert reward_uncertainty(returns).max() > 0.01


def test_reward_uncertainty_is_zero_when_members_differ_only_by_offsets():
    base = torch.randn(1, 32)
    members = base + torch.tensor([[0.0], [3.0], [-5.0]])
    torch.testing.assert_close(reward_uncertainty(members), torch.zeros(32), atol=1e-6, rtol=0)


def test_disagreements_match_the_ensemble_std():
    torch.manual_seed(2)
    latents = torch.randn(3, 10, 8)
    torch.testing.assert_close(dynamics_disagreement(latents), latents.std(dim=0).mean(dim=-1))
    values = torch.randn(5, 10)
    torch.testing.assert_close(value_disagreement(values), values.std(dim=0))
    torch.testing.assert_close(member_std(values), values.std(dim=0))
    same = torch.ones(4, 6)
    assert value_disagreement(same).abs().max() == 0
