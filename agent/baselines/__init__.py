"""Model-free preference-RL baselines (PEBBLE, RUNE, MRN), behind the trainer's agent interface."""

from __future__ import annotations

BASELINE_METHODS: dict[str, str] = {}


def build_baseline(obs_dim: int, action_dim: int, config):
    raise NotImplementedError(f"no baseline named {config.method!r}")
