"""Every setting of the UBP2 agent, one frozen dataclass per component, a docstring per field.

Step units are named in each field: *agent steps* are decisions, *environment steps* are
simulator steps (agent steps × action repeat). CPU defaults were chosen from measurements
(docs/benchmarks.md): SiLU instead of Mish, latent 64 and MLP 192, 4 MPPI iterations, batch 128, a
bf16 planning copy (on CPUs with bf16 matrix units) with a compiled planning step.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

from agent.errors import ConfigError, unknown_choice


@functools.cache
def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (Intel AMX or AVX512-BF16): the default
    of `ModelConfig.bf16`. Without, PyTorch emulates bf16 matmuls, and they run far slower than
    fp32 (28x on a 2-core AVX2-only EPYC, docs/benchmarks.md)."""
    import torch

    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in probes)


QueryMethod = Literal["optimistic", "uniform", "disagreement", "entropy"]
QUERY_METHODS: tuple[str, ...] = ("optimistic", "uniform", "disagreement", "entropy")
VALUE_TARGETS: tuple[str, ...] = ("shared", "per_member")
REWARD_AFTER_SWITCH: tuple[str, ...] = ("follow", "frozen", "refit", "refit_min", "oracle")
REFIT_AFTER_SWITCH: tuple[str, ...] = ("refit", "refit_min")
"""The `reward_after_switch` settings whose TD reward comes from re-fitted copies."""
REWARD_LEARNERS: tuple[str, ...] = ("latent", "distilled")
REWARD_FIT_FROM: tuple[str, ...] = ("grown", "fresh", "rolling")
REWARD_FIT_AT_SWITCH: tuple[str, ...] = ("rounds", "fresh")
NOVELTY_SCHEDULES: tuple[str, ...] = ("budget", "pretrain")


@dataclass(frozen=True)
class ModelConfig:
    latent_dim: int = 64
    """Size of the latent state z = h(s)."""
    hidden_dim: int = 192
    """Width of every MLP (TD-MPC2: 512; 192 meets the CPU planning budget, docs/benchmarks.md)."""
    layers: int = 2
    """Hidden layers per MLP."""
    activation: str = "silu"
    """silu, mish, relu or elu. Mish is about 9x slower than SiLU on CPU."""
    simnorm_group: int = 8
    """Group size of the simplicial normalisation of latents (TD-MPC2)."""
    dynamics_members: int = 3
    """K_d: members of the latent dynamics ensemble."""
    reward_members: int = 5
    """K_r: members of the reward ensemble."""
    value_members: int = 5
    """K_q: members of the Q ensemble (each with a target copy)."""
    bf16: bool = field(default_factory=native_bf16)
    """Run forward passes under bfloat16 autocast, and plan with a bf16 copy of the model;
    weights stay fp32. Default: where the CPU has bf16 matrix units (`native_bf16`), else fp32.
    config.json records the value a run used."""
    policy_log_std_min: float = -5.0
    policy_log_std_max: float = 1.0


@dataclass(frozen=True)
class PlannerConfig:
    horizon: int = 3
    """Imagined agent steps per candidate trajectory."""
    iterations: int = 4
    """MPPI refinement iterations per planning step (TD-MPC2: 6)."""
    samples: int = 256
    """Candidate action sequences sampled from the MPPI Gaussian per iteration."""
    policy_trajectories: int = 24
    """Candidates drawn from the policy prior, added to the samples."""
    elites: int = 64
    """Best candidates that update the MPPI mean and std."""
    temperature: float = 0.5
    """Softmax temperature of the elite weights (on the score J)."""
    min_std: float = 0.05
    max_std: float = 2.0
    compile: bool = True
    """torch.compile the whole planning step, every MPPI iteration as one graph (faster on CPU,
    docs/benchmarks.md; about 40 s at the first plan on a cold cache)."""


@dataclass(frozen=True)
class BonusConfig:
    mode: Literal["auto", "fixed"] = "auto"
    """'auto': β tuned online (docs/algorithm.md); 'fixed': β as given below."""
    beta_r: float = 0.0
    """Fixed β_r (reward uncertainty: Jensen–Rényi divergence), used when mode='fixed'."""
    beta_d: float = 0.0
    """Fixed β_d (dynamics-ensemble disagreement), used when mode='fixed'."""
    beta_v: float = 0.0
    """Fixed β_v (value-ensemble disagreement), used when mode='fixed'."""
    strength_r: float = 1 / 3
    """ρ_r: in 'auto' mode, reward bonus at peak uncertainty as a fraction of the return spread
    (the three ρ sum to 1 by default: all optimism together is about as strong as the reward)."""
    strength_d: float = 1 / 3
    """ρ_d: the same for the dynamics bonus."""
    strength_v: float = 1 / 3
    """ρ_v: the same for the value bonus."""
    use_reward_bonus: bool = True
    use_dynamics_bonus: bool = True
    use_value_bonus: bool = True
    beta_max: float = 100.0
    """Upper bound on every β."""
    anneal_with_budget: bool = True
    """In 'auto' mode, scale every β by the fraction of the preference budget not yet asked:
    optimism buys information for the queries still to come, so it fades to a tenth by the
    last round (docs/algorithm.md, revision of session 4)."""
    ema: float = 0.05
    """Rate of the running averages the tuner keeps."""
    peak_decay: float = 0.9999
    """Per-planning-step decay of the running peak uncertainty (half-life about 7,000 planning
    steps, so a bonus fades as the model's uncertainty falls instead of being renormalised to
    whatever the recent peak was)."""


