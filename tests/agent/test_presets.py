"""Named methods and ablations: each preset changes what its description says and nothing else."""

from dataclasses import replace

import pytest

from agent.core.config import METHOD_PRESETS, AgentConfig, apply_method
from agent.errors import ConfigError

BASE = AgentConfig()
BASE = replace(BASE, query=replace(BASE.query, budget=500, queries_per_round=50))


PLAIN_DIFF = {
    "query.top_pairs": 0.0,
    "optim.reward_epochs": 100,
    "optim.reward_after_switch": "follow",
}
"""What the `-plain` presets (UBP2 until session 49) change of today's defaults."""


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
        ("ubp2-plain", PLAIN_DIFF),
        ("mbp", {"bonus.mode": "fixed", "query.method": "disagreement", "query.top_pairs": 0.0}),
        ("mbp-plain", {"bonus.mode": "fixed", "query.method": "disagreement", **PLAIN_DIFF}),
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
        ("ubp2-novelty", {"optim.novelty_coef": 0.1, **PLAIN_DIFF}),
        ("ubp2-top", {"optim.reward_epochs": 100, "optim.reward_after_switch": "follow"}),
        ("ubp2-top-fit10", {"optim.reward_after_switch": "follow"}),
        ("ubp2-top-refit", {"optim.reward_after_switch": "refit"}),
        ("ubp2-flip", {"optim.reward_label_noise": 0.1}),
        (
            "ubp2-pretrain",
            {
                "optim.novelty_coef": 1.0,
                "optim.novelty_schedule": "pretrain",
                "run.seed_env_steps": 1000,
                "query.first_round_env_step": 10_000,
                **PLAIN_DIFF,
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
    that changes UBP2/MBP's value target after the switch is an error there, not ignored (the
    command line sets it after the method, as here)."""
    config = apply_method(BASE, method)
    assert config.optim.reward_after_switch == "follow"  # UBP2's default refit_min left out
    assert config.query.top_pairs == 0.0  # and B-Pref's random candidate pairs kept
    with pytest.raises(ConfigError, match=f"{after} changes .* {method}'s reward is its own"):
        replace(config, optim=replace(config.optim, reward_after_switch=after)).validate()
    if after != "refit_min":  # set before the method: not UBP2's default, so refused as well
        with pytest.raises(ConfigError, match=f"{after} changes"):
            apply_method(
                replace(BASE, optim=replace(BASE.optim, reward_after_switch=after)), method
            )


def test_a_stored_config_without_a_newer_setting_runs_as_before_it():
    """A config.json written before a setting existed ran as the setting's "off" value did
    (random candidate pairs, the live heads after the switch), not as today's default, so a
    resumed or re-evaluated old run keeps its behaviour; a config that has them keeps them."""
    stored = apply_method(BASE, "ubp2").to_dict()
    assert AgentConfig.from_dict(stored) == apply_method(BASE, "ubp2")
    del stored["query"]["top_pairs"], stored["optim"]["reward_after_switch"]
    old = AgentConfig.from_dict(stored)
    assert old.query.top_pairs == 0.0 and old.optim.reward_after_switch == "follow"
    assert BASE.query.top_pairs == 0.5 and BASE.optim.reward_after_switch == "refit_min"
