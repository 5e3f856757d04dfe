"""The optimistic planner on hand-built models whose best action is known."""

from dataclasses import replace

import numpy as np
import torch
from torch import nn

from agent.core.bonus import Betas
from agent.core.config import AgentConfig, PlannerConfig, apply_size
from agent.core.planner import OptimisticMPPI, PlanNoise
from agent.core.world_model import WorldModel


class HandModel(nn.Module):
    """Latent = observation (2-d). Dynamics: z' = z + 0.1 a (K_d copies, optionally noisy).

    Reward member k: mean_reward(a) + offsets[k] + spread[k] * a[1]. Q members: 0 + value_spread.
    """

    def __init__(self, mean_reward, spread=None, offsets=None, dyn_noise=None, value_spread=None):
        super().__init__()
        self._dummy = nn.Parameter(torch.zeros(1))
        self.action_dim = 2
        self.mean_reward = mean_reward
        self.spread = torch.zeros(5) if spread is None else spread
        self.offsets = torch.zeros(5) if offsets is None else offsets
        self.dyn_noise = dyn_noise
        self.value_spread = value_spread

    def encode(self, obs):
        return obs.float()

    def next(self, z, a):
        nxt = (z + 0.1 * a)[None].expand(3, *z.shape).clone()
        if self.dyn_noise is not None:
            nxt = (
                nxt
                + self.dyn_noise(a)[None, :, None] * torch.tensor([-1.0, 0.0, 1.0])[:, None, None]
            )
        return nxt

    def reward(self, z, a):
        base = self.mean_reward(a)[None]
        return base + self.offsets[:, None] + self.spread[:, None] * a[None, :, 1]

    def Q(self, z, a, target=False):
        q = torch.zeros(5, z.shape[0])
        if self.value_spread is not None:
            q = q + self.value_spread(z)[None] * torch.linspace(-1, 1, 5)[:, None]
        return q

    def pi(self, z, deterministic=False, eps=None):
        return torch.zeros(z.shape[0], 2), torch.zeros(z.shape[0]), torch.ones(z.shape[0], 2)


CONFIG = PlannerConfig(horizon=3, iterations=6, samples=256, policy_trajectories=0, elites=32)
NO_BONUS = Betas(0.0, 0.0, 0.0)


def _plan(model, betas, repeats=8):
    torch.manual_seed(0)
    planner = OptimisticMPPI(model, CONFIG, discount=0.99)
    actions = []
    for _ in range(repeats):
        planner.reset()
        actions.append(planner.plan(np.zeros(2), betas, explore=False)[0])
    return np.array(actions)


def test_planner_prefers_the_clearly_better_action():
    model = HandModel(mean_reward=lambda a: -((a[:, 0] - 0.7) ** 2) - a[:, 1] ** 2)
    actions = _plan(model, NO_BONUS)
    np.testing.assert_allclose(actions.mean(0), [0.7, 0.0], atol=0.15)


def test_a_per_member_reward_offset_changes_nothing():
    mean = lambda a: -((a[:, 0] + 0.5) ** 2)  # noqa: E731
    plain = _plan(HandModel(mean), Betas(1.0, 0.0, 0.0))
    offset = _plan(
        HandModel(mean, offsets=torch.tensor([0.0, 5.0, -3.0, 2.0, 9.0])), Betas(1.0, 0.0, 0.0)
    )
    np.testing.assert_allclose(plain, offset, atol=1e-5)


def test_raising_beta_r_picks_the_action_the_reward_members_disagree_about():
    # Members agree that a[1] = 0 is slightly best and disagree more the larger |a[1]| is.
    model = HandModel(
        mean_reward=lambda a: -0.05 * a[:, 1] ** 2,
        spread=torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0]),
    )
    # |a[1]| under β_r = 50 averages about 0.66 over seeds, and 8 plans vary by about 0.13, so
    # 32 plans keep the margin above 0.5 whatever the random draws.
    cautious = np.abs(_plan(model, Betas(0.0, 0.0, 0.0), repeats=32)[:, 1]).mean()
    optimistic = np.abs(_plan(model, Betas(50.0, 0.0, 0.0), repeats=32)[:, 1]).mean()
    assert cautious < 0.3 < 0.5 < optimistic, (cautious, optimistic)


def test_raising_beta_d_seeks_dynamics_disagreement():
    model = HandModel(
        mean_reward=lambda a: -0.05 * a[:, 0] ** 2, dyn_noise=lambda a: a[:, 0].clamp(min=0)
    )
    cautious = _plan(model, NO_BONUS)[:, 0].mean()
    optimistic = _plan(model, Betas(0.0, 100.0, 0.0))[:, 0].mean()
    assert cautious < 0.3 < 0.6 < optimistic, (cautious, optimistic)


def test_raising_beta_v_seeks_value_disagreement():
    # Value members disagree where the terminal latent's first coordinate is high.
    model = HandModel(
        mean_reward=lambda a: -0.05 * a[:, 0] ** 2, value_spread=lambda z: 10 * z[:, 0].clamp(min=0)
    )
    cautious = _plan(model, NO_BONUS)[:, 0].mean()
    optimistic = _plan(model, Betas(0.0, 0.0, 10.0))[:, 0].mean()
    assert cautious < 0.3 < 0.6 < optimistic, (cautious, optimistic)


def test_warm_start_shifts_the_previous_plan():
    model = HandModel(mean_reward=lambda a: -((a[:, 0] - 0.7) ** 2))
    planner = OptimisticMPPI(model, CONFIG, discount=0.99)
    planner.plan(np.zeros(2), NO_BONUS, explore=False)
    assert planner._previous_mean is not None
    planner.reset()
    assert planner._previous_mean is None


def test_the_compiled_planning_step_computes_what_the_eager_one_does():
    """Real runs compile `refine` whole; for the same random draws it must give the eager
    result (a tiny fp32 world model, so the only differences are float reassociation)."""
    config = apply_size(AgentConfig(), "tiny")
    planner_config = replace(config.planner, horizon=2, iterations=2)
    torch.manual_seed(0)
    model = WorldModel(6, 2, config.model)
    eager = OptimisticMPPI(model, planner_config, discount=0.99)
    compiled = OptimisticMPPI(model, planner_config, discount=0.99, compile=True)
    z0 = model.encode(torch.randn(1, 6))
    mean = torch.full((2, 2), 0.3)
    betas = torch.tensor([1.0, 0.5, 0.2])
    with torch.no_grad():
        noise = PlanNoise.draw(planner_config, 2)
        want = eager._refine(z0, mean, noise, betas)
        got = compiled._refine(z0, mean, noise, betas)
    assert compiled._refine is not compiled.refine
    for name in ("mean", "std", "elite_actions", "weights"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), atol=1e-4, rtol=1e-4)
    for name in ("total", "bonus_r", "bonus_d", "bonus_v"):
        torch.testing.assert_close(
            getattr(got.scores, name), getattr(want.scores, name), atol=1e-4, rtol=1e-4
        )
    assert want.scores.bonus_d.abs().sum() > 0 and want.scores.bonus_r.abs().sum() > 0
