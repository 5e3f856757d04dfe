"""Run a policy for one episode and keep what the replay buffer and the renderer need."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.envs.types import EpisodeContext, PreferenceEnv

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps an observation (obs_dim,) to an action (action_dim,) in [-1, 1]."""


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode. Index t holds the state *before* action t; snapshots has one more row.

    `oracle_rewards` and `successes` are ground truth for the teacher and evaluation only.
    """

    context: EpisodeContext
    observations: np.ndarray  # (T + 1, obs_dim)
    actions: np.ndarray  # (T, action_dim)
    snapshots: np.ndarray  # (T + 1, snapshot_dim)
    oracle_rewards: np.ndarray  # (T,)
    successes: np.ndarray  # (T,) bool
    env_steps: int

    @property
    def agent_steps(self) -> int:
        return len(self.actions)

    @property
    def success(self) -> bool:
        """An episode succeeds if any of its steps succeeded."""
        return bool(self.successes.any())


def run_episode(
    env: PreferenceEnv, policy: Policy, max_agent_steps: int | None = None
) -> EpisodeRecord:
    """Reset `env` and step `policy` until truncation or `max_agent_steps`."""
    limit = max_agent_steps or env.spec.max_agent_steps
    observations = [env.reset()]
    context = env.context
    snapshots = [env.snapshot()]
    actions, rewards, successes = [], [], []
    env_steps = 0
    for _ in range(limit):
        action = np.asarray(policy(observations[-1]), dtype=np.float64)
        result = env.step(action)
        actions.append(np.clip(action, -1.0, 1.0))
        observations.append(result.obs)
        snapshots.append(result.snapshot)
        rewards.append(result.oracle.true_reward)
        successes.append(result.oracle.success)
        env_steps += result.env_steps
        if result.truncated:
            break
    return EpisodeRecord(
        context=context,
        observations=np.stack(observations),
        actions=np.stack(actions),
        snapshots=np.stack(snapshots),
        oracle_rewards=np.asarray(rewards),
        successes=np.asarray(successes, dtype=bool),
        env_steps=env_steps,
    )