@dataclass(frozen=True)
class QueryConfig:
    method: QueryMethod = "optimistic"
    """How pairs are chosen: optimistic (UBP2), uniform, disagreement or entropy."""
    budget: int = 500
    """Total preference queries (answered pairs, skips included) over the whole run."""
    segment_length: int = 25
    """Agent steps per segment (25 agent steps × action repeat 2 = 50 environment steps)."""
    queries_per_round: int = 50
    first_round_env_step: int = 4000
    """Environment step of the first query round (after random exploration)."""
    round_every_env_steps: int = 5000
    """Environment steps between query rounds."""
    labels_after_switch: int = 0
    """Queries of the budget kept for the policy phase. The planning phase ends once the rest
    are asked and answered; then π acts, and the rounds go on at the same cadence (the first
    one `round_every_env_steps` after the switch) until the budget is spent, each drawing its
    candidate pairs from π's own transitions (those since the switch), so those labels rank
    the states π reaches. Needs `reward_after_switch='follow'` (the live reward heads
    are the ones that learn from them). 0 (the default): the planner runs until the budget is
    spent and no query is asked after it."""
    stale_rounds: int = 2
    """A query a remote source (people) left unanswered while this many later rounds came due
    is withdrawn and its budget asked anew."""
    uninformative_fraction: float = 0.25
    """A query still unanswered whose reward-member disagreement fell below this fraction of
    what it was when asked (the model has learned what the label would say) is withdrawn."""
    refit_labels: int = 0
    """With a remote source (people), re-fit the reward once this many new labels have come
    in since the last fit (0: one round's worth, `queries_per_round`)..."""
    refit_after_s: float = 60.0
    """...or this many seconds after the first of them arrived, whichever comes first. In
    process a round's answers arrive together and are fitted at once."""
    candidates_per_query: int = 10
    """Candidate pairs drawn from the whole buffer per query asked (B-Pref uses 10)."""
    promise_weight: float = 0.5
    """κ in the optimistic score: weight of the predicted return of the better segment."""
    top_pairs: float = 0.5
    """Share of the candidate pairs whose two segments are both drawn from the top
    `top_quantile` of the ensemble-mean predicted return (among a pool of random segments of
    the buffer), so that a round can rank the best behaviour found against itself; the rest are
    random pairs, and all are ranked together by `method`. Random pairs seldom hold two of the
    few best segments, and where the learned reward is flat at the top (a part-shut door worth
    as much as a shut one, docs/benchmarks.md Session 28) the members agree there, so the labels
    never tell those states apart. Half (the default since session 49, from `ubp2-top`), so the
    other half still ranks the rest of the buffer; 0: every candidate pair is random (MBP, the
    baselines and `ubp2-plain`)."""
    top_quantile: float = 0.1
    """The top fraction of the predicted return that `top_pairs` draws from."""


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 3e-4
    batch_size: int = 128
    """Transition sequences per update (TD-MPC2 uses 256; halved for CPU, docs/benchmarks.md)."""
    discount: float = 0.98
    """γ, per agent step."""
    consistency_rho: float = 0.5
    """ρ: weight decay over the latent rollout in the consistency loss."""
    consistency_coef: float = 20.0
    value_coef: float = 0.1
    reward_coef: float = 1.0
    entropy_coef: float = 1e-4
    """α of π's entropy term (TD-MPC2's, fixed), or its starting value with
    `policy_target_entropy`."""
    policy_target_entropy: float | None = None
    """When set, α is learned (SAC's temperature loss, on log α) so that π's entropy tracks
    this many nats, e.g. −|A|, SAC's target; None keeps α fixed at `entropy_coef`. UBP2's π
    sits near −10 nats on Meta-World's 4-D actions, where the SAC baselines sit at −4: after
    the switch π's noise is the agent's only exploration."""
    policy_alpha_lr: float = 3e-3
    """Adam's learning rate on log α with `policy_target_entropy`."""
    tau: float = 0.01
    """Polyak rate of the target Q ensemble."""
    grad_clip: float = 20.0
    pair_batch: int = 16
    """Labelled pairs per joint update (each is 2 × segment_length states)."""
    reward_logit_penalty: float = 0.1
    """λ: weight of the mean square of the reward members' pre-tanh outputs on the labelled
    pairs' steps, added to the Bradley–Terry loss. BT on separable labels keeps growing the
    outputs, so without it the members saturate at the tanh ceiling wherever the best labelled
    segments are, can no longer rank those states and agree there (docs/algorithm.md,
    measured in docs/benchmarks.md). 0 turns it off (the default before session 6)."""
    reward_label_noise: float = 0.0
    """ε: the share of answers the reward heads' Bradley–Terry likelihood assumes the teacher
    flipped, P(label σ¹) = ε + (1 − 2ε) · sigmoid(R¹ − R⁰), in each round's fit, the joint
    updates' BT term and the re-fits after the switch. 0, the default, is plain BT. With
    ε > 0 a label the heads contradict by a wide margin costs at most −log ε and stops
    pulling, so a few flipped answers do not reshape the reward around them
    (`bradley_terry_loss`). An experiment for teachers that err, such as B-Pref's ε-mistake
    (docs/benchmarks.md, Session 59)."""
    reward_epochs: int = 10
    """Most passes over the labelled pairs after each round of new labels (stops early at 97%).
    10, the baselines' bound (B-Pref's Meta-World scripts), since session 49: a teacher that
    errs keeps the fit under its 97% stop, so 100 passes (the default before, `ubp2-plain`) fit
    the wrong labels (door-close, ε-mistake: held-out accuracy 0.79 after 10 passes of an offline
    re-fit, 0.70 after 100, docs/benchmarks.md Session 41)."""
    reward_trains_encoder: bool = True
    """Let those passes update the encoder as well as the reward heads."""
    reward_fit_from: Literal["grown", "fresh", "rolling"] = "grown"
    """Where each round's fit starts. 'grown': from the live reward heads as the earlier rounds
    and the joint updates' BT term left them. 'fresh': from freshly initialised heads (and their
    Adam state cleared), so no earlier fit's overfitting carries over; the encoder is kept. An
    experiment (docs/benchmarks.md, Session 52): at every door-close checkpoint probed, fresh
    heads fitted on the same labels ranked held-out pairs better than the grown ones, and with
    the ε-mistake teacher they lifted door-close from 0.56 to 0.89; but with the oracle they
    lost door-close seed 1 (Session 53). 'rolling': the n-th fit re-initialises head n mod K_r
    only (its first Adam moment cleared) and fits all of them, so each head is at most K_r
    rounds' fits old while the ensemble's mean, which the planner and the value read, moves by
    one head's worth per round (staggered resets as in Kim et al. 2023's reset ensembles). An
    experiment (Sessions 56–57): it won ε-mistake door-close seed 2 (the default's 0.33) and
    oracle door-close seed 1 (fresh fits' 0.00), but ended ε-mistake seed 0 at 0.67 (fresh
    fits' 1.00), and over 50k–100k its π is below the default's (Session 58)."""
    reward_fit_at_switch: Literal["rounds", "fresh"] = "rounds"
    """The live reward heads the policy phase starts from. 'rounds': as the last round's fit
    (`reward_fit_from`) left them. 'fresh': re-initialised at the budget switch (their Adam
    state cleared) and fitted on every label, as a 'fresh' round's fit would, so that rolling
    fits steer the planner while the policy phase starts from heads no earlier fit has
    shaped. An experiment (docs/benchmarks.md, Session 58): after rolling fits on ε-mistake
    door-close it kept the door less well than without (0.37 on 20 episodes at 100k over three
    seeds, against 0.70)."""
    reward_learner: Literal["latent", "distilled"] = "latent"
    """What learns the reward from the labels. 'latent': the reward heads on the encoder's
    latent, by Bradley–Terry on the labelled pairs (each round's fit and the joint updates' BT
    term). 'distilled': B-Pref's reward ensemble on raw observations and actions
    (`agent/core/raw_reward.py`; `reward_members` members of the baselines' sizes and learning
    rate) learns from the labels, grown over the rounds as PEBBLE's, at most `reward_epochs`
    passes stopping at 97%; after each round's fit fresh latent heads are regressed on it,
    member k on its member k, over `distil_steps` batches of buffer steps (encoder fixed), and
    the joint updates' reward term regresses them on it at the batch's steps instead of the BT
    term, so the planner, the bonuses and the TD target read a reward of the raw-observation
    ensemble on every state the buffer holds. The re-fits after the switch ('refit',
    'refit_min') are the same regression onto the copy's heads. An experiment (docs/benchmarks.md,
    Session 55): offline, on UBP2's own door-close labels, that ensemble ranked held-out pairs
    better than the latent heads, and heads distilled from it kept its ranking (Session 54); in
    the agent, on ε-mistake door-close seeds 0 and 2, it ranked held-out pairs as well as fresh
    fits, but the planner never reached the door (0.00 and 0.67 at 100k)."""
    distil_steps: int = 300
    """With `reward_learner='distilled'`: batches of `DISTIL_BATCH` buffer steps regressing
    fresh latent heads on the raw-observation ensemble after each round's fit (on a door-close
    checkpoint's 400 labels, the distilled heads ranked held-out pairs as well after 300 as
    after 1,000, 0.822 against the ensemble's 0.827; 12.5 s on 2 threads)."""
    reward_between_rounds: Literal["joint", "fixed"] = "joint"
    """What moves the reward heads between the rounds' fits while the agent plans. 'joint': the
    BT term of every joint update (`pair_batch` labelled pairs, encoder too), so by the next
    round the heads have seen each label hundreds of times. 'fixed': no BT term until the
    switch, so only the rounds' fits move the heads (the encoder still moves with the other
    losses); from the switch on the BT term is back, as with 'joint'. An experiment
    (docs/benchmarks.md, Session 52): offline, on a door-close checkpoint, fresh heads' held-out
    accuracy fell from 0.92 to 0.80 over a round's joint updates and stayed at 0.92 for 2,000 of
    its 2,500 without the BT term (Adam's steps do not shrink with its weight, so a lower
    `reward_coef` moves the heads as far)."""
    value_targets: Literal["shared", "per_member"] = "shared"
    """'shared': every Q member regresses on one TD target from the ensemble-mean reward
    (TD-MPC2). 'per_member': member k's target adds reward member k's deviation from the
    ensemble mean and its own target's deviation from the target mean, so the members' mean
    target is unchanged while their spread carries the reward members' disagreement over the
    long run (docs/algorithm.md)."""
    reward_after_switch: Literal["follow", "frozen", "refit", "refit_min", "oracle"] = "refit_min"
    """What gives the TD target its reward once the budget is spent. 'follow': the live reward
    heads on the live encoder, kept on the labels by the BT term as the encoder moves. 'frozen':
    a copy of the encoder and reward heads taken at the switch (the reward that was measured
    against the teacher), so the value is learned against a reward that no longer drifts.
    'refit': a copy of the encoder with fresh reward heads fitted on every label (heads only,
    at most `reward_epochs` passes, stopping at 97%), made at the switch and made anew on the
    current encoder every `round_every_env_steps` after it; heads grown over the planning
    phase's rounds and the BT term's many passes can pay the states π goes to that no label
    covers as much as the best labelled ones, where fresh heads on the same labels do not; but
    fresh heads can be flat at the top where the grown ones rank (docs/benchmarks.md, Session
    45: one ε-mistake seed gained, the other lost). 'refit_min': as 'refit', but each step's
    reward is the lower of the re-fitted copy's and the live heads' (ensemble means), so a state
    pays what both rank it (Session 46; UBP2's default since session 49, 'follow' before and in
    `ubp2-plain`; labels after the switch need 'follow').
    'oracle', a diagnostic and never a result: the task's true reward from the replay buffer
    (times `oracle_reward_scale`), which no preference learner has; it bounds from above what
    the agent's value and policy learning could make of its buffer after the switch."""
    refit_every_rounds: int = 1
    """With 'refit' or 'refit_min': the copy is made anew every this many rounds' env steps
    after the switch (`round_every_env_steps` times this), so a task with short rounds
    (door-open's 1,000 env steps) pays for fewer re-fits; 1, the default, re-fits every round."""
    reward_pessimism: float = 0.0
    """κ_p: once the budget is spent, the TD target's reward is the reward members' mean minus
    κ_p times their std (unbiased, over members), so the states π reaches that no label covers,
    where the members disagree, pay less than those the labels ranked. An experiment against π
    leaving the states its labels covered after the switch (door-close, ε-mistake seed 1,
    docs/benchmarks.md Session 44); 0 (the default) keeps the mean. Not with 'oracle'."""
    oracle_reward_scale: float = 0.05
    """With `reward_after_switch='oracle'`: the true reward of an agent step is multiplied by
    this. Meta-World pays at most 10 per env step, so with action repeat 2 the default puts an
    agent step's reward in [0, 1], the range of the learned reward (tanh members)."""
    novelty_coef: float = 0.0
    """β_n: weight of a state-novelty reward added to the TD target's reward while the budget
    lasts, faded with it (β_n × the fraction of the budget not yet asked; 0 from the switch on).
    A step's novelty is the distance from its next observation to the k-th nearest of the
    batch's other next observations (PEBBLE's k-NN state-entropy estimate), divided by the
    batch mean so it is about 1 per step. It pulls the value, and so the planner's terminal
    score and π, towards rarely visited states; 0 (the default) turns it off. An experiment
    against the plateau the buffer sits on in door-close seed 1 (docs/benchmarks.md)."""
    novelty_k: int = 5
    """k of the novelty term's k-NN estimate (PEBBLE's value)."""
    novelty_schedule: Literal["budget", "pretrain"] = "budget"
    """When the novelty term acts. 'budget': as above, β_n × the budget not yet asked, while
    planning. 'pretrain': PEBBLE's unsupervised pre-training, for UBP2: until the first labels
    arrive, the TD target's reward is β_n × the novelty alone (the reward heads, with no label
    yet, are left out of it), so the value and the planner's terminal score seek rarely
    visited states; from the first labels on, no novelty."""
    compile: bool = True
    """torch.compile the joint and policy losses of the update, forward and backward (1.15-1.4x
    faster on CPU, benchmarks/plan_speed.py; about a minute of compiling at the first updates),
    and the reward re-fit's full batches (benchmarks/reward_fit_speed.py)."""


