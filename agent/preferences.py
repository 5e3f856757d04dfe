"""Preference data: segments, pairs and answers. The label convention is stated here, once.

A query compares two segments, σ⁰ (`first`) and σ¹ (`second`). An answer is a `Choice`; its
Bradley–Terry target is the probability that σ¹ is preferred:

    FIRST  -> 0.0   (σ⁰ ≻ σ¹)
    SECOND -> 1.0   (σ¹ ≻ σ⁰)
    EQUAL  -> 0.5   (a tie counts as one half)
    SKIP   -> no target; the pair is not used for training (and does not count as a label)

This matches B-Pref (label = index of the preferred segment) and is the opposite of the
`imitation` library's convention (1.0 = first fragment preferred). Left/right as shown in a
browser are the labeling service's business; it maps them back to first/second.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np


class Choice(StrEnum):
    FIRST = "first"
    SECOND = "second"
    EQUAL = "equal"
    SKIP = "skip"

    @property
    def target(self) -> float | None:
        """P(σ¹ ≻ σ⁰) this answer asserts; None for SKIP."""
        return _TARGETS[self]


_TARGETS: dict[Choice, float | None] = {
    Choice.FIRST: 0.0,
    Choice.SECOND: 1.0,
    Choice.EQUAL: 0.5,
    Choice.SKIP: None,
}


@dataclass(frozen=True)
class Segment:
    """A run of `length` consecutive agent steps of one episode in the replay buffer.

    `start` indexes the buffer's transitions; the segment covers `start .. start + length - 1`.
    """

    start: int
    length: int

    def indices(self) -> np.ndarray:
        return np.arange(self.start, self.start + self.length)


@dataclass(frozen=True)
class QueryPair:
    """Two segments the agent asks about, with the score that selected them."""

    query_id: int
    first: Segment
    second: Segment
    score: float = 0.0
    """Selection score (higher = asked earlier); meaning depends on the selection method."""
    uncertainty: float = 0.0
    """Std over reward members of P(σ¹ ≻ σ⁰), for the dashboard."""

    def __post_init__(self) -> None:
        if self.first.length != self.second.length:
            raise ValueError("both segments of a pair must have the same length")


@dataclass(frozen=True)
class OracleSegments:
    """Ground truth of a pair for a scripted teacher: the true reward at each step.

    Shapes: (length,) each, in environment reward units (summed over action repeat).
    """

    first_rewards: np.ndarray
    second_rewards: np.ndarray

    def __post_init__(self) -> None:
        if self.first_rewards.shape != self.second_rewards.shape or self.first_rewards.ndim != 1:
            raise ValueError("oracle rewards must be two 1-d arrays of the same length")


@dataclass(frozen=True)
class Answer:
    """A teacher's or annotator's answer to one query."""

    query_id: int
    choice: Choice
