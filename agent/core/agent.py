"""The UBP2 agent: acting (optimistic planning, or the policy once the budget is spent),
the joint world-model update, reward learning from labelled pairs and query selection.

Knows nothing about HTTP, files or the command line.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from agent.core import queries
from agent.core.bonus import NO_BONUS, Betas, BonusTuner
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig, OptimConfig, native_bf16
from agent.core.planner import OptimisticMPPI
from agent.core.raw_reward import RewardEnsemble, fit_reward_ensemble
from agent.core.reward_learning import LabelledPairs, bradley_terry_loss
from agent.core.uncertainty import knn_state_entropy, member_std
from agent.core.world_model import WorldModel
from agent.preferences import QueryPair

log = logging.getLogger(__name__)

REWARD_FIT_BATCH = 64
"""Labelled pairs per step of the reward re-fit (`UBP2Agent.train_reward`)."""
DISTIL_BATCH = 1024
"""Buffer steps per step of the latent heads' regression on the raw-observation ensemble."""


def autocast(enabled: bool):
    """bf16 autocast on CPU, or nothing."""
    return torch.autocast("cpu", dtype=torch.bfloat16) if enabled else contextlib.nullcontext()


class RunningScale:
    """Running 5–95 percentile range of Q, to make the policy loss scale-free (TD-MPC2)."""

    def __init__(self, tau: float = 0.01) -> None:
        self.value = 1.0
        self.tau = tau
        self.initialised = False

    def update(self, q: torch.Tensor) -> None:
        q = q.detach().float().flatten()
        spread = (torch.quantile(q, 0.95) - torch.quantile(q, 0.05)).item()
        spread = max(spread, 1.0)
        self.value = (
            spread if not self.initialised else self.value + self.tau * (spread - self.value)
        )
        self.initialised = True


def segment_member_logits(
    model: WorldModel, obs: torch.Tensor, actions: torch.Tensor, detach_latent: bool = False
) -> torch.Tensor:
    """Segments obs (M, T, D), actions (M, T, A) -> every reward member's pre-tanh output
    at every step (K_r, M, T)."""
    m, t, _ = obs.shape
    with torch.no_grad() if detach_latent else contextlib.nullcontext():
        z = model.encode(obs.reshape(m * t, -1))
    return model.reward_logits(z, actions.reshape(m * t, -1)).float().view(-1, m, t)


def segment_member_returns(
    model: WorldModel, obs: torch.Tensor, actions: torch.Tensor, detach_latent: bool = False
) -> torch.Tensor:
    """Segments obs (M, T, D), actions (M, T, A) -> every reward member's return (K_r, M)."""
    return torch.tanh(segment_member_logits(model, obs, actions, detach_latent)).sum(dim=-1)