@dataclass(frozen=True)
class RunConfig:
    task: str = "door-close-v3"
    seed: int = 0
    env_steps: int = 100_000
    """Length of the run in environment steps."""
    action_repeat: int = 2
    seed_env_steps: int = 4000
    """Environment steps of uniform random actions before planning starts."""
    updates_per_agent_step: int = 1
    eval_every_env_steps: int = 10_000
    eval_episodes: int = 3
    checkpoint_every_env_steps: int = 10_000
    keep_checkpoints: bool = False
    """Also keep each scheduled checkpoint as `checkpoints/env<step>/` (with the metrics so
    far), so that later runs can branch from it (`ubp2 train --branch-from`)."""
    accuracy_pairs: int = 500
    """Held-out random pairs (never shown to the teacher) scoring reward_accuracy."""
    teacher: str = "oracle"
    threads: int = 2
    """torch intra-op threads."""
    seed_pretraining: bool = True
    """At the first update, run one update per agent step collected so far (TD-MPC2's
    pre-training on the seed data). The model-free baselines do not (B-Pref)."""


@dataclass(frozen=True)
class BaselineConfig:
    """The model-free baselines PEBBLE, RUNE and MRN (docs/baselines.md has each value's source).

    Defaults are the Meta-World settings of the reference code (B-Pref/PEBBLE, RUNE and MRN
    training scripts); step counts are environment steps (the baselines use action repeat 1).
    """

    hidden_dim: int = 256
    """Width of the SAC actor and critic MLPs."""
    layers: int = 3
    """Hidden layers of the actor and of each critic."""
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    """Learning rate of the entropy temperature α."""
    init_temperature: float = 0.1
    """α at the start; it is learned toward the target entropy −|A|."""
    discount: float = 0.99
    tau: float = 0.005
    """Polyak rate of the target critic."""
    target_every: int = 2
    """Updates between target-critic updates."""
    batch_size: int = 512
    """Transitions per SAC update."""
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    reward_members: int = 3
    """Members of the reward ensemble r̂_k(s, a)."""
    reward_hidden_dim: int = 256
    reward_layers: int = 3
    reward_lr: float = 3e-4
    reward_batch: int = 128
    """Labelled pairs per reward-training step."""
    reward_epochs: int = 10
    """Passes over the labels after each round (stops early above 97% training accuracy)."""
    knn_k: int = 5
    """k of the k-NN state-entropy reward of unsupervised pre-training."""
    reset_updates: int = 100
    """SAC updates right after the critic is reset at the end of pre-training."""
    rune_beta0: float = 0.05
    """RUNE: β_0 of the exploration bonus β_t · std_k r̂_k(s, a)."""
    rune_decay: float = 1e-5
    """RUNE: ρ in β_t = β_0 (1 − ρ)^t, t in environment steps."""
    meta_every_env_steps: int = 10_000
    """MRN: environment steps between bi-level (meta) reward updates."""
    meta_outer_weight: float = 0.1
    """MRN: weight of the outer (preference) loss of the meta update."""


