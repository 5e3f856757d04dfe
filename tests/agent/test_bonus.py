import pytest

from agent.core.bonus import BonusTuner, PlanStatistics
from agent.core.config import AgentConfig, BonusConfig, apply_method


def _stats(spread=2.0, r=0.5, d=0.1, v=0.2, policy_std=0.5):
    return PlanStatistics(
        return_spread=spread, bonus_r=r, bonus_d=d, bonus_v=v, policy_std=policy_std
    )


def test_auto_betas_follow_the_documented_formula():
    tuner = BonusTuner(BonusConfig(strength_r=1.0, strength_d=0.5, strength_v=2.0))
    tuner.observe(_stats())
    betas = tuner.betas()
    # β_x = ρ_x · c_π · Ŝ / Û_x with c_π = 0.5, Ŝ = 2, Û = (0.5, 0.1, 0.2)
    assert betas.r == pytest.approx(1.0 * 0.5 * 2.0 / 0.5)
    assert betas.d == pytest.approx(0.5 * 0.5 * 2.0 / 0.1)
    assert betas.v == pytest.approx(2.0 * 0.5 * 2.0 / 0.2)


def test_bonus_fades_as_uncertainty_falls_below_its_peak_and_as_the_policy_firms_up():
    tuner = BonusTuner(BonusConfig(ema=1.0, peak_decay=1.0))
    tuner.observe(_stats(r=1.0, policy_std=1.0))
    peak_beta = tuner.betas().r
    tuner.observe(_stats(r=0.1, policy_std=1.0))
    # the coefficient stays, so the bonus β·u shrinks with u
    assert tuner.betas().r == pytest.approx(peak_beta)
    tuner.observe(_stats(r=0.1, policy_std=0.1))
    assert tuner.betas().r == pytest.approx(0.1 * peak_beta)


def test_betas_are_bounded():
    tuner = BonusTuner(BonusConfig(beta_max=3.0))
    tuner.observe(_stats(spread=1e6))
    betas = tuner.betas()
    assert max(betas.r, betas.d, betas.v) == 3.0 and min(betas.r, betas.d, betas.v) >= 0.0


def test_fixed_betas_and_switched_off_terms():
    tuner = BonusTuner(
        BonusConfig(mode="fixed", beta_r=0.3, beta_d=0.2, beta_v=0.1, use_value_bonus=False)
    )
    tuner.observe(_stats())
    assert tuner.betas() == type(tuner.betas())(0.3, 0.2, 0.0)


def test_mbp_is_ubp2_with_every_beta_zero():
    config = apply_method(AgentConfig(), "mbp")
    tuner = BonusTuner(config.bonus)
    tuner.observe(_stats())
    betas = tuner.betas()
    assert (betas.r, betas.d, betas.v) == (0.0, 0.0, 0.0)
    assert config.query.method == "disagreement"


def test_tuner_state_round_trips():
    a = BonusTuner(BonusConfig())
    a.observe(_stats())
    a.observe(_stats(spread=5.0))
    b = BonusTuner(BonusConfig())
    b.load_state_dict(a.state_dict())
    assert a.betas() == b.betas()


def test_auto_betas_fade_with_the_budget_left_and_fixed_ones_do_not():
    stats = _stats()
    full = BonusTuner(BonusConfig())
    full.observe(stats)
    tuner = BonusTuner(BonusConfig())
    tuner.observe(stats)
    tuner.set_budget_left(0.25)
    for x in ("r", "d", "v"):
        assert getattr(tuner.betas(), x) == pytest.approx(0.25 * getattr(full.betas(), x))
    tuner.set_budget_left(0.0)
    assert tuner.betas() == type(tuner.betas())(0.0, 0.0, 0.0)
    restored = BonusTuner(BonusConfig())
    restored.load_state_dict(tuner.state_dict())
    assert restored.budget_left == 0.0

    kept = BonusTuner(BonusConfig(anneal_with_budget=False))
    kept.observe(stats)
    kept.set_budget_left(0.25)
    assert kept.betas() == full.betas()
    fixed = BonusTuner(BonusConfig(mode="fixed", beta_r=0.3, beta_d=0.2, beta_v=0.1))
    fixed.set_budget_left(0.25)
    assert fixed.betas() == type(fixed.betas())(0.3, 0.2, 0.1)
    with pytest.raises(ValueError, match="budget fraction"):
        tuner.set_budget_left(1.5)