def labelled_pair_loss(
    model: WorldModel,
    obs: torch.Tensor,
    actions: torch.Tensor,
    target: torch.Tensor,
    counts: torch.Tensor,
    logit_penalty: float,
    detach_latent: bool = False,
    label_noise: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The reward members' loss on labelled pairs (obs (2M, T, D): first segments, then
    second): Bradley–Terry plus `logit_penalty` × the mean square of the pre-tanh outputs on
    the pairs' steps, both summed over members; `label_noise` as in `bradley_terry_loss`.
    Returns the loss and the member returns (K_r, 2M)."""
    logits = segment_member_logits(model, obs, actions, detach_latent)
    returns = torch.tanh(logits).sum(dim=-1)
    loss = preference_loss(returns, target, counts, label_noise)
    if logit_penalty > 0:
        loss = loss + logit_penalty * logits.square().mean(dim=(1, 2)).sum()
    return loss, returns


def preference_loss(
    returns: torch.Tensor, target: torch.Tensor, counts: torch.Tensor, label_noise: float = 0.0
):
    """BT loss of member returns (K_r, 2M): the first M segments against the last M."""
    m = returns.shape[1] // 2
    return bradley_terry_loss(returns[:, :m], returns[:, m:], target, counts, label_noise)


def preference_accuracy(returns: torch.Tensor, target: torch.Tensor) -> float:
    """Share of (member, decided pair) where the member prefers the labelled segment."""
    m = returns.shape[1] // 2
    predicted_second = (returns[:, m:] > returns[:, :m]).float()
    decided = target != 0.5
    if not decided.any():
        return 1.0
    return (predicted_second[:, decided] == target[decided]).float().mean().item()


def joint_loss(
    model: WorldModel,
    obs: torch.Tensor,
    actions: torch.Tensor,
    pick: torch.Tensor,
    o: OptimConfig,
    dynamics_members: int,
    pair_obs: torch.Tensor | None = None,
    pair_actions: torch.Tensor | None = None,
    target: torch.Tensor | None = None,
    counts: torch.Tensor | None = None,
    reward_model: WorldModel | None = None,
    novelty_weight: torch.Tensor | None = None,
    true_reward: torch.Tensor | None = None,
    novelty_only: bool = False,
    pessimism: torch.Tensor | None = None,
    min_with_live: bool = False,
    reward_targets: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The world model's joint loss on sequences obs (H+1, B, D), actions (H, B, A): latent
    consistency of every dynamics member, TD of every Q member on the ensemble-mean predicted
    reward (target: min of the two target members `pick`; plus each member's offset with
    `value_targets="per_member"`), and the BT loss on labelled pairs
    when given. `reward_model` (encoder and reward heads frozen at the budget switch), when
    given, gives the TD target's reward from the observations instead of the live model; with
    `min_with_live`, each step's reward is the lower of its and the live model's (member means).
    `novelty_weight` (a 0-dim tensor, so a compiled graph takes every value), when given, adds
    that times each step's state novelty to the TD target's reward (`state_novelty`);
    `novelty_only` makes that the whole reward (pre-training, before any label).
    `pessimism` (a 0-dim tensor), when given, subtracts that times the reward members' std
    from their mean (after the budget switch, `reward_pessimism`).
    `true_reward` (H, B), when given, is the TD target's reward instead of any model's (the
    oracle-reward diagnostic). `reward_targets` (K_r, H * B), when given, is what every reward
    member is regressed on at the sequences' first H steps (mean square, summed over members;
    `reward_learner='distilled'`), in place of the BT term. Returns the total, its parts (3,),
    the rolled-out latents (H+1, B, L) and the pairs' member returns, both detached. A pure
    function of tensors, so it can be compiled."""
    horizon, batch = actions.shape[0], obs.shape[1]
    with torch.no_grad():
        next_z = model.encode(obs[1:].reshape(-1, obs.shape[-1])).view(horizon, batch, -1)
    z0 = model.encode(obs[0])
    members = z0.expand(dynamics_members, *z0.shape)
    consistency = torch.zeros(())
    rolled = [z0]
    for t in range(horizon):
        members = model.next(members, actions[t])
        consistency = consistency + o.consistency_rho**t * F.mse_loss(
            members.float(), next_z[t].float().expand_as(members)
        )
        rolled.append(members.mean(0))
    zs = torch.stack(rolled)  # (H + 1, B, L)
    with torch.no_grad():
        flat_a = actions.reshape(-1, actions.shape[-1])
        live_rewards = None
        if reward_model is None or min_with_live:
            encoded = torch.cat([z0.detach()[None], next_z[:-1]])  # (H, B, L)
            live_rewards = model.reward(encoded.reshape(-1, encoded.shape[-1]), flat_a).float()
        if reward_model is None:
            member_rewards = live_rewards
        else:
            frozen_z = reward_model.encode(obs[:-1].reshape(-1, obs.shape[-1]))
            member_rewards = reward_model.reward(frozen_z, flat_a).float()
        reward = member_rewards.mean(0) if true_reward is None else true_reward.reshape(-1)
        if min_with_live and reward_model is not None and true_reward is None:
            reward = torch.minimum(reward, live_rewards.mean(0))
        if pessimism is not None:
            reward = reward - pessimism * member_std(member_rewards)
        if novelty_only:
            reward = torch.zeros_like(reward)
        if novelty_weight is not None:
            reward = reward + novelty_weight * state_novelty(obs[1:], o.novelty_k)
        flat_next = next_z.reshape(-1, next_z.shape[-1])
        next_q = model.Q(flat_next, model.pi(flat_next)[0], target=True).float()
        td_target = reward + o.discount * next_q[pick].min(0).values  # (H * B,)
        if o.value_targets == "per_member" and not novelty_only:  # (K_q, H * B); same mean
            td_target = td_target + member_value_offsets(member_rewards, next_q, o.discount)
    q = model.Q(zs[:-1].reshape(-1, zs.shape[-1]), flat_a).float()  # (K_q, H * B)
    weights = (o.consistency_rho ** torch.arange(horizon, dtype=torch.float32)).repeat_interleave(
        batch
    )
    value_loss = ((q - td_target).square() * weights).mean()
    total = o.consistency_coef * consistency + o.value_coef * value_loss
    reward_loss, returns = torch.zeros(()), None
    if reward_targets is not None:
        encoded = torch.cat([z0[None], next_z[:-1]]).reshape(-1, z0.shape[-1])  # z0 with grad
        predicted = model.reward(encoded, flat_a).float()
        reward_loss = (predicted - reward_targets).square().mean(dim=1).sum()
        total = total + o.reward_coef * reward_loss
    elif pair_obs is not None:
        reward_loss, returns = labelled_pair_loss(
            model,
            pair_obs,
            pair_actions,
            target,
            counts,
            o.reward_logit_penalty,
            label_noise=o.reward_label_noise,
        )
        total = total + o.reward_coef * reward_loss
        returns = returns.detach()
    parts = torch.stack([consistency, value_loss, reward_loss]).detach().float()
    return total, parts, zs.detach(), returns


