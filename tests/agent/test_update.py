"""The joint update: its compiled form (the default for real runs) computes what the eager one
does, and one update trains every part it should."""

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch

from agent.core import agent as agent_module
from agent.core.agent import UBP2Agent
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig, apply_size
from agent.core.world_model import WorldModel
from agent.envs.types import EpisodeContext, OracleFeedback, StepResult
from agent.errors import ConfigError
from agent.preferences import Answer, Choice, QueryPair, Segment

OBS, ACT, SNAP = 6, 2, 3


def _agent_and_buffer(compile_update: bool) -> tuple[UBP2Agent, ReplayBuffer]:
    config = apply_size(AgentConfig(), "tiny")
    config = replace(config, optim=replace(config.optim, compile=compile_update, batch_size=16))
    rng = np.random.default_rng(0)
    agent = UBP2Agent(OBS, ACT, config)
    buffer = ReplayBuffer(600, OBS, ACT, SNAP)
    for i in range(500):
        result = StepResult(
            rng.normal(size=OBS), False, 1, np.zeros(SNAP), OracleFeedback(0.0, False)
        )
        buffer.add(
            rng.normal(size=OBS), rng.uniform(-1, 1, ACT), result, i // 100, EpisodeContext(0, {})
        )
    length = config.query.segment_length
    for j in range(20):
        pair = QueryPair(j, Segment(j * 7, length), Segment(j * 7 + 3, length))
        agent.labels.add(pair, Answer(j, Choice.FIRST if j % 3 else Choice.SECOND))
    return agent, buffer


def _gradients(
    agent: UBP2Agent, loss_fn, buffer: ReplayBuffer
) -> tuple[torch.Tensor, torch.Tensor]:
    o = agent.config.optim
    obs, actions = buffer.sample_sequences(
        o.batch_size, agent.config.planner.horizon, np.random.default_rng(1)
    )
    pairs = agent._pair_tensors(buffer, np.arange(16))
    agent.model.zero_grad(set_to_none=True)
    total, parts, _, _ = loss_fn(
        agent.model,
        torch.as_tensor(obs),
        torch.as_tensor(actions),
        torch.tensor([0, 2]),
        o,
        3,
        *pairs,
    )
    total.backward()
    grads = torch.cat([p.grad.flatten() for p in agent._model_params if p.grad is not None])
    return parts, grads


@pytest.mark.filterwarnings("ignore")
def test_compiled_joint_loss_gives_the_eager_losses_and_gradients(monkeypatch):
    pi = WorldModel.pi  # the policy's sampling noise differs between eager and compiled code
    monkeypatch.setattr(WorldModel, "pi", lambda self, z, deterministic=False: pi(self, z, True))
    eager, buffer = _agent_and_buffer(compile_update=False)
    compiled, same_buffer = _agent_and_buffer(compile_update=True)  # same seed: same weights
    assert eager._joint_loss is agent_module.joint_loss
    assert compiled._joint_loss is not agent_module.joint_loss
    eager_parts, eager_grads = _gradients(eager, eager._joint_loss, buffer)
    parts, grads = _gradients(compiled, compiled._joint_loss, same_buffer)
    assert torch.allclose(parts, eager_parts, rtol=1e-4, atol=1e-6)
    assert eager_grads.abs().max() > 0
    scale = eager_grads.abs().max().item()
    assert torch.allclose(grads, eager_grads, rtol=1e-3, atol=1e-5 * scale)


def test_an_update_moves_the_encoder_dynamics_reward_value_and_policy():
    agent, buffer = _agent_and_buffer(compile_update=False)
    model = agent.model
    parts = {
        "encoder": model._encoder, "dynamics": model._dynamics, "reward": model._reward,
        "value": model._q, "policy": model._pi,
    }  # fmt: skip
    before = {k: [p.detach().clone() for p in m.parameters()] for k, m in parts.items()}
    metrics = agent.update(buffer)
    for name, module in parts.items():
        moved = any(
            not torch.equal(a, b) for a, b in zip(before[name], module.parameters(), strict=True)
        )
        assert moved, f"{name} did not change"
    assert all(np.isfinite(metrics[k]) for k in ("consistency_loss", "value_loss", "reward_loss"))
    assert metrics["reward_loss"] > 0 and 0 <= metrics["reward_train_accuracy"] <= 1


def test_per_member_value_offsets_keep_the_mean_target_and_carry_each_reward_member():
    rewards = torch.tensor([[1.0, 0.0], [3.0, 0.0]])  # K_r = 2 members, 2 transitions
    next_q = torch.tensor([[10.0, 1.0], [12.0, 1.0], [14.0, 4.0]])  # K_q = 3 target members
    offsets = agent_module.member_value_offsets(rewards, next_q, discount=0.5)
    # Q members 0, 1, 2 take reward members 0, 1, 0: rewards 1, 3, 1 (mean 5/3) and 0, 0, 0.
    expected = torch.tensor(
        [[1 - 5 / 3 + 0.5 * (10 - 12), 0.5 * (1 - 2)],
         [3 - 5 / 3 + 0.5 * (12 - 12), 0.5 * (1 - 2)],
         [1 - 5 / 3 + 0.5 * (14 - 12), 0.5 * (4 - 2)]]
    )  # fmt: skip
    assert torch.allclose(offsets, expected)
    assert torch.allclose(offsets.sum(0), torch.zeros(2), atol=1e-6)


