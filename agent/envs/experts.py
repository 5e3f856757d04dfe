"""Scripted policies for demos and tests: Meta-World's hand-written experts and random actions."""

from __future__ import annotations

import warnings

import numpy as np

from agent.envs.rollout import Policy
from agent.envs.tasks import TOY_TASK, canonical_task


def expert_policy(task: str) -> Policy:
    """A policy that solves `task` (Meta-World's scripted expert, or a controller for the toy)."""
    task = canonical_task(task)
    if task == TOY_TASK:
        return lambda obs: np.clip(4.0 * (obs[4:6] - obs[0:2]) - 2.0 * obs[2:4], -1.0, 1.0)
    from metaworld import policies

    # Meta-World's experts use gains above 1 on purpose and warn about it at every call.
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")

    words = task.removesuffix("-v3").split("-")
    policy = getattr(policies, "Sawyer" + "".join(w.capitalize() for w in words) + "V3Policy")()
    return lambda obs: np.clip(policy.get_action(obs), -1.0, 1.0)


def random_policy(action_dim: int, seed: int) -> Policy:
    """Uniform random actions in [-1, 1]^action_dim."""
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, size=action_dim)
