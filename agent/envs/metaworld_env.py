"""Meta-World v3 tasks behind the `PreferenceEnv` interface.

Seeding: Meta-World draws goals from the global NumPy RNG unless told otherwise, and
`reset(seed=...)` is ignored. We build the goal-observable class with `seed`, then switch it
to draw a fresh goal at every reset from its own seeded generator (`seeded_rand_vec`). One seed
therefore gives one sequence of goals and first observations, independent of any other RNG use
in the process.

Snapshots: `mujoco.mj_getState` with qpos, qvel, actuator state and the mocap pose (the Sawyer
hand is driven through a mocap body). Per-episode object and goal placement lives in the model
(`body_pos`, `site_pos`), so it is kept once per episode in `EpisodeContext`.
"""

from __future__ import annotations

import logging
import warnings

import mujoco
import numpy as np

from agent.envs.base import RepeatedActionEnv
from agent.envs.types import EnvSpec, EpisodeContext

log = logging.getLogger(__name__)

SNAPSHOT_SPEC = int(
    mujoco.mjtState.mjSTATE_PHYSICS
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)
"""Which parts of `mjData` a snapshot holds (see `mujoco.mjtState`)."""

CONTEXT_FIELDS: tuple[str, ...] = ("body_pos", "body_quat", "site_pos", "site_quat")
"""Model fields Meta-World tasks rewrite at reset to place objects and goals."""

EPISODE_ENV_STEPS = 500
"""Meta-World's fixed episode length in environment steps."""


def make_metaworld_task(task: str, seed: int):
    """Build the raw Meta-World environment for `task` with goals drawn from `seed`."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's passive checker warnings on construction
        env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"](seed=seed)
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return env


def apply_context(model: mujoco.MjModel, context: EpisodeContext) -> None:
    """Write an episode's object and goal placement into `model`."""
    for name in CONTEXT_FIELDS:
        getattr(model, name)[:] = context.arrays[name]


def restore_snapshot(model: mujoco.MjModel, data: mujoco.MjData, snapshot: np.ndarray) -> None:
    """Set `data` to a snapshot and recompute positions (what a renderer needs)."""
    mujoco.mj_setState(model, data, np.ascontiguousarray(snapshot, dtype=np.float64), SNAPSHOT_SPEC)
    mujoco.mj_forward(model, data)


class MetaWorldEnv(RepeatedActionEnv):
    """One Meta-World v3 task, goal observable, 39-dim observations, 4-dim actions."""

    def __init__(
        self,
        task: str,
        seed: int,
        action_repeat: int = 1,
        max_env_steps: int = EPISODE_ENV_STEPS,
    ) -> None:
        if not 1 <= max_env_steps <= EPISODE_ENV_STEPS:
            raise ValueError(f"max_env_steps must be in [1, {EPISODE_ENV_STEPS}]")
        if action_repeat < 1:
            raise ValueError("action_repeat must be >= 1")
        super().__init__()
        self._env = make_metaworld_task(task, seed)
        self.model: mujoco.MjModel = self._env.model
        self.data: mujoco.MjData = self._env.data
        self.spec = EnvSpec(
            task=task,
            obs_dim=int(self._env.observation_space.shape[0]),
            action_dim=int(self._env.action_space.shape[0]),
            action_repeat=action_repeat,
            max_env_steps=max_env_steps,
            snapshot_dim=int(mujoco.mj_stateSize(self.model, SNAPSHOT_SPEC)),
        )
        self._context: EpisodeContext | None = None

    def _start_episode(self) -> np.ndarray:
        obs, _ = self._env.reset()
        # Meta-World's reset ends with raw simulation steps; make positions match the state so a
        # snapshot taken now re-renders to the same picture. This changes no state variable.
        mujoco.mj_forward(self.model, self.data)
        self._context = EpisodeContext(
            episode=self._episode + 1,
            arrays={
                name: np.array(getattr(self.model, name), dtype=np.float64)
                for name in CONTEXT_FIELDS
            },
        )
        return obs

    def _env_step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        obs, reward, _terminated, _truncated, info = self._env.step(action)
        return obs, float(reward), bool(info["success"])

    def snapshot(self) -> np.ndarray:
        state = np.empty(self.spec.snapshot_dim, dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, state, SNAPSHOT_SPEC)
        return state

    @property
    def context(self) -> EpisodeContext:
        if self._context is None:
            raise RuntimeError("call reset() first")
        return self._context

    def close(self) -> None:
        self._env.close()