def _value_spread_after_updates(value_targets: str) -> float:
    agent, buffer = _agent_and_buffer(compile_update=False)
    o = agent.config.optim
    agent.config = replace(agent.config, optim=replace(o, value_targets=value_targets))
    torch.manual_seed(0)
    for _ in range(150):
        agent.update(buffer)
    obs, actions = buffer.sample_sequences(64, 1, np.random.default_rng(2))
    with torch.no_grad():
        z = agent.model.encode(torch.as_tensor(obs[0]))
        q = agent.model.Q(z, torch.as_tensor(actions[0]))
    return q.std(0).mean().item()


def test_per_member_targets_make_the_value_members_disagree_where_reward_members_do():
    shared = _value_spread_after_updates("shared")
    per_member = _value_spread_after_updates("per_member")
    assert per_member > 2 * shared, (per_member, shared)


def _labelled_logits_after_fitting(penalty: float) -> tuple[float, float]:
    """Fit the reward members to the fixture's labels alone; (largest |pre-tanh output| on the
    labelled steps, training accuracy)."""
    agent, buffer = _agent_and_buffer(compile_update=False)
    obs, actions, target, counts = agent._pair_tensors(buffer, np.arange(len(agent.labels)))
    optim = torch.optim.Adam(agent.model.parameters(), lr=3e-3)
    for _ in range(300):
        loss, _ = agent_module.labelled_pair_loss(
            agent.model, obs, actions, target, counts, penalty
        )
        optim.zero_grad()
        loss.backward()
        optim.step()
    with torch.no_grad():
        logits = agent_module.segment_member_logits(agent.model, obs, actions)
        returns = torch.tanh(logits).sum(-1)
    return logits.abs().max().item(), agent_module.preference_accuracy(returns, target)


def test_the_logit_penalty_keeps_the_reward_members_off_the_tanh_ceiling():
    free_logit, free_accuracy = _labelled_logits_after_fitting(0.0)
    held_logit, held_accuracy = _labelled_logits_after_fitting(0.1)
    assert free_accuracy > 0.9 and held_accuracy > 0.9  # both still fit the labels...
    assert free_logit > 3.0 > held_logit  # ...but only the penalised members stay unsaturated


def test_the_label_noise_reaches_the_round_fits_and_the_joint_updates_bt_loss():
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.config = replace(agent.config, optim=replace(agent.config.optim, reward_label_noise=0.2))
    o, idx = agent.config.optim, np.arange(16)
    pairs = agent._pair_tensors(buffer, idx)

    def bt(noise: float) -> float:
        args = (agent.model, *pairs, o.reward_logit_penalty)
        return agent_module.labelled_pair_loss(*args, label_noise=noise)[0].item()

    assert bt(0.2) != pytest.approx(bt(0.0), rel=1e-3)
    assert agent._pair_loss(buffer, idx, False, agent.model)[0].item() == pytest.approx(bt(0.2))
    obs, actions = (
        torch.as_tensor(x) for x in buffer.sample_sequences(16, 3, np.random.default_rng(1))
    )
    joint = agent_module.joint_loss(agent.model, obs, actions, torch.tensor([0, 2]), o, 3, *pairs)
    assert joint[1][2].item() == pytest.approx(bt(0.2), rel=1e-5)


def test_a_label_noise_outside_zero_to_a_half_or_for_another_reward_model_is_refused():
    config = AgentConfig()
    noisy = replace(config.optim, reward_label_noise=0.1)
    replace(config, optim=noisy).validate()
    replace(config, method="mbp", optim=noisy).validate()
    for bad in (-0.1, 0.5):
        with pytest.raises(ConfigError, match=r"must be in \[0, 0.5\)"):
            replace(config, optim=replace(noisy, reward_label_noise=bad)).validate()
    with pytest.raises(ConfigError, match="pebble fits another reward model"):
        replace(config, method="pebble", optim=noisy).validate()
    with pytest.raises(ConfigError, match="distilled fits another reward model"):
        replace(config, optim=replace(noisy, reward_learner="distilled")).validate()


