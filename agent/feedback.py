"""Where answers come from. The agent talks to a `FeedbackSource` and never knows which one.

`TeacherFeedback` runs a scripted teacher in process (tests, benchmarks). The labeling service
plugs in as another implementation that renders and uploads clips on `submit` and long-polls the
service on `poll`, without touching the algorithm.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from agent.core.buffer import ReplayBuffer
from agent.preferences import Answer, QueryPair
from agent.teachers import ScriptedTeacher


class FeedbackSource(Protocol):
    def submit(self, pairs: Sequence[QueryPair], buffer: ReplayBuffer) -> None:
        """Hand over pairs to be answered. Must not block for the answers."""
        ...

    def poll(self) -> list[Answer]:
        """Answers that arrived since the last call (possibly none). Must not block long."""
        ...

    def close(self) -> None: ...


class TeacherFeedback:
    """A scripted teacher answering at once from the buffer's true rewards."""

    def __init__(self, teacher: ScriptedTeacher, calibration_segments: int = 1000) -> None:
        self.teacher = teacher
        self.calibration_segments = calibration_segments
        self._answers: list[Answer] = []
        self._rng = np.random.default_rng(teacher.seed + 7)

    def submit(self, pairs: Sequence[QueryPair], buffer: ReplayBuffer) -> None:
        if not pairs:
            return
        if self.teacher.config.uses_thresholds:
            # Thresholds follow the current scale of segment returns (B-Pref re-sets them too).
            length = pairs[0].first.length
            starts = buffer.sample_segments(self.calibration_segments, length, self._rng)
            self.teacher.calibrate(buffer.oracle_segment_returns(starts, length))
        items = [(p.query_id, buffer.oracle_pair(p.first, p.second)) for p in pairs]
        self._answers.extend(self.teacher.answer_many(items))

    def poll(self) -> list[Answer]:
        answers, self._answers = self._answers, []
        return answers

    def close(self) -> None:
        pass

    def state_dict(self) -> dict:
        return {
            "teacher_rng": self.teacher._rng.bit_generator.state,
            "rng": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        self.teacher._rng.bit_generator.state = state["teacher_rng"]
        self._rng.bit_generator.state = state["rng"]
