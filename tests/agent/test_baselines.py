"""The model-free baselines PEBBLE, RUNE and MRN: their parts, and whole runs through Trainer."""

import csv
from dataclasses import replace

import numpy as np
import pytest
import torch

from agent.baselines import build_baseline
from agent.baselines.entropy import RunningMeanStd
from agent.baselines.mrn import MRNAgent, meta_outer_loss
from agent.baselines.pebble import Batch, PEBBLEAgent
from agent.baselines.rune import RUNEAgent, rune_beta
from agent.baselines.sac import SAC
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig, BaselineConfig, apply_method, apply_size, task_defaults
from agent.core.raw_reward import RewardEnsemble
from agent.core.uncertainty import knn_state_entropy
from agent.envs.types import EpisodeContext, OracleFeedback, StepResult
from agent.feedback import TeacherFeedback
from agent.preferences import Answer, Choice, QueryPair, Segment
from agent.teachers import make_teacher
from agent.train import METRIC_FIELDS, Trainer

TINY = BaselineConfig(hidden_dim=32, layers=2, batch_size=64, reward_hidden_dim=32, reward_layers=2)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _random_buffer(size=600, capacity=None, seed=0) -> ReplayBuffer:
    """Random transitions of 6-d states and 2-d actions, episodes of 100 steps."""
    buffer = ReplayBuffer(capacity or size, 6, 2, 1)
    _add_random(buffer, size, np.random.default_rng(seed))
    return buffer


