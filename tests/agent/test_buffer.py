"""The replay buffer's files: what `save` writes, `from_file` reads back whole."""

import numpy as np
import pytest

from agent.core.buffer import BufferFullError, ReplayBuffer
from agent.envs.types import EpisodeContext, OracleFeedback, StepResult


def test_a_saved_buffer_is_read_back_whole_and_sized_to_its_file(tmp_path):
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(50, 3, 2, 4)
    for i in range(12):  # two episodes of 6 steps, each with its goal
        episode = i // 6
        result = StepResult(
            rng.normal(size=3), False, 1, rng.normal(size=4), OracleFeedback(float(i), i == 11)
        )
        context = EpisodeContext(episode, {"goal": np.full(3, float(episode))})
        buffer.add(rng.normal(size=3), rng.normal(size=2), result, episode, context)
    buffer.save(tmp_path / "buffer.npz")

    read = ReplayBuffer.from_file(tmp_path / "buffer.npz")
    assert read.size == read.capacity == 12
    for name in ("obs", "next_obs", "actions", "episode", "snapshots"):
        np.testing.assert_array_equal(getattr(read, name), getattr(buffer, name)[:12])
    starts = np.arange(10)
    np.testing.assert_array_equal(
        read.oracle_segment_returns(starts, 3), buffer.oracle_segment_returns(starts, 3)
    )
    assert sorted(read.contexts) == [0, 1]
    np.testing.assert_array_equal(read.contexts[1].arrays["goal"], np.full(3, 1.0))
    step = StepResult(np.zeros(3), False, 1, np.zeros(4), OracleFeedback(0.0, False))
    with pytest.raises(BufferFullError):
        read.add(np.zeros(3), np.zeros(2), step, 2, EpisodeContext(2))