def test_a_reward_frozen_at_the_switch_gives_the_td_reward_and_survives_updates_and_resume():
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.freeze_reward()
    assert agent.frozen_reward is None  # the default, 'follow': the live heads go on
    frozen_config = replace(
        agent.config, optim=replace(agent.config.optim, reward_after_switch="frozen")
    )
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.config = frozen_config
    # the TD target's reward comes from the frozen copy: equal to the live one at the switch...
    o, starts = agent.config.optim, np.arange(0, 400, 20)
    obs, actions = (
        torch.as_tensor(x) for x in buffer.sample_sequences(16, 3, np.random.default_rng(1))
    )

    def parts(reward_model=None):
        torch.manual_seed(0)  # the same policy noise in the target each time
        args = (agent.model, obs, actions, torch.tensor([0, 2]), o, 3)
        return agent_module.joint_loss(*args, reward_model=reward_model)[1]

    live = parts()
    agent.freeze_reward()
    assert torch.allclose(parts(agent.frozen_reward), live)
    shifted = copy.deepcopy(agent.frozen_reward)
    with torch.no_grad():
        for p in shifted._reward.parameters():
            p.add_(0.5)
    assert not torch.allclose(parts(shifted)[1], live[1])
    # ...and stays put while the live model learns on
    at_switch = agent.segment_returns(buffer, starts, 10)
    live_before = [p.clone() for p in agent.model._reward.parameters()]
    for _ in range(3):
        agent.update(buffer)
    assert any(
        not torch.equal(a, b)
        for a, b in zip(live_before, agent.model._reward.parameters(), strict=True)
    )
    assert torch.equal(agent.segment_returns(buffer, starts, 10), at_switch)
    resumed, _ = _agent_and_buffer(compile_update=False)
    resumed.config = frozen_config
    resumed.load_state_dict(agent.state_dict())
    assert torch.equal(resumed.segment_returns(buffer, starts, 10), at_switch)


def _heads_the_next_reset_draws(agent: UBP2Agent, seed: int) -> dict:
    """Fresh reward heads drawn under `seed`, the generator seeded again so that the next
    reset draws the same ones."""
    torch.manual_seed(seed)
    fresh = agent.model._reward_heads().state_dict()
    torch.manual_seed(seed)
    return fresh


def _spy_fit_starts(agent: UBP2Agent, monkeypatch) -> list[dict]:
    """The reward heads each `_fit_labels` call starts from, appended as the agent fits."""
    started_from = []
    fit = agent._fit_labels

    def spy(model, *args, **kwargs):
        started_from.append(copy.deepcopy(model._reward.state_dict()))
        return fit(model, *args, **kwargs)

    monkeypatch.setattr(agent, "_fit_labels", spy)
    return started_from


def test_a_refit_reward_is_fresh_heads_fitted_on_the_labels_over_the_live_encoder(monkeypatch):
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.config = replace(
        agent.config,
        optim=replace(agent.config.optim, reward_after_switch="refit", reward_epochs=50),
    )
    # the live heads answer every label the other way round; the refit must not start there
    flipped = [1.0 - t for t in agent.labels.targets]
    state = agent.labels.state_dict()
    agent.labels.load_state_dict({**state, "targets": flipped})
    agent.train_reward(buffer)
    agent.labels.load_state_dict(state)
    live = copy.deepcopy(agent.model.state_dict())
    started_from = _spy_fit_starts(agent, monkeypatch)
    fresh = _heads_the_next_reset_draws(agent, 3)
    metrics = agent.refit_frozen_reward(buffer)
    assert all(torch.equal(fresh[k], started_from[0][k]) for k in fresh)  # fresh heads...
    assert metrics["reward_train_accuracy"] > 0.8  # ...fitted on the labels as given
    refit = agent.frozen_reward
    assert not any(p.requires_grad for p in refit.parameters())
    now = agent.model.state_dict()
    assert all(torch.equal(live[k], now[k]) for k in live)  # the live model is left alone
    assert all(  # on the live encoder, held fixed
        torch.equal(a, b)
        for a, b in zip(refit._encoder.parameters(), agent.model._encoder.parameters(), strict=True)
    )
    starts = np.arange(0, 400, 20)
    resumed, _ = _agent_and_buffer(compile_update=False)
    resumed.config = agent.config
    resumed.load_state_dict(agent.state_dict())
    assert torch.equal(
        resumed.segment_returns(buffer, starts, 10), agent.segment_returns(buffer, starts, 10)
    )


@pytest.mark.parametrize("fit_from", ["grown", "fresh"])
def test_a_rounds_fit_starts_from_the_live_heads_or_fresh_ones_as_configured(monkeypatch, fit_from):
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.config = replace(
        agent.config,
        optim=replace(agent.config.optim, reward_fit_from=fit_from, reward_epochs=50),
    )
    for _ in range(3):  # the joint optimiser holds Adam state for the reward heads
        agent.update(buffer)
    heads = list(agent.model._reward.parameters())
    assert all(p in agent.optim.state for p in heads)
    grown = copy.deepcopy(agent.model._reward.state_dict())
    started_from = _spy_fit_starts(agent, monkeypatch)
    fresh = _heads_the_next_reset_draws(agent, 5)
    metrics = agent.train_reward(buffer)
    expected = fresh if fit_from == "fresh" else grown
    assert all(torch.equal(expected[k], started_from[0][k]) for k in expected)
    assert metrics["reward_train_accuracy"] > 0.8
    # the same tensors as before (the optimiser and a compiled graph keep working), and with
    # 'fresh' no Adam moments left from the grown heads until the next update makes new ones
    assert [p for p in agent.model._reward.parameters()] == heads
    assert all((p in agent.optim.state) == (fit_from == "grown") for p in heads)
    agent.update(buffer)
    assert all(p in agent.optim.state for p in heads)


