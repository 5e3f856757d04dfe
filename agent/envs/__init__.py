"""Environments: the paper's Meta-World tasks and a tiny NumPy task, one interface."""

from __future__ import annotations

from agent.envs.tasks import ALL_TASKS, PAPER_TASKS, TOY_TASK, canonical_task
from agent.envs.types import EnvSpec, EpisodeContext, OracleFeedback, PreferenceEnv, StepResult

__all__ = [
    "ALL_TASKS",
    "PAPER_TASKS",
    "TOY_TASK",
    "EnvSpec",
    "EpisodeContext",
    "OracleFeedback",
    "PreferenceEnv",
    "StepResult",
    "canonical_task",
    "make_env",
]


def make_env(
    task: str, seed: int, action_repeat: int = 1, max_env_steps: int | None = None
) -> PreferenceEnv:
    """Build `task` (a paper task or 'toy-reach') seeded with `seed`."""
    task = canonical_task(task)
    if task == TOY_TASK:
        from agent.envs.toy import TOY_EPISODE_ENV_STEPS, ToyReachEnv

        return ToyReachEnv(seed, action_repeat, max_env_steps or TOY_EPISODE_ENV_STEPS)
    from agent.envs.metaworld_env import EPISODE_ENV_STEPS, MetaWorldEnv

    return MetaWorldEnv(task, seed, action_repeat, max_env_steps or EPISODE_ENV_STEPS)
