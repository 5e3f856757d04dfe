"""What every environment shares: action repeat, truncation and step counting."""

from __future__ import annotations

import numpy as np

from agent.envs.types import EnvSpec, OracleFeedback, StepResult


class RepeatedActionEnv:
    """Subclasses set `spec`, implement `_start_episode`, `_env_step`, `_observe` and `snapshot`.

    One `step` is one agent step: the action is applied for `spec.action_repeat` environment
    steps, or fewer where the episode reaches `spec.max_env_steps`.
    """

    spec: EnvSpec

    def __init__(self) -> None:
        self._episode = -1
        self._episode_env_steps = 0
        self._total_env_steps = 0
        self._total_agent_steps = 0
        self._needs_reset = True

    def _start_episode(self) -> np.ndarray:
        """Reset the simulator; return the first observation."""
        raise NotImplementedError

    def _env_step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """One environment step: observation, true reward, success."""
        raise NotImplementedError

    def snapshot(self) -> np.ndarray:
        raise NotImplementedError

    def reset(self) -> np.ndarray:
        obs = self._start_episode()
        self._episode += 1
        self._episode_env_steps = 0
        self._needs_reset = False
        return np.asarray(obs, dtype=np.float64)

    def step(self, action: np.ndarray) -> StepResult:
        if self._needs_reset:
            raise RuntimeError("call reset() first: the episode has ended or not started")
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        if action.shape != (self.spec.action_dim,):
            raise ValueError(f"action shape {action.shape} != ({self.spec.action_dim},)")
        true_reward, success, taken, obs = 0.0, False, 0, None
        while taken < self.spec.action_repeat and self._episode_env_steps < self.spec.max_env_steps:
            obs, reward, step_success = self._env_step(action)
            true_reward += reward
            success = success or step_success
            taken += 1
            self._episode_env_steps += 1
        self._total_env_steps += taken
        self._total_agent_steps += 1
        truncated = self._episode_env_steps >= self.spec.max_env_steps
        self._needs_reset = truncated
        return StepResult(
            obs=np.asarray(obs, dtype=np.float64),
            truncated=truncated,
            env_steps=taken,
            snapshot=self.snapshot(),
            oracle=OracleFeedback(true_reward=true_reward, success=success),
        )

    @property
    def episode_env_steps(self) -> int:
        return self._episode_env_steps

    @property
    def total_env_steps(self) -> int:
        return self._total_env_steps

    @property
    def total_agent_steps(self) -> int:
        return self._total_agent_steps