def test_the_switchs_fresh_fit_starts_every_live_head_afresh_and_keeps_the_rolling_turn(
    monkeypatch,
):
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.config = replace(
        agent.config,
        optim=replace(
            agent.config.optim,
            reward_fit_from="rolling",
            reward_fit_at_switch="fresh",
            reward_epochs=50,
        ),
    )
    for _ in range(3):  # Adam moments for every head
        agent.update(buffer)
    agent.train_reward(buffer)  # a round's rolling fit: head 0 afresh
    heads = list(agent.model._reward.parameters())
    grown = copy.deepcopy(agent.model._reward.state_dict())
    started_from = _spy_fit_starts(agent, monkeypatch)
    fresh = _heads_the_next_reset_draws(agent, 3)
    metrics = agent.refit_live_reward(buffer)
    assert len(started_from) == 1
    assert all(torch.equal(fresh[k], started_from[0][k]) for k in fresh)  # every head afresh
    assert all(not torch.equal(fresh[k], grown[k]) for k in fresh)
    assert metrics["reward_train_accuracy"] > 0.8
    assert [p for p in agent.model._reward.parameters()] == heads  # the same tensors
    assert not any(p in agent.optim.state for p in heads)  # no moments of the grown heads
    assert agent.reward_fits == 1  # not a round's fit: the next round's turn is head 1's


def test_rolling_fits_start_one_head_afresh_the_next_each_round_and_resume_the_turn(monkeypatch):
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.config = replace(
        agent.config,
        optim=replace(agent.config.optim, reward_fit_from="rolling", reward_epochs=50),
    )
    members = agent.config.model.reward_members
    started_from = _spy_fit_starts(agent, monkeypatch)
    for member in (0, 1):
        for _ in range(3):  # Adam moments for every head
            agent.update(buffer)
        grown = copy.deepcopy(agent.model._reward.state_dict())
        moments = {
            name: agent.optim.state[p]["exp_avg"].clone()
            for name, p in agent.model._reward.named_parameters()
        }
        fresh = _heads_the_next_reset_draws(agent, 11)
        metrics = agent.train_reward(buffer)
        start = started_from[-1]
        for k in grown:  # head `member` starts afresh, the others where they were
            assert torch.equal(start[k][member], fresh[k][member])
            others = [m for m in range(members) if m != member]
            assert torch.equal(start[k][others], grown[k][others])
            assert not torch.equal(grown[k][member], fresh[k][member])
        assert metrics["reward_train_accuracy"] > 0.8
        for name, p in agent.model._reward.named_parameters():
            exp_avg = agent.optim.state[p]["exp_avg"]
            assert not exp_avg[member].any()  # the fresh head's momentum is gone...
            assert torch.equal(exp_avg[others], moments[name][others])  # ...the others' kept
    resumed, _ = _agent_and_buffer(compile_update=False)
    resumed.config = agent.config
    resumed.load_state_dict(agent.state_dict())
    assert resumed.reward_fits == 2  # the next fit re-initialises head 2, as this run's would
    legacy = {k: v for k, v in agent.state_dict().items() if k != "reward_fits"}
    resumed.load_state_dict(legacy)
    assert resumed.reward_fits == 0


@pytest.mark.parametrize("between", ["joint", "fixed"])
def test_between_rounds_the_joint_update_trains_the_reward_heads_unless_fixed(between):
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.config = replace(
        agent.config, optim=replace(agent.config.optim, reward_between_rounds=between)
    )

    def heads_move() -> bool:
        before = copy.deepcopy(agent.model._reward.state_dict())
        encoder = copy.deepcopy(agent.model._encoder.state_dict())
        agent.update(buffer)
        after = agent.model._reward.state_dict()
        assert any(
            not torch.equal(encoder[k], v) for k, v in agent.model._encoder.state_dict().items()
        )
        return any(not torch.equal(before[k], after[k]) for k in before)

    assert heads_move() == (between == "joint")  # while planning
    agent.freeze_reward()  # the budget is spent: the BT term is back either way
    assert heads_move()


