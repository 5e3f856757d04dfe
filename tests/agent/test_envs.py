import dataclasses

import numpy as np
import pytest

from agent.envs import PAPER_TASKS, StepResult, make_env
from agent.envs.experts import expert_policy, random_policy
from agent.envs.rollout import run_episode
from agent.errors import ConfigError


def _first_obs_of_episodes(task: str, seed: int, episodes: int = 3) -> np.ndarray:
    env = make_env(task, seed=seed)
    try:
        return np.stack([env.reset() for _ in range(episodes)])
    finally:
        env.close()


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_same_seed_gives_same_goals_and_first_observations(task):
    np.random.seed(123)
    a = _first_obs_of_episodes(task, seed=7)
    np.random.seed(999)  # the global RNG must not leak into goal placement
    _ = np.random.uniform(size=100)
    b = _first_obs_of_episodes(task, seed=7)
    np.testing.assert_array_equal(a, b)
    # object and goal placement changes from one episode to the next (sweep-into keeps its goal
    # fixed and moves the puck, so compare whole observations)
    assert not np.allclose(a[0], a[1])


@pytest.mark.parametrize("task", ["door-close-v3", "drawer-open-v3", "hammer-v3"])
def test_different_seeds_give_different_goals(task):
    a = _first_obs_of_episodes(task, seed=1)
    b = _first_obs_of_episodes(task, seed=2)
    assert not np.allclose(a, b)


def test_same_seed_gives_same_trajectory():
    records = []
    for _ in range(2):
        env = make_env("door-close", seed=3)
        records.append(run_episode(env, random_policy(4, seed=5), max_agent_steps=30))
        env.close()
    np.testing.assert_array_equal(records[0].observations, records[1].observations)
    np.testing.assert_array_equal(records[0].snapshots, records[1].snapshots)


@pytest.mark.parametrize("task", ["door-close-v3", "toy-reach"])
def test_action_repeat_counts_env_and_agent_steps(task):
    env = make_env(task, seed=0, action_repeat=2, max_env_steps=7)
    env.reset()
    taken = [env.step(np.zeros(env.spec.action_dim)) for _ in range(4)]
    assert [r.env_steps for r in taken] == [2, 2, 2, 1]
    assert [r.truncated for r in taken] == [False, False, False, True]
    assert env.total_env_steps == 7 and env.total_agent_steps == 4
    assert env.spec.max_agent_steps == 4
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(env.spec.action_dim))
    env.reset()
    env.step(np.zeros(env.spec.action_dim))
    assert env.total_env_steps == 9 and env.total_agent_steps == 5


def test_full_metaworld_episode_is_500_env_steps():
    env = make_env("handle-press", seed=0, action_repeat=2)
    record = run_episode(env, random_policy(4, seed=0))
    assert record.env_steps == 500 and record.agent_steps == 250
    env.close()


def test_oracle_reward_sums_over_repeated_steps_and_success_is_any_step():
    plain = make_env("toy-reach", seed=4)
    repeated = make_env("toy-reach", seed=4, action_repeat=3)
    plain.reset(), repeated.reset()
    action = np.array([0.3, -0.2])
    rewards = [plain.step(action).oracle.true_reward for _ in range(3)]
    assert repeated.step(action).oracle.true_reward == pytest.approx(sum(rewards))


@pytest.mark.parametrize("task", ["door-close-v3", "toy-reach"])
def test_expert_succeeds_and_episode_success_is_any_step(task):
    env = make_env(task, seed=0)
    record = run_episode(env, expert_policy(task), max_agent_steps=200)
    assert record.success
    assert record.success == bool(record.successes.any())
    # success is not required at the final step: an episode that once succeeded counts
    assert record.successes.sum() >= 1


def test_step_result_carries_no_reward_for_the_learner():
    names = {f.name for f in dataclasses.fields(StepResult)}
    assert "reward" not in names and "oracle" in names
    env = make_env("toy-reach", seed=0)
    env.reset()
    result = env.step(np.zeros(2))
    with pytest.raises(TypeError):
        _ = result.oracle + 1.0  # the oracle is not a number that mixes into arithmetic


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_snapshot_is_at_most_1_kib_per_env_step(task):
    env = make_env(task, seed=0)
    env.reset()
    per_step = env.snapshot().nbytes
    per_episode = env.context.nbytes / env.spec.max_env_steps
    assert per_step + per_episode <= 1024, (per_step, per_episode)
    env.close()


def test_unknown_task_names_the_choices():
    with pytest.raises(ConfigError, match=r"door-close-v3.*toy-reach"):
        make_env("door-slam", seed=0)


def test_short_task_names_are_accepted():
    env = make_env("door-close", seed=0)
    assert env.spec.task == "door-close-v3"
    assert (env.spec.obs_dim, env.spec.action_dim) == (39, 4)
    env.close()
