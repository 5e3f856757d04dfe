"""Model-free preference-RL baselines (PEBBLE, RUNE, MRN), behind the trainer's agent interface.

Every method is SAC on a learned reward (docs/baselines.md): `pebble.py` holds the shared
agent, `rune.py` and `mrn.py` what each adds.
"""

from __future__ import annotations

from agent.core.config import BASELINE_PRESETS, AgentConfig

BASELINE_METHODS: dict[str, str] = BASELINE_PRESETS


def build_baseline(obs_dim: int, action_dim: int, config: AgentConfig):
    """The baseline agent `config.method` names."""
    from agent.baselines.mrn import MRNAgent
    from agent.baselines.pebble import PEBBLEAgent
    from agent.baselines.rune import RUNEAgent

    agents = {"pebble": PEBBLEAgent, "rune": RUNEAgent, "mrn": MRNAgent}
    if config.method not in agents:
        raise ValueError(f"no baseline named {config.method!r}")
    return agents[config.method](obs_dim, action_dim, config)
