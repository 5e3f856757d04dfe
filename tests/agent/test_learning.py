"""UBP2 learns the toy task from an oracle teacher within a few thousand environment steps."""

import csv
from dataclasses import replace

import numpy as np
import pytest

from agent.core.config import task_defaults
from agent.envs import make_env
from agent.envs.experts import random_policy
from agent.envs.rollout import run_episode
from agent.feedback import TeacherFeedback
from agent.teachers import make_teacher
from agent.train import Trainer


@pytest.mark.timeout(900)  # about 110 s on an idle 2-core machine
def test_ubp2_beats_random_actions_on_the_toy_task(tmp_path):
    config = task_defaults("toy-reach")  # 3,000 env steps, budget 100, tiny model
    # One thread: the tiny model gains little from two (idle: 114 s on one, 107 s on two;
    # beside two busy processes: 130 s and 137 s), and on two it once ran past its timeout.
    config = replace(config, run=replace(config.run, threads=1))
    summary = Trainer(config, tmp_path, TeacherFeedback(make_teacher("oracle", seed=1))).run()
    evals = [r for r in csv.DictReader((tmp_path / "metrics.csv").open()) if r["eval_success"]]
    final_return = float(evals[-1]["eval_return"])

    env = make_env("toy-reach", seed=10_000)
    random_return = np.mean(
        [run_episode(env, random_policy(2, seed=i)).oracle_rewards.sum() for i in range(50)]
    )
    # random actions score about -94 per episode, the scripted expert about -6
    assert final_return > random_return / 2, (final_return, random_return)
    assert summary["labels_used"] == 100
    assert summary["final_reward_accuracy"] > 0.8