def _add_random(buffer: ReplayBuffer, count: int, rng: np.random.Generator) -> None:
    for _ in range(count):
        i = buffer.size
        obs, action = rng.normal(size=6), rng.uniform(-1, 1, 2)
        true_reward = float(action.sum())  # the oracle prefers large actions
        result = StepResult(
            rng.normal(size=6), False, 1, np.zeros(1), OracleFeedback(true_reward, False)
        )
        buffer.add(obs, action, result, i // 100, EpisodeContext(i // 100))


def _agent(method: str, **baseline) -> PEBBLEAgent:
    config = apply_method(AgentConfig(), method)
    config = replace(config, baseline=replace(TINY, **baseline))
    return build_baseline(6, 2, config)


def _label_by_oracle(agent: PEBBLEAgent, buffer: ReplayBuffer, count=40, length=10) -> None:
    rng = np.random.default_rng(1)
    starts = buffer.sample_segments(2 * count, length, rng)
    returns = buffer.oracle_segment_returns(starts, length)
    for j in range(count):
        pair = QueryPair(
            j, Segment(int(starts[j]), length), Segment(int(starts[count + j]), length)
        )
        better = Choice.SECOND if returns[count + j] > returns[j] else Choice.FIRST
        agent.labels.add(pair, Answer(j, better))


# --- k-NN state entropy -----------------------------------------------------------------
def test_knn_state_entropy_matches_a_hand_computed_example():
    states = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [6.0, 0.0]])
    # Distances to the others: 0 -> (1, 3, 6); 1 -> (1, 2, 5); 3 -> (2, 3, 3); 6 -> (3, 5, 6).
    nearest = knn_state_entropy(states, states, k=1)
    second = knn_state_entropy(states, states, k=2)
    torch.testing.assert_close(nearest, torch.tensor([1.0, 1.0, 2.0, 3.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(second, torch.tensor([3.0, 2.0, 3.0, 5.0]), atol=1e-4, rtol=0)


def test_knn_state_entropy_is_larger_for_spread_out_states():
    generator = torch.Generator().manual_seed(0)
    clustered = 0.05 * torch.randn(200, 4, generator=generator)
    spread = torch.randn(200, 4, generator=generator)
    assert (
        knn_state_entropy(spread, spread, 5).mean()
        > 5 * knn_state_entropy(clustered, clustered, 5).mean()
    )


def test_running_std_of_the_entropy_reward_matches_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.gamma(2.0, 3.0, size=64) for _ in range(20)]
    stats = RunningMeanStd()
    for b in batches:
        stats.update(torch.as_tensor(b))
    everything = np.concatenate(batches)
    assert stats.mean == pytest.approx(everything.mean(), rel=1e-4)
    assert stats.std == pytest.approx(everything.std(), rel=1e-4)


# --- SAC --------------------------------------------------------------------------------
def test_sac_actor_moves_toward_the_higher_reward_action():
    """One-step problem (γ = 0): the same state every time, r(a) = −(a − 0.6)²."""
    torch.manual_seed(0)
    config = replace(TINY, discount=0.0, actor_lr=3e-3, critic_lr=3e-3, init_temperature=0.01)
    sac = SAC(3, 1, config)
    obs = torch.zeros(64, 3)
    before = sac.act(obs[:1], deterministic=True).item()
    for i in range(300):
        action = torch.rand(64, 1) * 2 - 1
        reward = -(action[:, 0] - 0.6).square()
        sac.update(obs, action, reward, obs, update_target=i % 2 == 0)
    after = sac.act(obs[:1], deterministic=True).item()
    assert abs(after - 0.6) < 0.15 < abs(before - 0.6)


# --- reward learning and relabelling ------------------------------------------------------
def test_after_a_reward_update_the_buffer_rewards_are_the_ensemble_mean():
    buffer = _random_buffer(600, capacity=700)
    agent = _agent("pebble", reset_updates=2, reward_epochs=100, reward_lr=3e-3)
    _label_by_oracle(agent, buffer)
    agent.update(buffer)  # pre-training: nothing relabelled yet
    assert agent.labelled == 0
    metrics = agent.train_reward(buffer)
    assert agent.reward_learned and metrics["reward_epochs"] >= 1

    def ensemble_mean() -> np.ndarray:
        with torch.no_grad():
            members = agent.reward_model(  # (K, N)
                torch.as_tensor(buffer.obs[: buffer.size]),
                torch.as_tensor(buffer.actions[: buffer.size]),
            )
        return members.mean(0).numpy()

    assert agent.labelled == buffer.size
    np.testing.assert_allclose(agent.rewards[: buffer.size], ensemble_mean(), atol=1e-6)
    # The learned reward agrees with the oracle (large actions) on most held-out pairs.
    starts = buffer.sample_segments(400, 10, np.random.default_rng(5))
    assert agent.reward_accuracy(buffer, starts[:200], starts[200:], 10) > 0.75
    # Transitions stored later are labelled by the current ensemble before an update uses them.
    _add_random(buffer, 100, np.random.default_rng(9))
    agent.update(buffer)
    assert agent.labelled == 700
    np.testing.assert_allclose(agent.rewards[:700], ensemble_mean(), atol=1e-6)


def test_queries_are_uniform_first_then_by_disagreement():
    buffer = _random_buffer()
    agent = _agent("pebble", reset_updates=2)
    agent.config = replace(agent.config, query=replace(agent.config.query, segment_length=10))
    first_round = agent.select_queries(buffer, 5, 0)
    assert all(p.score == 0.0 for p in first_round)  # uniform scores every pair 0
    _label_by_oracle(agent, buffer)
    agent.train_reward(buffer)
    later = agent.select_queries(buffer, 5, 5)
    assert [p.query_id for p in later] == [5, 6, 7, 8, 9]
    scores = [p.score for p in later]
    assert scores == sorted(scores, reverse=True) and scores[0] > 0
    np.testing.assert_allclose(scores, agent.pair_disagreement(buffer, later), atol=1e-6)
    assert agent.queries_asked == 10


# --- RUNE ---------------------------------------------------------------------------------
def test_rune_beta_follows_its_schedule():
    assert rune_beta(0.05, 1e-5, 0) == 0.05
    assert rune_beta(0.05, 1e-5, 10_000) == pytest.approx(0.05 * 0.99999**10_000)
    assert rune_beta(0.05, 1e-5, 100_000) == pytest.approx(0.05 * np.exp(-1.0), rel=1e-4)
    agent = _agent("rune")
    betas = []
    for size in (100, 300, 600):
        agent.update(_random_buffer(size))
        betas.append(agent.betas.r)
    assert betas == [pytest.approx(0.05 * 0.99999**t) for t in (100, 300, 600)]
    assert agent.betas.d == agent.betas.v == 0.0


def test_rune_bonus_is_the_reward_ensemble_std():
    buffer = _random_buffer()
    rune, pebble = _agent("rune", reset_updates=0), _agent("pebble", reset_updates=0)
    assert isinstance(rune, RUNEAgent) and not isinstance(pebble, RUNEAgent)
    for agent in (rune, pebble):
        agent.env_step = 20_000
        agent.relabel(buffer)
    idx = np.arange(0, buffer.size, 7)
    batch = Batch.of(buffer, idx)
    with torch.no_grad():
        members = rune.reward_model(batch.obs, batch.action)  # (K, B)
    std = members.std(dim=0, unbiased=False)
    assert std.min() > 0
    expected = members.mean(0) + 0.05 * 0.99999**20_000 * std
    torch.testing.assert_close(rune._learned_reward(batch), expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(
        pebble._learned_reward(batch), torch.as_tensor(pebble.rewards[idx]), atol=0, rtol=0
    )


# --- MRN ----------------------------------------------------------------------------------
def test_mrn_meta_gradient_reaches_the_reward_model_and_lowers_the_outer_loss():
    torch.manual_seed(0)
    sac = SAC(6, 2, TINY)
    reward_model = RewardEnsemble(3, 6, 2, 32, 2)
    buffer = _random_buffer(200)
    batch = Batch.of(buffer, np.arange(64))
    next_value = sac.soft_value(batch.next_obs)
    pairs = np.arange(100, 132)
    first = (torch.as_tensor(buffer.obs[pairs]), torch.as_tensor(buffer.actions[pairs]))
    second = (torch.as_tensor(buffer.obs[pairs + 40]), torch.as_tensor(buffer.actions[pairs + 40]))
    targets = torch.as_tensor(
        (buffer.actions[pairs + 40].sum(1) > buffer.actions[pairs].sum(1)).astype(np.float32)
    )
    critic_before = [p.detach().clone() for p in sac.critic.parameters()]

    def outer() -> torch.Tensor:
        reward = reward_model(batch.obs, batch.action).mean(0)
        return meta_outer_loss(sac, batch, reward, next_value, first, second, targets, lr=0.05)

    loss = outer()
    params = list(reward_model.parameters())
    grads = torch.autograd.grad(loss, params)
    assert sum(g.norm() for g in grads) > 0
    with torch.no_grad():
        for p, g in zip(params, grads, strict=True):
            p -= 1.0 * g
    assert outer().item() < loss.item()
    for p, q in zip(sac.critic.parameters(), critic_before, strict=True):
        assert torch.equal(p, q)  # the pseudo-update never touches the critic itself


def test_mrn_meta_update_moves_the_reward_model_and_relabels():
    buffer = _random_buffer()
    agent = _agent("mrn", reset_updates=2, meta_every_env_steps=100)
    assert isinstance(agent, MRNAgent)
    agent.config = replace(agent.config, query=replace(agent.config.query, queries_per_round=20))
    _label_by_oracle(agent, buffer)
    agent.update(buffer)
    agent.train_reward(buffer)
    assert agent.next_meta_env_step == 700  # the next multiple of 100 after env step 600
    before = [p.detach().clone() for p in agent.reward_model.parameters()]
    metrics = agent.meta_update(buffer)
    assert metrics["meta_loss"] > 0
    assert any(
        not torch.equal(p, q) for p, q in zip(agent.reward_model.parameters(), before, strict=True)
    )
    with torch.no_grad():
        mean = agent.reward_model(torch.as_tensor(buffer.obs), torch.as_tensor(buffer.actions))
    np.testing.assert_allclose(agent.rewards[: buffer.size], mean.mean(0).numpy(), atol=1e-6)


# --- whole runs through the trainer --------------------------------------------------------
def _run_config(method: str, task: str, env_steps: int):
    config = apply_size(apply_method(task_defaults(task), method), "tiny")
    toy = task == "toy-reach"
    return replace(
        config,
        run=replace(
            config.run,
            env_steps=env_steps,
            seed_env_steps=100,
            eval_every_env_steps=200 if toy else 300,
            eval_episodes=1,
            checkpoint_every_env_steps=100,
            threads=1,
        ),
        query=replace(
            config.query,
            budget=30,
            queries_per_round=10,
            first_round_env_step=150,
            round_every_env_steps=50,
        ),
        baseline=replace(config.baseline, reset_updates=10, meta_every_env_steps=50),
    )


@pytest.mark.parametrize("task", ["toy-reach", "door-close-v3"])
@pytest.mark.parametrize("method", ["pebble", "rune", "mrn"])
def test_baseline_trains_asks_learns_logs_and_resumes(tmp_path, method, task, monkeypatch):
    meta_updates = []
    original = MRNAgent.meta_update
    monkeypatch.setattr(
        MRNAgent, "meta_update", lambda self, b: meta_updates.append(1) or original(self, b)
    )
    first_steps = 200
    config = _run_config(method, task, first_steps)
    assert config.run.action_repeat == 1 and not config.run.seed_pretraining
    assert config.query.segment_length == (10 if task == "toy-reach" else 50)
    first = Trainer(config, tmp_path, TeacherFeedback(make_teacher("oracle", 0)))
    first.run()
    assert first.agent.reward_learned and len(first.agent.labels) == 10  # round at 150
    state = first.agent.state_dict()

    resumed = Trainer(
        _run_config(method, task, 300),
        tmp_path,
        TeacherFeedback(make_teacher("oracle", 0)),
        resume=True,
    )
    assert resumed.state.env_step == first_steps
    assert resumed.agent.labels.query_ids == first.agent.labels.query_ids
    loaded = resumed.agent.state_dict()
    for key in ("actor", "critic", "critic_target"):
        for name, value in state["sac"][key].items():
            assert torch.equal(loaded["sac"][key][name], value), (key, name)
    np.testing.assert_array_equal(loaded["rewards"], state["rewards"])
    summary = resumed.run()

    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert list(rows[0]) == METRIC_FIELDS
    steps = [int(r["env_step"]) for r in rows]
    assert steps == sorted(steps) and len(set(steps)) == len(steps) and steps[-1] == 300
    assert summary["queries_asked"] == summary["labels_used"] == 30  # the budget, all learned
    assert len(resumed.agent.labels) == 30 and summary["budget_switch_env_step"] is not None
    assert all(r["value_loss"] and r["pi_entropy"] for r in rows if r["phase"] != "seed")
    assert any(r["reward_loss"] for r in rows)
    assert 0.0 <= summary["final_reward_accuracy"] <= 1.0
    betas = [float(r["beta_r"]) for r in rows]
    if method == "rune":
        assert betas[-1] == pytest.approx(0.05 * 0.99999**300, rel=1e-3)
    else:
        assert betas == [0.0] * len(betas)
    assert bool(meta_updates) == (method == "mrn")
    assert (tmp_path / "checkpoint" / "agent.pt").exists()


def test_a_resumed_run_ends_exactly_where_an_uninterrupted_one_does(tmp_path):
    """Interrupted at an episode end between query rounds (rounds at 150, 210 and 270)."""

    def trainer(env_steps: int, out: str, resume: bool = False) -> Trainer:
        config = _run_config("mrn", "toy-reach", env_steps)
        config = replace(config, query=replace(config.query, round_every_env_steps=60))
        feedback = TeacherFeedback(make_teacher("oracle", 0))
        return Trainer(config, tmp_path / out, feedback, resume=resume)

    straight = trainer(300, "straight")
    straight.run()
    trainer(200, "resumed").run()
    resumed = trainer(300, "resumed", resume=True)
    resumed.run()
    a, b = straight.agent.state_dict(), resumed.agent.state_dict()
    for key in ("actor", "critic"):
        for name, value in a["sac"][key].items():
            assert torch.equal(b["sac"][key][name], value), (key, name)
    for name, value in a["reward_model"].items():
        assert torch.equal(b["reward_model"][name], value), name
    assert b["labels"]["query_ids"] == a["labels"]["query_ids"] and len(a["labels"]["first"]) == 30


# --- settings ---------------------------------------------------------------------------
def test_baseline_presets_set_b_prefs_schedule_and_keep_explicit_settings():
    config = apply_method(task_defaults("door-close-v3"), "pebble")
    assert (config.run.action_repeat, config.run.seed_env_steps) == (1, 1000)
    assert (config.query.segment_length, config.query.first_round_env_step) == (50, 10_000)
    assert config.query.method == "disagreement" and not config.run.seed_pretraining
    assert config.baseline == BaselineConfig()
    given = task_defaults("door-close-v3")
    given = replace(given, query=replace(given.query, segment_length=40, budget=1000))
    config = apply_method(given, "rune")
    assert (config.query.segment_length, config.query.budget) == (40, 1000)
    assert apply_method(task_defaults("door-close-v3"), "ubp2").run.seed_pretraining


def test_a_config_file_from_before_the_baselines_still_loads():
    data = AgentConfig().to_dict()
    del data["baseline"], data["run"]["seed_pretraining"]
    config = AgentConfig.from_dict(data)
    assert config == AgentConfig()
    assert AgentConfig.from_dict(apply_method(AgentConfig(), "mrn").to_dict()).method == "mrn"


def test_ubp2_train_runs_a_baseline_and_resumes_it(tmp_path, capsys):
    import json

    from agent.cli import main

    out = tmp_path / "run"
    args = [
        "train", "--task", "toy-reach", "--method", "rune", "--budget", "20",
        "--queries-per-round", "10", "--first-round-env-step", "150",
        "--round-every-env-steps", "50", "--threads", "1", "--no-progress", "--out", str(out),
    ]  # fmt: skip
    assert main([*args, "--env-steps", "200"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["method"] == "rune" and config["run"]["seed_pretraining"] is False
    assert config["baseline"]["rune_beta0"] == 0.05 and config["baseline"]["hidden_dim"] == 64
    assert main([*args, "--env-steps", "300", "--resume"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] == 300 and summary["labels_used"] == 20
    capsys.readouterr()
