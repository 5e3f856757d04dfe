"""A tiny point-mass reaching task in pure NumPy with the `PreferenceEnv` interface.

A point with velocity moves in the square [-1, 1]^2 toward a goal; it starts at a random place
every episode. The goal is fixed at GOAL unless `random_goal` (then drawn at every reset). It
steps about a hundred times faster than a Meta-World task, so algorithm tests run in seconds.
"""

from __future__ import annotations

import numpy as np

from agent.envs.base import RepeatedActionEnv
from agent.envs.types import EnvSpec, EpisodeContext

TOY_EPISODE_ENV_STEPS = 100
SUCCESS_RADIUS = 0.1
GOAL = (0.5, 0.5)
_DT = 0.1
_DAMPING = 0.5


class ToyReachEnv(RepeatedActionEnv):
    """Observation (6,): position, velocity, goal. Action (2,): acceleration in [-1, 1]."""

    def __init__(
        self,
        seed: int,
        action_repeat: int = 1,
        max_env_steps: int = TOY_EPISODE_ENV_STEPS,
        random_goal: bool = False,
    ) -> None:
        if max_env_steps < 1 or action_repeat < 1:
            raise ValueError("max_env_steps and action_repeat must be >= 1")
        super().__init__()
        self._rng = np.random.default_rng(seed)
        self._random_goal = random_goal
        self.spec = EnvSpec(
            task="toy-reach",
            obs_dim=6,
            action_dim=2,
            action_repeat=action_repeat,
            max_env_steps=max_env_steps,
            snapshot_dim=4,
        )
        self._pos = np.zeros(2)
        self._vel = np.zeros(2)
        self._goal = np.zeros(2)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._pos, self._vel, self._goal])

    def _start_episode(self) -> np.ndarray:
        self._goal = self._rng.uniform(-0.8, 0.8, size=2) if self._random_goal else np.array(GOAL)
        self._pos = self._rng.uniform(-0.8, 0.8, size=2)
        self._vel = np.zeros(2)
        return self._obs()

    def _env_step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        self._vel = _DAMPING * self._vel + (1.0 - _DAMPING) * action
        self._pos = np.clip(self._pos + _DT * self._vel, -1.0, 1.0)
        distance = float(np.linalg.norm(self._pos - self._goal))
        return self._obs(), -distance, distance < SUCCESS_RADIUS

    def snapshot(self) -> np.ndarray:
        return np.concatenate([self._pos, self._vel])

    @property
    def context(self) -> EpisodeContext:
        return EpisodeContext(episode=self._episode, arrays={"goal": self._goal.copy()})

    def close(self) -> None:
        pass
