"""A tiny point-mass reaching task in pure NumPy with the `PreferenceEnv` interface.

A point with velocity moves in the square [-1, 1]^2 toward a goal; it starts at a random place
every episode. The goal is fixed at GOAL unless `random_goal` (then drawn at every reset). It
steps about a hundred times faster than a Meta-World task, so algorithm tests run in seconds.
"""

from __future__ import annotations

import numpy as np

from agent.envs.types import EnvSpec, EpisodeContext, OracleFeedback, StepResult

TOY_EPISODE_ENV_STEPS = 100
SUCCESS_RADIUS = 0.1
GOAL = (0.5, 0.5)
_DT = 0.1
_DAMPING = 0.5


class ToyReachEnv:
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
        self._episode = -1
        self._episode_env_steps = 0
        self._total_env_steps = 0
        self._total_agent_steps = 0
        self._needs_reset = True

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._pos, self._vel, self._goal])

    def reset(self) -> np.ndarray:
        self._goal = self._rng.uniform(-0.8, 0.8, size=2) if self._random_goal else np.array(GOAL)
        self._pos = self._rng.uniform(-0.8, 0.8, size=2)
        self._vel = np.zeros(2)
        self._episode += 1
        self._episode_env_steps = 0
        self._needs_reset = False
        return self._obs()

    def step(self, action: np.ndarray) -> StepResult:
        if self._needs_reset:
            raise RuntimeError("call reset() first: the episode has ended or not started")
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        if action.shape != (2,):
            raise ValueError(f"action shape {action.shape} != (2,)")
        true_reward, success, taken = 0.0, False, 0
        while taken < self.spec.action_repeat and self._episode_env_steps < self.spec.max_env_steps:
            self._vel = _DAMPING * self._vel + (1.0 - _DAMPING) * action
            self._pos = np.clip(self._pos + _DT * self._vel, -1.0, 1.0)
            distance = float(np.linalg.norm(self._pos - self._goal))
            true_reward += -distance
            success = success or distance < SUCCESS_RADIUS
            taken += 1
            self._episode_env_steps += 1
        self._total_env_steps += taken
        self._total_agent_steps += 1
        truncated = self._episode_env_steps >= self.spec.max_env_steps
        self._needs_reset = truncated
        return StepResult(
            obs=self._obs(),
            truncated=truncated,
            env_steps=taken,
            snapshot=self.snapshot(),
            oracle=OracleFeedback(true_reward=true_reward, success=success),
        )

    def snapshot(self) -> np.ndarray:
        return np.concatenate([self._pos, self._vel])

    @property
    def context(self) -> EpisodeContext:
        return EpisodeContext(episode=self._episode, arrays={"goal": self._goal.copy()})

    @property
    def total_env_steps(self) -> int:
        return self._total_env_steps

    @property
    def total_agent_steps(self) -> int:
        return self._total_agent_steps

    def close(self) -> None:
        pass