def state_novelty(next_obs: torch.Tensor, k: int) -> torch.Tensor:
    """Next observations (H, B, D) -> each one's k-NN distance among them, over the batch mean
    (H * B,): about 1 on average, more in rarely visited regions of the batch's states."""
    flat = next_obs.reshape(-1, next_obs.shape[-1]).float()
    distance = knn_state_entropy(flat, flat, k)
    return distance / distance.mean().clamp_min(1e-8)


def member_value_offsets(
    member_rewards: torch.Tensor, next_q: torch.Tensor, discount: float
) -> torch.Tensor:
    """Per-member TD target offsets (K_q, N) from rewards (K_r, N) and target values (K_q, N):
    Q member k takes reward member k mod K_r's deviation from the mean of the members so
    chosen, plus γ times its own target's deviation from the target mean. Each sums to zero
    over Q members, so the mean target is the shared one, while a member's value accumulates
    Σ γᵗ of its reward member's deviation along the data: the members disagree about the long
    run where the reward members do."""
    chosen = member_rewards[torch.arange(next_q.shape[0]) % member_rewards.shape[0]]
    return (chosen - chosen.mean(0)) + discount * (next_q - next_q.mean(0))


def policy_terms(
    model: WorldModel, z: torch.Tensor, pick: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """For latents z (N, L): log π(a|z) of a fresh policy action and the mean of the Q members
    `pick` at it, both (N,) in fp32 (the policy loss is formed from them eagerly)."""
    action, log_prob, _ = model.pi(z)
    q = model.Q(z, action).float()
    return log_prob.float(), q[pick].mean(0)


class UBP2Agent:
    def __init__(self, obs_dim: int, action_dim: int, config: AgentConfig) -> None:
        self.config = config
        self.action_dim = action_dim
        seed = config.run.seed
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.model = WorldModel(obs_dim, action_dim, config.model)
        groups = self.model.parameter_groups()
        self._model_params = groups["model"]
        # Fused Adam: one kernel per step instead of several ops per tensor (about 6 % of the
        # update on CPU, docs/benchmarks.md).
        self.optim = torch.optim.Adam(groups["model"], lr=config.optim.lr, fused=True)
        self.pi_optim = torch.optim.Adam(groups["policy"], lr=config.optim.lr, eps=1e-5, fused=True)
        # π's entropy coefficient α: fixed (TD-MPC2), or learned with a target entropy (SAC).
        start = math.log(max(config.optim.entropy_coef, 1e-12))
        self.log_alpha = torch.tensor(start, requires_grad=True)
        self.alpha_optim = torch.optim.Adam([self.log_alpha], lr=config.optim.policy_alpha_lr)
        # The planner runs forward passes only: give it a bf16 copy of the model (native bf16
        # kernels, no autocast casts), refreshed from the fp32 weights before each plan.
        self.plan_model = self.model
        if config.model.bf16 and not native_bf16():
            log.warning(
                "bf16 on a CPU without bf16 matrix units: expect several times slower "
                "steps than fp32 (--no-bf16)"
            )
        if config.model.bf16:
            self.plan_model = copy.deepcopy(self.model).to(torch.bfloat16).requires_grad_(False)
        self._plan_model_stale = False
        self.planner = OptimisticMPPI(
            self.plan_model, config.planner, config.optim.discount, config.planner.compile
        )
        self.tuner = BonusTuner(config.bonus)
        self.labels = LabelledPairs(config.model.reward_members, seed + 1)
        self.q_scale = RunningScale()
        self.last_betas = self.tuner.betas()
        self.raw_reward: RewardEnsemble | None = None
        """With `reward_learner='distilled'`: B-Pref's reward ensemble on (s, a), which learns
        from the labels; the latent heads are regressed on it."""
        if config.optim.reward_learner == "distilled":
            b = config.baseline
            self.raw_reward = RewardEnsemble(
                config.model.reward_members,
                obs_dim,
                action_dim,
                b.reward_hidden_dim,
                b.reward_layers,
            )
            self.raw_optim = torch.optim.Adam(self.raw_reward.parameters(), lr=b.reward_lr)
        self.reward_fits = 0
        """Rounds' fits so far (`train_reward`); with `reward_fit_from='rolling'` the next one
        re-initialises head `reward_fits mod K_r`."""
        self.frozen_reward: WorldModel | None = None
        """With `reward_after_switch='frozen'`: the encoder and reward heads as they were at
        the budget switch (`freeze_reward`); with 'refit': the latest `refit_frozen_reward`.
        For the TD target and `reward_accuracy`."""
        self.switched = False
        """Whether the budget is spent (`freeze_reward` sets it): from then on the TD target's
        reward is lowered by `reward_pessimism` times the members' std."""
        self.oracle_reward = False
        """With `reward_after_switch='oracle'`, from the switch on: the TD target's reward is
        the buffer's true reward (a diagnostic upper bound; `freeze_reward` sets it)."""
        # The update's forward and backward are compiled as two graphs (fixed shapes: one for
        # each pair-batch size seen, at most 17); 1.15-1.4x faster on CPU (docs/benchmarks.md).
        compiled = config.optim.compile
        self._joint_loss = torch.compile(joint_loss, dynamic=False) if compiled else joint_loss
        self._policy_terms = (
            torch.compile(policy_terms, dynamic=False) if compiled else policy_terms
        )
        # The reward re-fit's full batches (`REWARD_FIT_BATCH` pairs) run one compiled graph,
        # forward and backward; a round's last, smaller batch stays eager (its size changes
        # with every label, and a graph per size would be compiled for one pass each).
        self._fit_pair_loss = (
            torch.compile(labelled_pair_loss, dynamic=False) if compiled else labelled_pair_loss
        )

    # --- acting -------------------------------------------------------------------------
    def _sync_plan_model(self) -> None:
        if self._plan_model_stale and self.plan_model is not self.model:
            with torch.no_grad():
                torch._foreach_copy_(
                    list(self.plan_model.parameters()), list(self.model.parameters())
                )
        self._plan_model_stale = False

    def plan(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """Optimistic MPC action; also feeds the β tuner when exploring."""
        self._sync_plan_model()
        self.last_betas = self.tuner.betas()
        action, stats = self.planner.plan(obs, self.last_betas, explore=explore)
        if explore:
            self.tuner.observe(stats)
        return action

    def set_budget_left(self, fraction: float) -> None:
        """The trainer's news of the preference budget: the fraction not yet asked."""
        self.tuner.set_budget_left(fraction)
        self.last_betas = self.tuner.betas()

    @property
    def pretraining(self) -> bool:
        """Whether the novelty term is the TD target's only reward now: with
        `novelty_schedule='pretrain'`, until the first label arrives (a resumed run with labels
        is past it)."""
        o = self.config.optim
        return o.novelty_schedule == "pretrain" and o.novelty_coef > 0 and len(self.labels) == 0

    def _novelty_weight(self) -> torch.Tensor | None:
        """The novelty term's weight as a tensor, None (no novelty computed) when it is off:
        β_n × the budget left (the tuner's, which the trainer sets), or with
        `novelty_schedule='pretrain'` β_n while pre-training and off from the first label."""
        o = self.config.optim
        if o.novelty_schedule == "pretrain":
            return torch.tensor(o.novelty_coef) if self.pretraining else None
        return torch.tensor(o.novelty_coef * self.tuner.budget_left) if o.novelty_coef > 0 else None

    def _pessimism(self) -> torch.Tensor | None:
        """κ_p as a tensor from the switch on, None (the plain mean) before it or when 0."""
        kappa = self.config.optim.reward_pessimism
        return torch.tensor(kappa) if self.switched and kappa > 0 else None

    def freeze_reward(self) -> None:
        """The trainer's news that the budget is spent (also after resuming past it): with
        `reward_after_switch='frozen'`, keep the reward from now on as it is now; with
        'oracle', learn the value from the true reward from now on."""
        after = self.config.optim.reward_after_switch
        if after == "frozen" and self.frozen_reward is None:
            self.frozen_reward = copy.deepcopy(self.model).requires_grad_(False)
        self.oracle_reward = after == "oracle"
        self.switched = True

    def eval_action(self, obs: np.ndarray, planning: bool) -> np.ndarray:
        """What evaluation episodes do: plan with every β = 0 and no noise while the agent
        plans, act with π (no noise) once it has switched."""
        if not planning:
            return self.policy_action(obs, explore=False)
        self._sync_plan_model()
        return self.planner.plan(obs, NO_BONUS, explore=False)[0]

    @torch.no_grad()
    def policy_action(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        with autocast(self.config.model.bf16):
            z = self.model.encode(torch.as_tensor(obs, dtype=torch.float32)[None])
            action = self.model.pi(z, deterministic=not explore)[0][0]
        return action.float().numpy().astype(np.float64)

    def start_episode(self) -> None:
        self.planner.reset()

    # --- learning -----------------------------------------------------------------------
    def _pair_tensors(
        self, buffer: ReplayBuffer, idx: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Labelled pairs `idx` as (obs (2M, T, D), actions (2M, T, A), targets (M,), bootstrap
        counts (K_r, M)); the first M segments are the pairs' first segments."""
        first, second, targets, counts = self.labels.arrays()
        starts = np.concatenate([first[idx], second[idx]])
        obs, actions = buffer.segment_arrays(starts, self.labels.length)
        return (
            torch.as_tensor(obs),
            torch.as_tensor(actions),
            torch.as_tensor(targets[idx]),
            torch.as_tensor(counts[:, idx]),
        )

    def _pair_loss(
        self, buffer: ReplayBuffer, idx: np.ndarray, detach_latent: bool, model: WorldModel
    ) -> tuple[torch.Tensor, float]:
        obs, actions, target, counts = self._pair_tensors(buffer, idx)
        # The compiled graph is the live model's; a copy (`refit_frozen_reward`) runs eager.
        compiled = len(idx) == REWARD_FIT_BATCH and model is self.model
        loss_fn = self._fit_pair_loss if compiled else labelled_pair_loss
        loss, returns = loss_fn(
            model,
            obs,
            actions,
            target,
            counts,
            self.config.optim.reward_logit_penalty,
            detach_latent,
            self.config.optim.reward_label_noise,
        )
        return loss, preference_accuracy(returns.detach(), target)

    def update(self, buffer: ReplayBuffer) -> dict[str, float]:
        """One joint update of the world model and one of the policy. Returns detached metrics."""
        c, o = self.config, self.config.optim
        horizon = c.planner.horizon
        true_reward = None
        if self.oracle_reward:  # the diagnostic: the same draws, and the steps' true rewards
            obs_np, act_np, true_np = buffer.sample_sequences_with_oracle(
                o.batch_size, horizon, self.rng
            )
            true_reward = torch.as_tensor(true_np * o.oracle_reward_scale)
        else:
            obs_np, act_np = buffer.sample_sequences(o.batch_size, horizon, self.rng)
        pairs, reward_targets = (), None
        if self.raw_reward is not None:
            if len(self.labels):  # the ensemble has been fitted
                with torch.no_grad():
                    d, a = obs_np.shape[-1], act_np.shape[-1]
                    reward_targets = self.raw_reward(
                        torch.as_tensor(obs_np[:-1].reshape(-1, d)),
                        torch.as_tensor(act_np.reshape(-1, a)),
                    )
        elif len(self.labels) and (self.switched or o.reward_between_rounds == "joint"):
            idx = self.rng.integers(len(self.labels), size=min(o.pair_batch, len(self.labels)))
            pairs = self._pair_tensors(buffer, idx)
        pick = torch.randperm(c.model.value_members)[:2]  # the two target-Q members of the TD
        with autocast(c.model.bf16):
            total, parts, zs, returns = self._joint_loss(
                self.model,
                torch.as_tensor(obs_np),
                torch.as_tensor(act_np),
                pick,
                o,
                c.model.dynamics_members,
                *pairs,
                reward_model=self.frozen_reward,
                novelty_weight=self._novelty_weight(),
                true_reward=true_reward,
                novelty_only=self.pretraining,
                pessimism=self._pessimism(),
                min_with_live=o.reward_after_switch == "refit_min",
                reward_targets=reward_targets,
            )
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self._model_params, o.grad_clip)
        self.optim.step()
        pi_loss, entropy = self._update_policy(zs, horizon)
        self.model.update_targets(o.tau)
        self._plan_model_stale = True
        consistency, value_loss, reward_loss = parts.tolist()
        return {
            "consistency_loss": consistency,
            "value_loss": value_loss,
            "reward_loss": reward_loss,
            "reward_train_accuracy": preference_accuracy(returns, pairs[2])
            if pairs
            else float("nan"),
            "pi_loss": pi_loss,
            "pi_entropy": entropy,
            "grad_norm": float(grad_norm),
        }

    def _update_policy(self, zs: torch.Tensor, horizon: int) -> tuple[float, float]:
        o = self.config.optim
        pick = torch.randperm(self.config.model.value_members)[:2]
        with autocast(self.config.model.bf16):
            log_prob, q = self._policy_terms(self.model, zs.reshape(-1, zs.shape[-1]), pick)
        self.q_scale.update(q)
        weights = (
            o.consistency_rho ** torch.arange(horizon + 1, dtype=torch.float32)
        ).repeat_interleave(zs.shape[1])
        learned = o.policy_target_entropy is not None
        alpha = self.log_alpha.detach().exp() if learned else o.entropy_coef
        loss = ((alpha * log_prob - q / self.q_scale.value) * weights).mean()
        self.pi_optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.pi_optim.param_groups[0]["params"], o.grad_clip)
        self.pi_optim.step()
        if learned:
            entropy_gap = -log_prob.detach().float().mean() - o.policy_target_entropy
            alpha_loss = self.log_alpha.exp() * entropy_gap
            self.alpha_optim.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_optim.step()
        for p in self._model_params:
            p.grad = None  # Q received gradients through the policy loss; they are not used
        return loss.item(), -log_prob.detach().mean().item()

    def train_reward(
        self, buffer: ReplayBuffer, on_epoch: Callable[[int, float], None] | None = None
    ) -> dict[str, float]:
        """Fit the reward ensemble to all labels until 97% accuracy or `reward_epochs` passes.

        With `reward_trains_encoder` the encoder learns from the labels too (the joint update
        keeps it consistent with the dynamics afterwards); otherwise only the reward heads move.
        `on_epoch(epoch, training accuracy)` is called after each pass (for measurements).
        With `reward_fit_from='fresh'` the heads start afresh, their Adam state cleared; with
        'rolling' one head does, the next one each fit, its first Adam moment cleared.
        With `reward_learner='distilled'` the raw-observation ensemble is fitted instead and
        fresh heads are regressed on it (`_distil`).
        """
        if self.raw_reward is not None:
            metrics = self._fit_raw(buffer)
            self._reset_live_heads()
            metrics |= self._distil(self.model, buffer)
            self._plan_model_stale = True
            return metrics
        if self.config.optim.reward_fit_from == "fresh":
            self._reset_live_heads()
        elif self.config.optim.reward_fit_from == "rolling":
            self._reset_live_head(self.reward_fits % self.config.model.reward_members)
        self.reward_fits += 1
        return self._fit_live(buffer, on_epoch)

    def refit_live_reward(self, buffer: ReplayBuffer) -> dict[str, float]:
        """With `reward_fit_at_switch='fresh'`, at the budget switch: fresh live reward heads
        (Adam state cleared) fitted on every label as a 'fresh' round's fit is. It is not a
        round's fit, so a 'rolling' turn stays where it was."""
        self._reset_live_heads()
        return self._fit_live(buffer)

    def _fit_live(
        self, buffer: ReplayBuffer, on_epoch: Callable[[int, float], None] | None = None
    ) -> dict[str, float]:
        """The live model's passes over all labels (`_fit_labels`); the planner's copy is stale."""
        metrics = self._fit_labels(
            self.model, buffer, self.config.optim.reward_trains_encoder, on_epoch
        )
        self._plan_model_stale = True
        return metrics

    def refit_frozen_reward(self, buffer: ReplayBuffer) -> dict[str, float]:
        """With `reward_after_switch='refit'`: the TD target's reward from now on is a copy of
        the model with fresh reward heads fitted on every label, on the copy's encoder as it is
        now (heads only), as `train_reward` fits ('refit_min': the lower of it and the live
        heads' reward, step by step)."""
        fitted = copy.deepcopy(self.model)
        fitted.reset_reward()
        if self.raw_reward is not None:
            metrics = self._distil(fitted, buffer)
        else:
            metrics = self._fit_labels(fitted, buffer, trains_encoder=False)
        self.frozen_reward = fitted.requires_grad_(False)
        return metrics

    def _reset_live_heads(self) -> None:
        """Fresh live reward heads, their Adam state cleared."""
        self.model.reset_reward()
        for p in self.model._reward.parameters():
            self.optim.state.pop(p, None)

    def _reset_live_head(self, member: int) -> None:
        """A fresh live reward head `member`. Its first Adam moment is cleared and its second
        kept (the optimiser's step count is shared by every head), so its first joint updates
        start from rest at the step size its gradients had."""
        self.model.reset_reward(member)
        for p in self.model._reward.parameters():
            if p in self.optim.state:
                self.optim.state[p]["exp_avg"][member].zero_()

    def _fit_raw(self, buffer: ReplayBuffer) -> dict[str, float]:
        """The raw-observation ensemble's passes over all labels, as the baselines fit theirs."""
        b = self.config.baseline
        return fit_reward_ensemble(
            self.raw_reward,
            self.raw_optim,
            self.labels,
            buffer,
            self.config.optim.reward_epochs,
            b.reward_batch,
            self.rng,
        )

    def _distil(self, model: WorldModel, buffer: ReplayBuffer) -> dict[str, float]:
        """Regress `model`'s reward heads (encoder fixed), member k on the raw-observation
        ensemble's member k, over `distil_steps` batches of random buffer steps."""
        optim = torch.optim.Adam(model._reward.parameters(), lr=self.config.optim.lr)
        loss = torch.zeros(())
        for _ in range(self.config.optim.distil_steps):
            idx = self.rng.integers(0, buffer.size, DISTIL_BATCH)
            obs, actions = (torch.as_tensor(x[:, 0]) for x in buffer.segment_arrays(idx, 1))
            with torch.no_grad():
                target = self.raw_reward(obs, actions)
            with autocast(self.config.model.bf16):
                with torch.no_grad():
                    z = model.encode(obs)
                predicted = model.reward(z, actions).float()
            loss = (predicted - target).square().mean(dim=1).sum()
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
        return {"distil_loss": loss.item()}

    def _fit_labels(
        self,
        model: WorldModel,
        buffer: ReplayBuffer,
        trains_encoder: bool,
        on_epoch: Callable[[int, float], None] | None = None,
    ) -> dict[str, float]:
        """Passes of `model`'s reward heads (and encoder if `trains_encoder`) over all labels,
        until 97% training accuracy or `reward_epochs` passes."""
        o = self.config.optim
        n = len(self.labels)
        if n == 0:
            return {"reward_epochs": 0, "reward_train_accuracy": float("nan")}
        params = list(model._reward.parameters())
        if trains_encoder:
            params += list(model._encoder.parameters())
        optim = torch.optim.Adam(params, lr=o.lr)
        accuracy, epochs = 0.0, 0
        for epochs in range(1, o.reward_epochs + 1):
            order = self.rng.permutation(n)
            correct = []
            for begin in range(0, n, REWARD_FIT_BATCH):
                idx = order[begin : begin + REWARD_FIT_BATCH]
                with autocast(self.config.model.bf16):
                    loss, acc = self._pair_loss(
                        buffer, idx, detach_latent=not trains_encoder, model=model
                    )
                optim.zero_grad(set_to_none=True)
                loss.backward()
                optim.step()
                correct.append(acc * len(idx))
            accuracy = sum(correct) / n
            if on_epoch is not None:
                on_epoch(epochs, accuracy)
            if accuracy > 0.97:
                break
        return {"reward_epochs": epochs, "reward_train_accuracy": accuracy}

    @torch.no_grad()
    def segment_returns(
        self, buffer: ReplayBuffer, starts: np.ndarray, length: int
    ) -> torch.Tensor:
        """Predicted return of each member for segments at `starts`: (K_r, M), from the
        frozen reward once there is one."""
        model = self.model if self.frozen_reward is None else self.frozen_reward
        out = []
        for begin in range(0, len(starts), 512):
            obs, actions = buffer.segment_arrays(starts[begin : begin + 512], length)
            with autocast(self.config.model.bf16):
                out.append(
                    segment_member_returns(model, torch.as_tensor(obs), torch.as_tensor(actions))
                )
        return torch.cat(out, dim=1) if out else torch.zeros(self.config.model.reward_members, 0)

    def select_queries(
        self, buffer: ReplayBuffer, count: int, first_query_id: int, since: int = 0
    ) -> list[QueryPair]:
        """Draw candidate pairs from the buffer (from transition `since` on) and keep the
        global top `count`."""
        q = self.config.query
        return queries.propose_queries(
            buffer, self._returns_of(buffer), q.method, count, q, first_query_id, self.rng, since
        )

    def _returns_of(self, buffer: ReplayBuffer):
        return lambda starts, length: self.segment_returns(buffer, starts, length)

    def pair_disagreement(self, buffer: ReplayBuffer, pairs: Sequence[QueryPair]) -> np.ndarray:
        """Std over reward members of P(σ¹ ≻ σ⁰) for `pairs` under the current reward model."""
        return queries.pair_disagreement(self._returns_of(buffer), pairs)

    def reward_accuracy(
        self, buffer: ReplayBuffer, first: np.ndarray, second: np.ndarray, length: int
    ) -> float:
        """Agreement of the ensemble-mean reward with the true reward on pairs (ties excluded)."""
        return queries.reward_accuracy(buffer, self._returns_of(buffer), first, second, length)

    # --- checkpoints --------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optim": self.optim.state_dict(),
            "pi_optim": self.pi_optim.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "alpha_optim": self.alpha_optim.state_dict(),
            "tuner": self.tuner.state_dict(),
            "labels": self.labels.state_dict(),
            "q_scale": (self.q_scale.value, self.q_scale.initialised),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "frozen_reward": None
            if self.frozen_reward is None
            else self.frozen_reward.state_dict(),
            "reward_fits": self.reward_fits,
            "raw_reward": None
            if self.raw_reward is None
            else (self.raw_reward.state_dict(), self.raw_optim.state_dict()),
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self._plan_model_stale = True
        for optim, key in ((self.optim, "optim"), (self.pi_optim, "pi_optim")):
            optim.load_state_dict(state[key])
            for group in optim.param_groups:
                group["fused"] = True  # checkpoints from before the fused optimisers say None
        if "log_alpha" in state:  # checkpoints from before the learned α start at entropy_coef
            with torch.no_grad():
                self.log_alpha.copy_(state["log_alpha"])
            self.alpha_optim.load_state_dict(state["alpha_optim"])
        self.tuner.load_state_dict(state["tuner"])
        self.labels.load_state_dict(state["labels"])
        self.q_scale.value, self.q_scale.initialised = state["q_scale"]
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.reward_fits = state.get("reward_fits", 0)  # checkpoints before it: from head 0
        self.frozen_reward = None
        if state.get("frozen_reward") is not None:  # checkpoints before it have no such key
            self.frozen_reward = copy.deepcopy(self.model).requires_grad_(False)
            self.frozen_reward.load_state_dict(state["frozen_reward"])
        if self.raw_reward is not None and state.get("raw_reward") is not None:
            weights, optim = state["raw_reward"]  # a branch of a run without one starts afresh
            self.raw_reward.load_state_dict(weights)
            self.raw_optim.load_state_dict(optim)

    @property
    def betas(self) -> Betas:
        return self.last_betas