PLAIN: dict[str, dict[str, Any]] = {
    "query": {"top_pairs": 0.0},
    "optim": {"reward_epochs": 100, "reward_after_switch": "follow"},
}
"""UBP2's reward-learning settings before session 49, when its defaults became `ubp2-top`'s half
of the candidate pairs from the top (`QueryConfig.top_pairs`), at most 10 fit passes a round
(`OptimConfig.reward_epochs`) and 'refit_min' after the switch (docs/benchmarks.md, Session 49).
The `-plain` presets and the experiments run on them keep these, so their committed runs are
what the presets give."""

PREDATING: dict[str, dict[str, Any]] = {
    "query": {"top_pairs": PLAIN["query"]["top_pairs"]},
    "optim": {"reward_after_switch": PLAIN["optim"]["reward_after_switch"]},
}
"""What a stored config (a run's config.json) that lacks one of these settings ran with: it
predates the setting, and so ran as `PLAIN` does, not as today's default does (every config
file has held `reward_epochs`)."""


@dataclass(frozen=True)
class AgentConfig:
    method: str = "ubp2"
    run: RunConfig = field(default_factory=RunConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    bonus: BonusConfig = field(default_factory=BonusConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> AgentConfig:
        return AgentConfig(
            method=data["method"],
            run=RunConfig(**data["run"]),
            model=ModelConfig(**data["model"]),
            planner=PlannerConfig(**data["planner"]),
            bonus=BonusConfig(**data["bonus"]),
            query=QueryConfig(**(PREDATING["query"] | data["query"])),
            optim=OptimConfig(**(PREDATING["optim"] | data["optim"])),
            baseline=BaselineConfig(**data.get("baseline", {})),  # absent before the baselines
        )

    def validate(self) -> AgentConfig:
        if self.query.method not in QUERY_METHODS:
            raise unknown_choice("query method", self.query.method, QUERY_METHODS)
        if self.optim.reward_after_switch not in REWARD_AFTER_SWITCH:
            raise unknown_choice(
                "reward after the switch", self.optim.reward_after_switch, REWARD_AFTER_SWITCH
            )
        if self.optim.value_targets not in VALUE_TARGETS:
            raise unknown_choice("value targets", self.optim.value_targets, VALUE_TARGETS)
        if self.planner.elites > self.planner.samples + self.planner.policy_trajectories:
            raise ConfigError("planner elites must not exceed samples + policy trajectories")
        if not 0 <= self.query.top_pairs <= 1:
            raise ConfigError(f"top pairs must be a share from 0 to 1, got {self.query.top_pairs}")
        if not 0 < self.query.top_quantile <= 1:
            raise ConfigError(f"the top quantile must be in (0, 1], got {self.query.top_quantile}")
        if self.optim.reward_logit_penalty < 0:
            raise ConfigError("the reward logit penalty must be >= 0")
        if not 0 <= self.optim.reward_label_noise < 0.5:
            raise ConfigError(
                "the reward label noise is the share of flipped answers the BT likelihood "
                f"assumes and must be in [0, 0.5), got {self.optim.reward_label_noise}"
            )
        if self.optim.reward_label_noise and (
            self.method in BASELINE_PRESETS or self.optim.reward_learner != "latent"
        ):
            learner = (
                self.method if self.method in BASELINE_PRESETS else "--reward-learner distilled"
            )
            raise ConfigError(
                "--reward-label-noise acts on the BT loss of UBP2/MBP's latent reward heads; "
                f"{learner} fits another reward model"
            )
        if self.optim.reward_pessimism < 0:
            raise ConfigError("the reward pessimism must be >= 0")
        if self.optim.reward_pessimism and self.method in BASELINE_PRESETS:
            raise ConfigError(
                f"the reward pessimism acts on UBP2/MBP's value target; {self.method} has none"
            )
        after = self.optim.reward_after_switch
        if after != "follow" and self.method in BASELINE_PRESETS:
            raise ConfigError(
                f"--reward-after-switch {after} changes UBP2/MBP's value target after the "
                f"switch; {self.method}'s reward is its own ensemble, trained on its labels"
            )
        if self.optim.reward_fit_from not in REWARD_FIT_FROM:
            raise unknown_choice("reward fit start", self.optim.reward_fit_from, REWARD_FIT_FROM)
        if self.optim.reward_fit_at_switch not in REWARD_FIT_AT_SWITCH:
            raise unknown_choice(
                "reward fit at the switch", self.optim.reward_fit_at_switch, REWARD_FIT_AT_SWITCH
            )
        if self.optim.reward_fit_at_switch != "rounds" and self.method in BASELINE_PRESETS:
            raise ConfigError(
                "--reward-fit-at-switch sets UBP2/MBP's reward heads at the budget switch; "
                f"{self.method}'s reward is its own ensemble, trained on its labels"
            )
        if self.optim.reward_learner not in REWARD_LEARNERS:
            raise unknown_choice("reward learner", self.optim.reward_learner, REWARD_LEARNERS)
        if self.optim.reward_learner == "distilled":
            if self.method in BASELINE_PRESETS:
                raise ConfigError(
                    f"--reward-learner distilled sets UBP2/MBP's reward heads; {self.method}'s "
                    "reward is already B-Pref's ensemble"
                )
            if (
                self.optim.reward_fit_from != "grown"
                or self.optim.reward_between_rounds != "joint"
                or self.optim.reward_fit_at_switch != "rounds"
            ):
                raise ConfigError(
                    "--reward-learner distilled fits fresh heads to the raw-observation "
                    "ensemble each round and regresses them on it between rounds: leave "
                    "--reward-fit-from, --reward-fit-at-switch and --reward-between-rounds at "
                    "their defaults"
                )
            if self.optim.distil_steps < 1:
                raise ConfigError(f"distil steps must be >= 1, got {self.optim.distil_steps}")
        if self.optim.refit_every_rounds < 1:
            raise ConfigError(
                "the re-fit cadence is a whole number of rounds >= 1, "
                f"got {self.optim.refit_every_rounds}"
            )
        if self.optim.refit_every_rounds != 1 and after not in REFIT_AFTER_SWITCH:
            raise ConfigError(
                "--refit-every-rounds sets how often --reward-after-switch refit or refit_min "
                f"re-fits; with {after} nothing is re-fitted"
            )
        if self.optim.reward_pessimism and self.optim.reward_after_switch == "oracle":
            raise ConfigError(
                "the reward pessimism lowers a learned reward; --reward-after-switch oracle "
                "has none"
            )
        if self.optim.novelty_coef < 0:
            raise ConfigError("the novelty coefficient must be >= 0")
        if self.optim.novelty_k < 1:
            raise ConfigError("the novelty term's k must be >= 1")
        if self.optim.novelty_schedule not in NOVELTY_SCHEDULES:
            raise unknown_choice("novelty schedule", self.optim.novelty_schedule, NOVELTY_SCHEDULES)
        if self.optim.policy_target_entropy is not None and not (
            self.optim.entropy_coef > 0 and self.optim.policy_alpha_lr > 0
        ):
            raise ConfigError(
                "a learned entropy coefficient needs entropy_coef > 0 (its start) and "
                "policy_alpha_lr > 0"
            )
        if self.query.budget < 0:
            raise ConfigError("budget must be >= 0")
        if not 0 <= self.query.labels_after_switch <= self.query.budget:
            raise ConfigError(
                f"labels after the switch must be from 0 to the budget ({self.query.budget}), "
                f"got {self.query.labels_after_switch}"
            )
        if self.query.labels_after_switch and self.optim.reward_after_switch != "follow":
            raise ConfigError(
                "labels after the switch train the live reward heads: they need "
                f"--reward-after-switch follow, not {self.optim.reward_after_switch}"
            )
        if self.query.refit_labels < 0 or not self.query.refit_after_s >= 0:
            raise ConfigError("refit labels and refit seconds must be >= 0")
        if min(self.optim.reward_epochs, self.baseline.reward_epochs) < 1:
            raise ConfigError("reward epochs (passes of each re-fit) must be >= 1")
        r, q = self.run, self.query
        at_least_one = {
            "env steps": r.env_steps,
            "action repeat": r.action_repeat,
            "threads": r.threads,
            "evaluation interval (env steps)": r.eval_every_env_steps,
            "checkpoint interval (env steps)": r.checkpoint_every_env_steps,
            "queries per round": q.queries_per_round,
            "round interval (env steps)": q.round_every_env_steps,
            "segment length": q.segment_length,
        }
        for name, value in at_least_one.items():
            if value < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")
        if not 0 <= r.seed < 2**31:
            raise ConfigError(f"seed must be from 0 to {2**31 - 1}, got {r.seed}")
        if min(r.seed_env_steps, r.eval_episodes, q.first_round_env_step) < 0:
            raise ConfigError(
                "seed env steps, evaluation episodes and the first round must be >= 0"
            )
        return self


def _fixed_zero(bonus: BonusConfig) -> BonusConfig:
    return replace(bonus, mode="fixed", beta_r=0.0, beta_d=0.0, beta_v=0.0)


BASELINE_PRESETS: dict[str, str] = {
    "pebble": "PEBBLE: SAC on the learned reward after k-NN state-entropy pre-training",
    "rune": "RUNE: PEBBLE plus the decaying reward-ensemble-std exploration bonus",
    "mrn": "MRN (Meta-Reward-Net): PEBBLE with the bi-level reward update through the critic",
}
"""Model-free baselines (agent/baselines), driven by the same trainer."""

NOVELTY_COEF = 0.1
"""β_n of the `ubp2-novelty` preset: the value tried on door-close seed 1 (docs/benchmarks.md,
Session 22)."""

PLAIN_PRESETS = ("ubp2-plain", "mbp-plain", "ubp2-novelty", "ubp2-pretrain")
"""The presets on `PLAIN`'s settings."""

TOP_PRESETS: dict[str, dict[str, Any]] = {
    "ubp2-top": {"reward_epochs": 100, "reward_after_switch": "follow"},
    "ubp2-top-fit10": {"reward_after_switch": "follow"},
    "ubp2-top-refit": {"reward_after_switch": "refit"},
}
"""The `ubp2-top` experiments of Sessions 36–45 that led to UBP2's defaults, and what each
keeps of `PLAIN` or sets (the candidate pairs from the top are UBP2's default)."""

FLIP_RATE = 0.1
"""ε of the `ubp2-flip` preset: the share of answers the reward loss expects flipped, the
ε-mistake teacher's own rate (docs/benchmarks.md, Session 59)."""

PRETRAIN_NOVELTY_COEF = 1.0
"""β_n of the `ubp2-pretrain` preset: the novelty is the TD target's only reward until the first
labels, so its weight sets only the value's scale; 1 puts a step's novelty (about 1 on average)
in the range of the learned reward that follows (tanh members)."""

METHOD_PRESETS: dict[str, str] = {
    "ubp2": "UBP2: optimistic planning with auto-tuned bonuses and optimistic queries, half the "
    "candidate pairs from the top of the predicted return, at most 10 reward-fit passes a round, "
    "and after the switch the lower of re-fitted and live reward heads (docs/algorithm.md)",
    "ubp2-plain": "UBP2 as it ran until session 49: every candidate pair random, at most 100 "
    "reward-fit passes a round, the live reward heads after the switch",
    "mbp": "MBP: the same agent with every β = 0, disagreement queries and every candidate pair "
    "random",
    "mbp-plain": "MBP as it ran until session 49: mbp with ubp2-plain's 100 fit passes and live "
    "reward heads after the switch",
    "no-reward-bonus": "UBP2 without the reward-uncertainty bonus (β_r = 0)",
    "no-dynamics-bonus": "UBP2 without the dynamics-uncertainty bonus (β_d = 0)",
    "no-value-bonus": "UBP2 without the value-uncertainty bonus (β_v = 0)",
    "queries-uniform": "UBP2 planning, uniform query selection",
    "queries-disagreement": "UBP2 planning, disagreement query selection",
    "queries-entropy": "UBP2 planning, entropy query selection",
    "fixed-beta": "UBP2 with fixed β_r = β_d = β_v = 1",
    "horizon-1": "UBP2 with planning horizon 1",
    "horizon-3": "UBP2 with planning horizon 3 (the default, named for ablation grids)",
    "horizon-5": "UBP2 with planning horizon 5",
    "half-budget": "UBP2 with half the preference budget (and half the queries per round)",
    "ubp2-novelty": "ubp2-plain plus a k-NN state-novelty reward in the value target while "
    "planning (β_n = 0.1, faded with the budget; an experiment, docs/benchmarks.md Session 22)",
    "ubp2-pretrain": "ubp2-plain after PEBBLE's unsupervised pre-training: 1,000 random env "
    "steps, then planning on a k-NN state-novelty value alone until the first query round at "
    "10,000 (an experiment, docs/benchmarks.md Session 31)",
    "ubp2-top": "ubp2-plain with half its candidate query pairs drawn from the top tenth of the "
    "predicted return, both segments, so labels rank the best behaviour found against itself "
    "(an experiment, docs/benchmarks.md Session 36; those pairs are UBP2's since session 49)",
    "ubp2-top-fit10": "ubp2-top with at most 10 reward-fit passes per query round (the "
    "baselines' count) instead of 100 (an experiment, docs/benchmarks.md Session 42)",
    "ubp2-top-refit": "ubp2-top-fit10 with the TD reward after the switch from fresh reward heads "
    "fitted on the labels, at the switch and every round's env steps after "
    "(--reward-after-switch refit; an experiment, docs/benchmarks.md Session 45)",
    "ubp2-flip": "UBP2 whose Bradley–Terry loss expects one answer in ten to be flipped "
    "(--reward-label-noise 0.1), so an answer the reward contradicts costs at most -log 0.1 "
    "(an experiment, docs/benchmarks.md Session 59)",
    **BASELINE_PRESETS,
}


def apply_method(
    config: AgentConfig, method: str, given: frozenset[str] = frozenset()
) -> AgentConfig:
    """Config for a named method or ablation (`METHOD_PRESETS`), on top of `config`.

    `given`: names of run and query settings the user set explicitly (the command line's
    flags); a method's schedule never changes those, even where they equal the default."""
    if method not in METHOD_PRESETS:
        raise unknown_choice("method", method, METHOD_PRESETS)
    bonus, query, planner, optim = config.bonus, config.query, config.planner, config.optim
    if method in PLAIN_PRESETS:
        query, optim = _plain(query, optim)
    if method in ("mbp", "mbp-plain"):  # no optimism: nor in the candidate pairs
        bonus = _fixed_zero(bonus)
        query = replace(query, method="disagreement", top_pairs=0.0)
    elif method == "no-reward-bonus":
        bonus = replace(bonus, use_reward_bonus=False)
    elif method == "no-dynamics-bonus":
        bonus = replace(bonus, use_dynamics_bonus=False)
    elif method == "no-value-bonus":
        bonus = replace(bonus, use_value_bonus=False)
    elif method.startswith("queries-"):
        query = replace(query, method=method.removeprefix("queries-"))
    elif method == "fixed-beta":
        bonus = replace(bonus, mode="fixed", beta_r=1.0, beta_d=1.0, beta_v=1.0)
    elif method.startswith("horizon-"):
        planner = replace(planner, horizon=int(method.removeprefix("horizon-")))
    elif method == "half-budget":
        query = replace(
            query,
            budget=query.budget // 2,
            queries_per_round=max(1, query.queries_per_round // 2),
        )
    elif method == "ubp2-novelty":
        optim = replace(optim, novelty_coef=NOVELTY_COEF)
    elif method == "ubp2-pretrain":
        optim = replace(optim, novelty_coef=PRETRAIN_NOVELTY_COEF, novelty_schedule="pretrain")
        config = _pretraining_schedule(replace(config, query=query), given)
        query = config.query
    elif method in TOP_PRESETS:
        optim = replace(optim, **TOP_PRESETS[method])
    elif method == "ubp2-flip":
        optim = replace(optim, reward_label_noise=FLIP_RATE)
    elif method in BASELINE_PRESETS:
        config = _baseline_schedule(config, given)
        query = replace(config.query, method="disagreement", top_pairs=0.0)  # B-Pref's pairs
    if optim.reward_after_switch == OptimConfig.reward_after_switch and (
        method in BASELINE_PRESETS or query.labels_after_switch
    ):
        # the default re-fitted minimum is UBP2/MBP's, and labels after the switch train the
        # live heads, which the value then follows; anything else given is refused (`validate`)
        optim = replace(optim, reward_after_switch="follow")
    return replace(
        config, method=method, bonus=bonus, query=query, planner=planner, optim=optim
    ).validate()


def _plain(query: QueryConfig, optim: OptimConfig) -> tuple[QueryConfig, OptimConfig]:
    """`query` and `optim` with `PLAIN`'s reward-learning settings."""
    return replace(query, **PLAIN["query"]), replace(optim, **PLAIN["optim"])


def _baseline_schedule(config: AgentConfig, given: frozenset[str]) -> AgentConfig:
    """B-Pref's schedule for the model-free baselines: action repeat 1, segments of 50 steps,
    1,000 random steps, k-NN pre-training until the first query round at 10,000 (the toy task:
    100 random steps, first round at 500 as before), no seed pre-training pass."""
    if config.run.task == "toy-reach":
        run_values, query_values = {"seed_env_steps": 100}, {}
    else:
        run_values = {"action_repeat": 1, "seed_env_steps": 1000}
        query_values = {"segment_length": 50, "first_round_env_step": 10_000}
    config = _schedule(config, given, run_values, query_values)
    return replace(config, run=replace(config.run, seed_pretraining=False))


def _pretraining_schedule(config: AgentConfig, given: frozenset[str]) -> AgentConfig:
    """PEBBLE's pre-training window for UBP2 (`ubp2-pretrain`): 1,000 random env steps and the
    first query round at 10,000 (the toy task: 100 random steps, first round at 500 as before);
    UBP2's action repeat, segments and seed pre-training pass stay."""
    if config.run.task == "toy-reach":
        return _schedule(config, given, {"seed_env_steps": 100}, {})
    return _schedule(config, given, {"seed_env_steps": 1000}, {"first_round_env_step": 10_000})


def _schedule(
    config: AgentConfig,
    given: frozenset[str],
    run_values: dict[str, Any],
    query_values: dict[str, Any],
) -> AgentConfig:
    """`config` with the run and query settings `run_values`, `query_values`, each only where
    it is still at the task's default and not in `given`, so that a value given on the command
    line (which sets them before the method) is kept."""
    base = task_defaults(config.run.task)

    def unchanged(section: Any, default: Any, values: dict[str, Any]) -> dict[str, Any]:
        return {
            k: v
            for k, v in values.items()
            if k not in given and getattr(section, k) == getattr(default, k)
        }

    run = replace(config.run, **unchanged(config.run, base.run, run_values))
    query = replace(config.query, **unchanged(config.query, base.query, query_values))
    return replace(config, run=run, query=query)


SIZE_PRESETS: dict[str, str] = {
    "cpu": "default: latent 64, MLP 192, 256 samples, 4 iterations, bf16 where the CPU has it "
    "natively, compiled planning",
    "tdmpc2": "TD-MPC2's full size: latent 512, MLP 512, 512 samples, 6 iterations, batch 256",
    "tiny": "for tests and the toy task: latent 32, MLP 64, 64 samples, 3 iterations "
    "(baselines: MLPs 2 x 64, batch 64)",
}


def apply_size(config: AgentConfig, size: str) -> AgentConfig:
    """Model and planner sizes by preset name (`SIZE_PRESETS`)."""
    if size not in SIZE_PRESETS:
        raise unknown_choice("size", size, SIZE_PRESETS)
    if size == "cpu":
        return config
    if size == "tdmpc2":
        model = replace(config.model, latent_dim=512, hidden_dim=512)
        planner = replace(config.planner, samples=512, iterations=6, elites=64)
        optim = replace(config.optim, batch_size=256)
        baseline = config.baseline
    else:
        model = replace(config.model, latent_dim=32, hidden_dim=64, bf16=False)
        planner = replace(
            config.planner,
            samples=64,
            iterations=3,
            elites=16,
            policy_trajectories=8,
            compile=False,
        )
        optim = replace(config.optim, batch_size=64, compile=False)
        baseline = replace(
            config.baseline,
            hidden_dim=64,
            layers=2,
            batch_size=64,
            reward_hidden_dim=64,
            reward_layers=2,
            reward_batch=32,
        )
    return replace(config, model=model, planner=planner, optim=optim, baseline=baseline)


def task_defaults(task: str) -> AgentConfig:
    """Defaults for a task: Meta-World runs use action repeat 2 and 50-env-step segments; the
    toy task is short, so everything happens a hundred times sooner."""
    if task != "toy-reach":
        return AgentConfig(run=RunConfig(task=task))
    config = AgentConfig(
        run=RunConfig(
            task=task,
            env_steps=3000,
            action_repeat=1,
            seed_env_steps=500,
            eval_every_env_steps=500,
            eval_episodes=5,
            checkpoint_every_env_steps=1000,
        ),
        query=QueryConfig(
            budget=100,
            segment_length=10,
            queries_per_round=20,
            first_round_env_step=500,
            round_every_env_steps=500,
        ),
    )
    return apply_size(config, "tiny")
