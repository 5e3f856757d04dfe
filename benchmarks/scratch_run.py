"""A scratch copy of a run to experiment on, for the scripts that probe a checkpoint.

The trainer resumes from the copy (and appends to its metrics), so the run itself is left as
it was; the copy leaves out the log, the summary and the kept checkpoints.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from agent.core.config import AgentConfig
from agent.feedback import TeacherFeedback
from agent.teachers import make_teacher
from agent.train import Trainer


def resume_copy(
    run: Path, out: Path, config: AgentConfig, teacher: str, teacher_seed: int
) -> tuple[Trainer, TeacherFeedback]:
    """Copy `run` to `out` (replacing it) and resume a trainer there with `config`, answered by
    scripted `teacher`."""
    shutil.rmtree(out, ignore_errors=True)
    ignore = shutil.ignore_patterns("train.log", "summary.json", "checkpoints")
    shutil.copytree(run, out, ignore=ignore)
    feedback = TeacherFeedback(make_teacher(teacher, seed=teacher_seed))
    return Trainer(config, out, feedback, resume=True), feedback


def ask_one_round(trainer: Trainer, feedback: TeacherFeedback) -> int:
    """Ask the next round of queries (the agent's own selection), add the teacher's answers to
    the agent's labels and return how many it holds; the reward is not re-fitted."""
    agent = trainer.agent
    count = trainer.config.query.queries_per_round
    pairs = agent.select_queries(trainer.buffer, count, trainer.state.next_query_id)
    feedback.submit(pairs, trainer.buffer)
    for pair, answer in zip(pairs, feedback.poll(), strict=True):
        agent.labels.add(pair, answer)
    return len(agent.labels)
