"""Named methods and ablations: each preset changes what its description says and nothing else."""

from dataclasses import replace

import pytest

from agent.core.config import METHOD_PRESETS, AgentConfig, apply_method
from agent.errors import ConfigError

BASE = AgentConfig()
BASE = replace(BASE, query=replace(BASE.query, budget=500, queries_per_round=50))


def _diff(a: AgentConfig, b: AgentConfig) -> dict:
    out = {}
    for part, values in a.to_dict().items():
        if isinstance(values, dict):
            other = b.to_dict()[part]
            out |= {f"{part}.{k}": other[k] for k, v in values.items() if other[k] != v}
    return out


@pytest.mark.parametrize(
    ("method", "expected"),
    [
        ("ubp2", {}),
        ("mbp", {"bonus.mode": "fixed", "query.method": "disagreement"}),
        ("no-reward-bonus", {"bonus.use_reward_bonus": False}),
        ("no-dynamics-bonus", {"bonus.use_dynamics_bonus": False}),
        ("no-value-bonus", {"bonus.use_value_bonus": False}),
        ("queries-uniform", {"query.method": "uniform"}),
        ("queries-disagreement", {"query.method": "disagreement"}),
        ("queries-entropy", {"query.method": "entropy"}),
        ("fixed-beta", {"bonus.mode": "fixed", **{f"bonus.beta_{x}": 1.0 for x in "rdv"}}),
        ("horizon-1", {"planner.horizon": 1}),
        ("horizon-3", {}),
        ("horizon-5", {"planner.horizon": 5}),
        ("half-budget", {"query.budget": 250, "query.queries_per_round": 25}),
        ("ubp2-novelty", {"optim.novelty_coef": 0.1}),
        ("ubp2-top", {"query.top_pairs": 0.5}),
        ("ubp2-top-fit10", {"query.top_pairs": 0.5, "optim.reward_epochs": 10}),
        (
            "ubp2-top-refit",
            {
                "query.top_pairs": 0.5,
                "optim.reward_epochs": 10,
                "optim.reward_after_switch": "refit",
            },
        ),
        (
            "ubp2-top-refitmin",
            {
                "query.top_pairs": 0.5,
                "optim.reward_epochs": 10,
                "optim.reward_after_switch": "refit_min",
            },
        ),
        (
            "ubp2-pretrain",
            {
                "optim.novelty_coef": 1.0,
                "optim.novelty_schedule": "pretrain",
                "run.seed_env_steps": 1000,
                "query.first_round_env_step": 10_000,
            },
        ),
    ],
)
def test_ablation_presets_change_only_their_setting(method, expected):
    config = apply_method(BASE, method)
    assert config.method == method
    assert _diff(BASE, config) == expected


def test_every_preset_builds_a_valid_config():
    for method in METHOD_PRESETS:
        assert apply_method(BASE, method).method == method


@pytest.mark.parametrize("after", ["frozen", "refit", "refit_min", "oracle"])
@pytest.mark.parametrize("method", ["pebble", "rune", "mrn"])
def test_a_baseline_refuses_a_reward_after_the_switch_it_has_no_target_for(method, after):
    """The model-free baselines train their own reward ensemble on their labels; a setting
    that changes UBP2/MBP's value target after the switch is an error there, not ignored."""
    config = replace(BASE, optim=replace(BASE.optim, reward_after_switch=after))
    with pytest.raises(ConfigError, match=f"{after} changes .* {method}'s reward is its own"):
        apply_method(config, method)
    assert apply_method(BASE, method).optim.reward_after_switch == "follow"