def test_refit_min_takes_the_lower_of_the_copy_and_the_live_reward_each_step():
    agent, buffer = _agent_and_buffer(compile_update=False)
    o = replace(agent.config.optim, reward_after_switch="refit_min")
    obs, actions = (
        torch.as_tensor(x) for x in buffer.sample_sequences(16, 3, np.random.default_rng(1))
    )

    def value_loss(reward_model=None, min_with_live=False):
        torch.manual_seed(0)  # the same policy noise in the target each time
        args = (agent.model, obs, actions, torch.tensor([0, 2]), o, 3)
        kwargs = {"reward_model": reward_model, "min_with_live": min_with_live}
        return agent_module.joint_loss(*args, **kwargs)[1][1]

    high, low = copy.deepcopy(agent.model), copy.deepcopy(agent.model)
    with torch.no_grad():  # a copy paying 1 everywhere, and one paying -1 everywhere
        high._reward.out.bias.fill_(20.0)
        low._reward.out.bias.fill_(-20.0)
    assert torch.allclose(value_loss(high, min_with_live=True), value_loss())  # the live one
    assert torch.allclose(value_loss(low, min_with_live=True), value_loss(low))  # the copy
    assert not torch.allclose(value_loss(high), value_loss())
    agent.config = replace(agent.config, optim=o)  # and `update` asks for it under 'refit_min'
    assert _given_while_planning_and_after_the_switch(agent, buffer, "min_with_live") == [
        True,
        True,
    ]


