"""Types shared by every environment: the interface the agent sees, and what it must not see.

Conventions, stated once here:
- An *environment step* is one step of the underlying simulator task (Meta-World counts 500
  per episode). An *agent step* is one decision of the agent; with action repeat k it spans
  k environment steps. Every counter says which of the two it counts.
- The true task reward never travels as a bare float next to the observation. It is wrapped
  in `OracleFeedback`, which only the scripted teacher and evaluation read; the learner's
  reward model is trained from preference labels alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class EnvSpec:
    """Static description of an environment instance."""

    task: str
    obs_dim: int
    action_dim: int
    action_repeat: int
    max_env_steps: int
    """Environment steps per episode (the episode is truncated after this many)."""
    snapshot_dim: int
    """Length of the float64 vector returned by `snapshot()`."""

    @property
    def max_agent_steps(self) -> int:
        """Agent steps per episode: `ceil(max_env_steps / action_repeat)`."""
        return -(-self.max_env_steps // self.action_repeat)


@dataclass(frozen=True)
class OracleFeedback:
    """Ground truth for one agent step. Hidden from the learner by construction.

    `true_reward` is the task's own reward summed over the environment steps of this agent
    step; `success` is whether any of those environment steps succeeded.
    """

    true_reward: float
    success: bool


@dataclass(frozen=True)
class EpisodeContext:
    """What a task changes in the model when an episode starts (object and goal placement).

    With this and the per-step snapshots, any past frame of the episode can be re-rendered.
    Arrays are float64 copies; which fields are used depends on the environment.
    """

    episode: int
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays.values())


@dataclass(frozen=True)
class StepResult:
    """What one agent step returns. There is deliberately no `reward` field."""

    obs: np.ndarray
    """Observation after the step, shape (obs_dim,), float64."""
    truncated: bool
    """The episode hit `max_env_steps`; call `reset()` before stepping again."""
    env_steps: int
    """Environment steps this agent step took (== action_repeat except at the episode's end)."""
    snapshot: np.ndarray
    """Simulator state after the step, shape (snapshot_dim,), float64."""
    oracle: OracleFeedback


@runtime_checkable
class PreferenceEnv(Protocol):
    """The environment interface of the agent: Meta-World tasks and the tiny test task."""

    spec: EnvSpec

    def reset(self) -> np.ndarray:
        """Start a new episode; return the first observation, shape (obs_dim,)."""
        ...

    def step(self, action: np.ndarray) -> StepResult:
        """Apply `action`, shape (action_dim,) in [-1, 1], for `action_repeat` environment steps."""
        ...

    def snapshot(self) -> np.ndarray:
        """Current simulator state, enough to re-render this instant exactly."""
        ...

    @property
    def context(self) -> EpisodeContext:
        """The current episode's placement of objects and goals."""
        ...

    @property
    def total_env_steps(self) -> int: ...

    @property
    def total_agent_steps(self) -> int: ...

    def close(self) -> None: ...
