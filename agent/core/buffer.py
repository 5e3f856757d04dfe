"""Replay buffer: transitions, simulator snapshots for re-rendering, and hidden oracle rewards.

Index i holds one transition (s_i, a_i, s'_i) of episode `episode[i]`; `snapshots[i]` is the
simulator state after a_i (what frame i of a clip shows). Episodes are stored contiguously.
The true rewards are private: `sample_sequences` never returns them; only the scripted teacher
and evaluation read them, through `oracle_rewards`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.envs.types import EpisodeContext, StepResult
from agent.preferences import OracleSegments, Segment


class BufferFullError(RuntimeError):
    pass


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, action_dim: int, snapshot_dim: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.episode = np.full(capacity, -1, np.int64)
        self.snapshots = np.zeros((capacity, snapshot_dim), np.float64)
        self._oracle_rewards = np.zeros(capacity, np.float64)
        self._oracle_success = np.zeros(capacity, bool)
        self.contexts: dict[int, EpisodeContext] = {}
        self.size = 0

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        result: StepResult,
        episode: int,
        context: EpisodeContext,
    ) -> int:
        if self.size >= self.capacity:
            raise BufferFullError(f"replay buffer full ({self.capacity} transitions)")
        i = self.size
        self.obs[i] = obs
        self.actions[i] = action
        self.next_obs[i] = result.obs
        self.episode[i] = episode
        self.snapshots[i] = result.snapshot
        self._oracle_rewards[i] = result.oracle.true_reward
        self._oracle_success[i] = result.oracle.success
        self.contexts.setdefault(episode, context)
        self.size += 1
        return i

    def valid_starts(self, length: int, since: int = 0) -> np.ndarray:
        """Indices i ≥ `since` where i .. i + length - 1 lie inside one episode."""
        if self.size - since < length:
            return np.zeros(0, np.int64)
        ep = self.episode[: self.size]
        starts = np.arange(since, self.size - length + 1)
        return starts[ep[starts] == ep[starts + length - 1]]

    def sample_sequences(
        self, batch: int, horizon: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Random sub-sequences: observations (horizon + 1, B, obs_dim), actions (horizon, B, A)."""
        obs, actions, _ = self.sample_sequences_with_oracle(batch, horizon, rng)
        return obs, actions

    def sample_sequences_with_oracle(
        self, batch: int, horizon: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`sample_sequences` and the steps' true rewards (horizon, B), for the oracle-reward
        diagnostic only (`reward_after_switch='oracle'`); the same draws from `rng`."""
        starts = rng.choice(self.valid_starts(horizon), size=batch)
        idx = starts[None, :] + np.arange(horizon)[:, None]  # (H, B)
        obs = np.concatenate([self.obs[idx], self.next_obs[idx[-1]][None]], axis=0)
        return obs, self.actions[idx], self._oracle_rewards[idx].astype(np.float32)

    def sample_segments(self, count: int, length: int, rng: np.random.Generator) -> np.ndarray:
        """Start indices of `count` random segments from the whole buffer."""
        return rng.choice(self.valid_starts(length), size=count)

    def sample_pairs(
        self, count: int, length: int, rng: np.random.Generator, since: int = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Start indices of `count` random pairs of segments from the buffer's transitions from
        index `since` on (the whole buffer by default), the two segments of each pair different
        (a segment compared with itself tells nothing and would show a person the same clip
        twice). Empty when fewer than two segments fit."""
        return pairs_among(self.valid_starts(length, since), count, rng)

    def segment_arrays(self, starts: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Observations (M, length, obs_dim) and actions (M, length, A) of segments."""
        idx = np.asarray(starts)[:, None] + np.arange(length)[None, :]
        return self.obs[idx], self.actions[idx]

    def oracle_rewards(self, segment: Segment) -> np.ndarray:
        """True per-step rewards of a segment: for the scripted teacher and evaluation only."""
        return self._oracle_rewards[segment.indices()].copy()

    def oracle_success(self, segment: Segment) -> bool:
        """Whether the task was solved at any step of the segment (teacher and evaluation)."""
        return bool(self._oracle_success[segment.indices()].any())

    def oracle_pair(self, first: Segment, second: Segment) -> OracleSegments:
        return OracleSegments(self.oracle_rewards(first), self.oracle_rewards(second))

    def oracle_segment_returns(self, starts: np.ndarray, length: int) -> np.ndarray:
        idx = np.asarray(starts)[:, None] + np.arange(length)[None, :]
        return self._oracle_rewards[idx].sum(axis=1)

    def save(self, path: Path) -> None:
        n = self.size
        arrays = {
            "obs": self.obs[:n],
            "next_obs": self.next_obs[:n],
            "actions": self.actions[:n],
            "episode": self.episode[:n],
            "snapshots": self.snapshots[:n],
            "oracle_rewards": self._oracle_rewards[:n],
            "oracle_success": self._oracle_success[:n],
            "context_episodes": np.array(sorted(self.contexts), np.int64),
        }
        for ep, ctx in self.contexts.items():
            for name, value in ctx.arrays.items():
                arrays[f"context/{ep}/{name}"] = value
        tmp = Path(path).with_suffix(".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)

    @classmethod
    def from_file(cls, path: Path) -> ReplayBuffer:
        """A buffer holding what `save` wrote to `path`, sized to it (for reading a checkpoint's
        buffer outside the trainer; it has no room to grow)."""
        with np.load(path) as data:
            size, obs_dim = data["obs"].shape
            action_dim, snapshot_dim = data["actions"].shape[1], data["snapshots"].shape[1]
        buffer = cls(size, obs_dim, action_dim, snapshot_dim)
        buffer.load(path)
        return buffer

    def load(self, path: Path) -> None:
        with np.load(path) as data:
            n = len(data["episode"])
            if n > self.capacity:
                raise BufferFullError(f"checkpoint holds {n} transitions, capacity {self.capacity}")
            self.obs[:n] = data["obs"]
            self.next_obs[:n] = data["next_obs"]
            self.actions[:n] = data["actions"]
            self.episode[:n] = data["episode"]
            self.snapshots[:n] = data["snapshots"]
            self._oracle_rewards[:n] = data["oracle_rewards"]
            self._oracle_success[:n] = data["oracle_success"]
            self.size = n
            self.contexts = {}
            for ep in data["context_episodes"]:
                prefix = f"context/{int(ep)}/"
                fields = {k[len(prefix) :]: data[k] for k in data.files if k.startswith(prefix)}
                self.contexts[int(ep)] = EpisodeContext(episode=int(ep), arrays=fields)


def pairs_among(
    starts: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """`count` random pairs of different segments from the segment starts `starts` (drawn with
    replacement, a collision redrawn); empty when `starts` holds fewer than two."""
    starts = np.unique(starts)
    if len(starts) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    drawn = rng.choice(starts, size=2 * count)
    first, second = drawn[:count], drawn[count:]
    while (same := first == second).any():  # redraw only the collisions
        second[same] = rng.choice(starts, size=int(same.sum()))
    return first, second