def _member_rewards(agent, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """The live reward members on the TD target's steps of sequences obs (H+1, B, D):
    (K_r, H * B), as `joint_loss` computes them."""
    with torch.no_grad():
        flat = torch.cat([agent.model.encode(obs[0])[None], agent.model.encode(obs[1:-1])])
        members = agent.model.reward(flat.reshape(-1, flat.shape[-1]), actions.reshape(-1, ACT))
    return members.float()


def _given_while_planning_and_after_the_switch(agent, buffer, name: str) -> list:
    """What `agent.update` passes `joint_loss` as `name` in one update before the budget switch
    and in one after it."""
    given = []

    def spy(*args, **kwargs):
        given.append(kwargs[name])
        return agent_module.joint_loss(*args, **kwargs)

    agent._joint_loss = spy
    agent.update(buffer)
    agent.freeze_reward()  # the switch
    agent.update(buffer)
    return given


def test_the_oracle_diagnostic_takes_the_td_reward_from_the_buffer_only_after_the_switch():
    agent, buffer = _agent_and_buffer(compile_update=False)
    buffer._oracle_rewards[:500] = np.arange(500) % 7  # true rewards the model cannot guess
    o = replace(agent.config.optim, reward_after_switch="oracle", oracle_reward_scale=0.5)
    agent.config = replace(agent.config, optim=o)
    obs, actions, true = buffer.sample_sequences_with_oracle(16, 3, np.random.default_rng(1))
    plain_obs, plain_actions = buffer.sample_sequences(16, 3, np.random.default_rng(1))
    # the same draws: a run that turns the diagnostic on samples what it would have
    assert np.array_equal(obs, plain_obs) and np.array_equal(actions, plain_actions)
    obs, actions, true = (torch.as_tensor(x) for x in (obs, actions, true))

    def value_loss(true_reward=None):
        torch.manual_seed(0)  # the same policy noise in the target each time
        args = (agent.model, obs, actions, torch.tensor([0, 2]), o, 3)
        return agent_module.joint_loss(*args, true_reward=true_reward)[1][1]

    live_reward = _member_rewards(agent, obs, actions).mean(0)  # given as "true": no change
    assert torch.allclose(value_loss(live_reward.view(3, 16)), value_loss())
    assert not torch.allclose(value_loss(true * 0.5), value_loss())

    given = _given_while_planning_and_after_the_switch(agent, buffer, "true_reward")
    assert given[0] is None  # planning: the learned reward
    assert given[1].shape == (3, o.batch_size) and given[1].max() > 0  # the buffer's, scaled
    assert set(given[1].flatten().tolist()) <= {0.5 * r for r in range(7)}


def test_reward_pessimism_lowers_the_td_reward_by_the_members_std_only_after_the_switch():
    agent, buffer = _agent_and_buffer(compile_update=False)
    o = replace(agent.config.optim, reward_pessimism=2.0)
    agent.config = replace(agent.config, optim=o)
    obs, actions = (
        torch.as_tensor(x) for x in buffer.sample_sequences(16, 3, np.random.default_rng(1))
    )

    def value_loss(**kwargs):
        torch.manual_seed(0)  # the same policy noise in the target each time
        args = (agent.model, obs, actions, torch.tensor([0, 2]), o, 3)
        return agent_module.joint_loss(*args, **kwargs)[1][1]

    members = _member_rewards(agent, obs, actions)
    spread = members.std(0)
    assert spread.min() > 0  # the members disagree, so the term moves every step's reward
    lowered = (members.mean(0) - 2.0 * spread).view(3, 16)
    assert torch.allclose(value_loss(pessimism=torch.tensor(2.0)), value_loss(true_reward=lowered))
    assert not torch.allclose(value_loss(pessimism=torch.tensor(2.0)), value_loss())

    given = _given_while_planning_and_after_the_switch(agent, buffer, "pessimism")
    assert given[0] is None and float(given[1]) == 2.0  # planning: the plain mean
    with pytest.raises(ConfigError, match="pessimism must be >= 0"):
        replace(agent.config, optim=replace(o, reward_pessimism=-1.0)).validate()
    with pytest.raises(ConfigError, match="pebble has none"):
        replace(agent.config, method="pebble").validate()
    with pytest.raises(ConfigError, match="oracle"):
        replace(agent.config, optim=replace(o, reward_after_switch="oracle")).validate()


def test_a_target_entropy_learns_alpha_towards_it_and_a_checkpoint_keeps_alpha():
    agent, buffer = _agent_and_buffer(compile_update=False)
    start = agent.log_alpha.item()
    entropy = [agent.update(buffer)["pi_entropy"] for _ in range(3)]
    assert agent.log_alpha.item() == start  # the default: TD-MPC2's fixed coefficient

    def alpha_after_updates(target: float) -> tuple[UBP2Agent, float]:
        agent, buffer = _agent_and_buffer(compile_update=False)
        o = replace(agent.config.optim, policy_target_entropy=target, policy_alpha_lr=0.1)
        agent.config = replace(agent.config, optim=o)
        for _ in range(3):
            agent.update(buffer)
        return agent, agent.log_alpha.exp().item()

    above, alpha_up = alpha_after_updates(max(entropy) + 5.0)
    _, alpha_down = alpha_after_updates(min(entropy) - 5.0)
    # entropy below the target: α grows (π is pushed to explore more); above it: α shrinks
    assert alpha_down < agent.config.optim.entropy_coef < alpha_up
    resumed, _ = _agent_and_buffer(compile_update=False)
    resumed.load_state_dict(above.state_dict())
    assert resumed.log_alpha.item() == above.log_alpha.item()
    assert resumed.alpha_optim.state_dict()["state"]  # Adam's moments come back too
    old = above.state_dict()
    del old["log_alpha"], old["alpha_optim"]  # a checkpoint from before the learned α
    resumed, _ = _agent_and_buffer(compile_update=False)
    resumed.load_state_dict(old)
    assert resumed.log_alpha.exp().item() == pytest.approx(agent.config.optim.entropy_coef)


def test_the_reward_fit_makes_at_most_reward_epochs_passes_and_reports_each():
    agent, buffer = _agent_and_buffer(compile_update=False)
    agent.config = replace(agent.config, optim=replace(agent.config.optim, reward_epochs=3))
    length = agent.config.query.segment_length
    for j in range(20):  # the same pairs answered the other way: 97% is out of reach
        pair = QueryPair(20 + j, Segment(j * 7, length), Segment(j * 7 + 3, length))
        agent.labels.add(pair, Answer(20 + j, Choice.SECOND if j % 3 else Choice.FIRST))
    passes = []
    fit = agent.train_reward(buffer, on_epoch=lambda epoch, accuracy: passes.append(epoch))
    assert passes == [1, 2, 3] and fit["reward_epochs"] == 3
    assert fit["reward_train_accuracy"] <= 0.5 + 1e-6


def test_state_novelty_is_about_one_on_average_and_largest_for_the_lone_state():
    clustered = torch.zeros(1, 9, 2) + 0.01 * torch.arange(9.0)[None, :, None]
    states = torch.cat([clustered, torch.tensor([[[5.0, 5.0]]])], dim=1)  # (H=1, B=10, D=2)
    novelty = agent_module.state_novelty(states, k=2)
    assert novelty.shape == (10,)
    assert novelty.mean().item() == pytest.approx(1.0)
    assert novelty.argmax().item() == 9 and novelty[9] > 5 * novelty[:9].max()


def test_the_novelty_term_enters_the_td_reward_with_its_weight_and_fades_with_the_budget():
    agent, buffer = _agent_and_buffer(compile_update=False)
    o = agent.config.optim
    obs, actions = (
        torch.as_tensor(x) for x in buffer.sample_sequences(16, 3, np.random.default_rng(1))
    )

    def value_loss(weight):
        torch.manual_seed(0)  # the same policy noise in the target each time
        args = (agent.model, obs, actions, torch.tensor([0, 2]), o, 3)
        return agent_module.joint_loss(*args, novelty_weight=weight)[1][1].item()

    assert value_loss(torch.tensor(0.0)) == pytest.approx(value_loss(None))
    # a weight so large that the novelty alone sets the TD error: w² · mean(ρ^t · novelty²)
    w = 1e3
    novelty = agent_module.state_novelty(obs[1:], o.novelty_k)
    steps = (o.consistency_rho ** torch.arange(3.0)).repeat_interleave(16)
    expected = w**2 * (steps * novelty.square()).mean().item()
    assert value_loss(torch.tensor(w)) == pytest.approx(expected, rel=0.01)
    # the agent passes β_n × the budget left, and nothing at all when the term is off
    assert agent._novelty_weight() is None
    agent.config = replace(agent.config, optim=replace(o, novelty_coef=0.5))
    assert agent._novelty_weight().item() == pytest.approx(0.5)
    agent.set_budget_left(0.4)
    assert agent._novelty_weight().item() == pytest.approx(0.2)
    agent.set_budget_left(0.0)
    assert agent._novelty_weight().item() == 0.0
    agent.update(buffer)  # the update runs with the term on


def test_pretraining_learns_the_value_from_the_novelty_alone_until_the_first_label():
    agent, buffer = _agent_and_buffer(compile_update=False)
    labels = agent.labels
    o = replace(agent.config.optim, novelty_coef=1.0, novelty_schedule="pretrain")
    agent.config = replace(agent.config, optim=o)
    obs, actions = (
        torch.as_tensor(x) for x in buffer.sample_sequences(16, 3, np.random.default_rng(1))
    )

    def value_loss(model, novelty_only):
        torch.manual_seed(0)
        args = (model, obs, actions, torch.tensor([0, 2]), o, 3)
        kwargs = {"novelty_weight": torch.tensor(1.0), "novelty_only": novelty_only}
        return agent_module.joint_loss(*args, **kwargs)[1][1].item()

    other_heads = copy.deepcopy(agent.model)
    with torch.no_grad():
        for name, p in other_heads.named_parameters():
            if "reward" in name:
                p.add_(torch.randn_like(p))
    # without the reward heads in the target, changing them changes nothing; with them it does
    assert value_loss(agent.model, True) == pytest.approx(value_loss(other_heads, True))
    assert value_loss(agent.model, False) != pytest.approx(value_loss(other_heads, False))
    # nor do they enter through the per-member targets' offsets
    o = replace(o, value_targets="per_member")
    assert value_loss(agent.model, True) == pytest.approx(value_loss(other_heads, True))
    o = replace(o, value_targets="shared")
    # the update passes β_n, not faded, and the novelty alone while no label is in; neither
    # (and no novelty computed) from the first label on
    calls = []
    real = agent._joint_loss
    agent._joint_loss = lambda *a, **k: calls.append(k) or real(*a, **k)
    agent.labels = type(labels)(agent.config.model.reward_members, 1)
    agent.set_budget_left(0.5)
    agent.update(buffer)
    assert agent.pretraining and calls[-1]["novelty_only"] is True
    assert calls[-1]["novelty_weight"].item() == pytest.approx(1.0)
    agent.labels = labels
    agent.update(buffer)
    assert not agent.pretraining and calls[-1]["novelty_only"] is False
    assert calls[-1]["novelty_weight"] is None


@pytest.mark.filterwarnings("ignore")
def test_the_compiled_reward_refit_fits_what_the_eager_one_does(monkeypatch):
    """Real runs re-fit the reward's full batches of pairs through one compiled graph (a
    round's last, smaller batch stays eager); the fitted heads and encoder must match."""

    def refit(compile_update: bool) -> tuple[UBP2Agent, dict, dict[str, int]]:
        agent, buffer = _agent_and_buffer(compile_update)
        length = agent.config.query.segment_length
        for j in range(20, 100):  # 100 labels: one full batch of 64 and one of 36 per pass
            pair = QueryPair(j, Segment(j * 4, length), Segment(j * 4 + 2, length))
            agent.labels.add(pair, Answer(j, Choice.FIRST if j % 3 else Choice.SECOND))
        calls = {"compiled": 0, "eager": 0}
        fit_loss, eager_loss = agent._fit_pair_loss, agent_module.labelled_pair_loss

        def counted(name, fn):
            def call(*args, **kwargs):
                calls[name] += 1
                return fn(*args, **kwargs)

            return call

        agent._fit_pair_loss = counted("compiled" if compile_update else "eager", fit_loss)
        monkeypatch.setattr(agent_module, "labelled_pair_loss", counted("eager", eager_loss))
        agent.config = replace(agent.config, optim=replace(agent.config.optim, reward_epochs=3))
        metrics = agent.train_reward(buffer)
        monkeypatch.setattr(agent_module, "labelled_pair_loss", eager_loss)
        return agent, metrics, calls

    eager, eager_metrics, eager_calls = refit(compile_update=False)
    compiled, metrics, calls = refit(compile_update=True)
    assert eager_calls == {"compiled": 0, "eager": 6}
    assert calls == {"compiled": 3, "eager": 3}  # the full batches compiled, the rest eager
    assert metrics["reward_epochs"] == eager_metrics["reward_epochs"] == 3
    assert metrics["reward_train_accuracy"] == pytest.approx(eager_metrics["reward_train_accuracy"])
    for part in ("_reward", "_encoder"):
        fitted = torch.cat([p.flatten() for p in getattr(compiled.model, part).parameters()])
        reference = torch.cat([p.flatten() for p in getattr(eager.model, part).parameters()])
        initial = torch.cat(
            [p.flatten() for p in getattr(_agent_and_buffer(False)[0].model, part).parameters()]
        )
        assert not torch.allclose(reference, initial)  # the re-fit moved it...
        assert torch.allclose(fitted, reference, rtol=1e-3, atol=1e-5)  # ...and both alike


def _distilled_agent() -> tuple[UBP2Agent, ReplayBuffer]:
    agent, buffer = _agent_and_buffer(compile_update=False)
    optim = replace(agent.config.optim, reward_learner="distilled", reward_epochs=200)
    config = replace(agent.config, optim=replace(optim, distil_steps=1000))
    fresh = UBP2Agent(OBS, ACT, config)  # with the raw-observation ensemble
    fresh.labels = agent.labels
    return fresh, buffer


def _step_rewards(agent: UBP2Agent, buffer: ReplayBuffer, model: WorldModel | None = None):
    """Every latent member's and raw member's reward on 400 buffer steps: (K_r, 400) each."""
    obs, actions = (torch.as_tensor(x[:, 0]) for x in buffer.segment_arrays(np.arange(400), 1))
    model = agent.model if model is None else model
    with torch.no_grad():
        return model.reward(model.encode(obs), actions), agent.raw_reward(obs, actions)


def test_distilled_the_raw_ensemble_learns_the_labels_and_the_latent_heads_follow_it():
    agent, buffer = _distilled_agent()
    latent_before, raw_before = _step_rewards(agent, buffer)
    metrics = agent.train_reward(buffer)
    latent, raw = _step_rewards(agent, buffer)
    assert metrics["reward_train_accuracy"] > 0.9  # the raw ensemble fitted the labels
    assert not torch.allclose(raw, raw_before)
    for k in range(agent.config.model.reward_members):  # member k follows raw member k
        assert torch.corrcoef(torch.stack([latent[k], raw[k]]))[0, 1] > 0.9
        assert torch.corrcoef(torch.stack([latent_before[k], raw[k]]))[0, 1] < 0.5
    # The joint update regresses the live heads on it instead of the BT term, and moves them.
    before = copy.deepcopy(agent.model._reward.state_dict())
    update = agent.update(buffer)
    assert np.isnan(update["reward_train_accuracy"])  # no labelled pair in the batch
    assert 0 < update["reward_loss"] < 0.1 * agent.config.model.reward_members
    assert any(not torch.equal(before[k], v) for k, v in agent.model._reward.state_dict().items())
    # After the switch the re-fit regresses a copy's fresh heads on it; the live ones stay.
    live = copy.deepcopy(agent.model.state_dict())
    agent.refit_frozen_reward(buffer)
    assert all(torch.equal(live[k], v) for k, v in agent.model.state_dict().items())
    copied, raw = _step_rewards(agent, buffer, agent.frozen_reward)
    assert all(
        torch.corrcoef(torch.stack([copied[k], raw[k]]))[0, 1] > 0.9 for k in range(len(raw))
    )
    # A checkpoint carries the raw ensemble and its optimiser.
    resumed, _ = _distilled_agent()
    resumed.load_state_dict(agent.state_dict())
    assert torch.equal(_step_rewards(resumed, buffer)[1], _step_rewards(agent, buffer)[1])
    assert (
        resumed.raw_optim.state_dict()["state"].keys()
        == agent.raw_optim.state_dict()["state"].keys()
    )


@pytest.mark.parametrize(
    "method, optim, message",
    [
        ("ubp2", {"reward_fit_from": "fresh"}, "leave --reward-fit-from"),
        ("ubp2", {"reward_between_rounds": "fixed"}, "--reward-between-rounds at their"),
        ("ubp2", {"distil_steps": 0}, "distil steps must be >= 1"),
        ("pebble", {"reward_after_switch": "follow"}, "already B-Pref's ensemble"),
    ],
)
def test_distilled_settings_that_do_not_go_together_are_refused(method, optim, message):
    config = AgentConfig()
    optim = replace(config.optim, reward_learner="distilled", **optim)
    with pytest.raises(ConfigError, match=message):
        replace(config, method=method, optim=optim).validate()
    with pytest.raises(ConfigError, match="reward learner"):
        replace(config, optim=replace(config.optim, reward_learner="raw")).validate()


def test_an_unknown_reward_fit_start_is_refused():
    config = AgentConfig()
    with pytest.raises(ConfigError, match="reward fit start"):
        replace(config, optim=replace(config.optim, reward_fit_from="scratch")).validate()
    with pytest.raises(ConfigError, match="reward fit at the switch"):
        replace(config, optim=replace(config.optim, reward_fit_at_switch="new")).validate()
    fresh_at_switch = replace(config.optim, reward_fit_at_switch="fresh")
    replace(config, optim=fresh_at_switch).validate()
    with pytest.raises(ConfigError, match="its own ensemble"):
        replace(
            config, method="pebble", optim=replace(fresh_at_switch, reward_after_switch="follow")
        ).validate()
    with pytest.raises(ConfigError, match="--reward-fit-at-switch"):
        replace(config, optim=replace(fresh_at_switch, reward_learner="distilled")).validate()
