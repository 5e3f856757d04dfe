"""Meta-World-shaped random data and the round-spread format shared by the speed benchmarks."""

from __future__ import annotations

import statistics

import numpy as np

from agent.core.buffer import ReplayBuffer
from agent.envs.types import EpisodeContext, OracleFeedback, StepResult

OBS, ACT, SNAP = 39, 4, 27  # Meta-World observation, action and simulator-snapshot sizes
EPISODE = 250  # steps per episode of the random buffer


def random_buffer(
    rng: np.random.Generator,
    steps: int,
    capacity: int,
    episode: int = EPISODE,
    snapshot: int = SNAP,
) -> ReplayBuffer:
    """A buffer of `steps` random transitions in episodes of `episode` steps, with zero
    simulator snapshots of `snapshot` numbers."""
    buffer = ReplayBuffer(capacity, OBS, ACT, snapshot)
    context = EpisodeContext(0, {})
    for i in range(steps):
        result = StepResult(
            rng.normal(size=OBS), False, 2, np.zeros(snapshot), OracleFeedback(0.0, False)
        )
        buffer.add(rng.normal(size=OBS), rng.uniform(-1, 1, ACT), result, i // episode, context)
    return buffer


def spread(values: list[float], digits: int = 1) -> str:
    """'median (min–max)' of per-round figures."""
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    lo, mid, hi = min(values), statistics.median(values), max(values)
    return f"{mid:.{digits}f} ({lo:.{digits}f}–{hi:.{digits}f})"
