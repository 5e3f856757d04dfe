"""Which reward model generalises from a run's labels: UBP2's latent heads or B-Pref's ensemble.

From a kept checkpoint (`RUN/checkpoints/envNNNNNNN`), with the labels it holds:
- fresh UBP2 reward heads on the checkpoint's encoder, held fixed (the heads-only fit of
  `UBP2Agent._fit_labels`, which stops once its training accuracy passes 97%), and
- B-Pref's reward ensemble on raw observations and actions (PEBBLE's `RewardEnsemble`, the
  baselines' sizes and learning rate, no 97% stop),
each fitted for 1, 3, 10, 30 and 100 passes, with the agreement with the true reward on 2,000
random pairs of the checkpoint's buffer (as `reward_accuracy`) and the training accuracy after
each; and fresh latent heads regressed on the reward of buffer steps of the B-Pref ensemble as
it was after 10 passes, the baselines' bound (distilled), with their agreement on the pairs.
`--flip-rate E` fits the heads under the flip-noise likelihood P(label) = E + (1 − 2E) ·
sigmoid(R¹ − R⁰), which bounds what a label the model contradicts can cost (the trainer's
`--reward-label-noise E`).

    .venv/bin/python benchmarks/reward_input_probe.py RUN/checkpoints/env0050000 [--flip-rate 0.1]

`--screen RUN` asks instead whether a round's wrong labels could be told apart before they are
fitted: for each pair of consecutive kept checkpoints, the labels the later one added, scored by
the earlier one's live heads (the ensemble mean's probability of the answer given), and how many
of those below 0.1, 0.2 and 0.3 contradict the true returns.

`--drift RUN` follows the live heads from kept checkpoint to kept checkpoint on one sample of
8,000 steps of the last one's buffer: the per-step reward's mean, spread over steps and over
members, its rank correlation with the true reward, and its correlation with the previous
checkpoint's reward on the same steps.
"""

from __future__ import annotations

import argparse
import copy
import functools
import itertools
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

import agent.core.agent as agent_module
from agent.core import queries
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig
from agent.core.raw_reward import RewardEnsemble, fit_reward_ensemble
from agent.train import build_agent

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.reward_by_episode import load_checkpoint

PASSES = (1, 3, 10, 30, 100)
HELDOUT_PAIRS = 2000
DISTIL_STEPS, DISTIL_BATCH = 2000, 1024


def _config(run: Path) -> AgentConfig:
    config = AgentConfig.from_dict(json.loads((run / "config.json").read_text()))
    return replace(config, optim=replace(config.optim, compile=False))


def _buffer(checkpoint: Path) -> ReplayBuffer:
    return ReplayBuffer.from_file(checkpoint / "buffer.npz")


def _agent_for(config: AgentConfig, buffer: ReplayBuffer):
    """An agent built for `config` with `buffer`'s shapes, to load checkpoints' weights into."""
    return build_agent(buffer.obs.shape[1], buffer.actions.shape[1], config)


def _bpref_ensemble(config: AgentConfig, buffer: ReplayBuffer):
    """B-Pref's reward ensemble of the baselines' sizes for `buffer`'s shapes (seeded), and its
    Adam at the baselines' learning rate."""
    b_cfg = config.baseline
    torch.manual_seed(0)
    raw = RewardEnsemble(
        b_cfg.reward_members, buffer.obs.shape[1], buffer.actions.shape[1],
        b_cfg.reward_hidden_dim, b_cfg.reward_layers,
    )  # fmt: skip
    return raw, torch.optim.Adam(raw.parameters(), lr=b_cfg.reward_lr)


def _latent_returns(model, buffer: ReplayBuffer):
    """`returns_of(starts, length)` of `model`'s reward heads: every member's segment return."""

    def returns_of(starts, length):
        obs, actions = buffer.segment_arrays(starts, length)
        with torch.no_grad():
            return agent_module.segment_member_returns(
                model, torch.as_tensor(obs), torch.as_tensor(actions)
            )

    return returns_of


def _wrong(buffer: ReplayBuffer, first, second, targets, length: int) -> np.ndarray:
    """Whether each decided label contradicts its segments' true returns."""
    true = buffer.oracle_segment_returns(np.concatenate([first, second]), length)
    m = len(first)
    return (targets != 0.5) & ((true[m:] > true[:m]).astype(np.float32) != targets)


def fit(checkpoint: Path, flip_rate: float) -> dict:
    config = _config(checkpoint.parent.parent)
    agent, buffer = load_checkpoint(checkpoint, config)
    labels, length = agent.labels, agent.labels.length
    first, second, targets, _ = labels.arrays()
    a, b = buffer.sample_pairs(HELDOUT_PAIRS, length, np.random.default_rng(5))

    def heldout(returns_of) -> float:
        return round(queries.reward_accuracy(buffer, returns_of, a, b, length), 3)

    heads = copy.deepcopy(agent.model)
    heads.reset_reward()
    head_returns = _latent_returns(heads, buffer)

    # Up to the last of PASSES in one call (`_fit_labels` still stops above 97%).
    fit_settings = replace(
        config.optim, reward_epochs=max(PASSES), compile=False, reward_label_noise=flip_rate
    )
    agent.config = replace(config, optim=fit_settings)
    latent: list[dict] = []

    def measure(epoch: int, accuracy: float) -> None:
        if epoch in PASSES:
            latent.append(dict(passes=epoch, heldout=heldout(head_returns), train=accuracy))

    agent._fit_labels(heads, buffer, trains_encoder=False, on_epoch=measure)

    b_cfg = config.baseline
    raw, optim = _bpref_ensemble(config, buffer)
    rng, done, bpref = np.random.default_rng(0), 0, []
    for passes in sorted({*PASSES, b_cfg.reward_epochs}):
        stats = fit_reward_ensemble(
            raw, optim, labels, buffer, passes - done, b_cfg.reward_batch, rng, stop_accuracy=2.0
        )
        done = passes
        if passes == b_cfg.reward_epochs:
            teacher = copy.deepcopy(raw)  # at the baselines' bound on passes
        bpref.append(
            dict(
                passes=passes,
                heldout=heldout(lambda s, n: raw.buffer_segment_returns(buffer, s, n)),
                train=stats["reward_train_accuracy"],
            )
        )
    return dict(
        checkpoint=str(checkpoint),
        labels=len(labels),
        wrong_labels=int(_wrong(buffer, first, second, targets, length).sum()),
        flip_rate=flip_rate,
        latent_heads=latent,
        bpref_ensemble=bpref,
        distilled_heads=_distil(agent.model, teacher, buffer, heldout),
    )


def _distil(model, raw: RewardEnsemble, buffer: ReplayBuffer, heldout) -> dict:
    """Whether the latent heads can carry what the raw-observation ensemble (as it was after
    the baselines' `reward_epochs` passes) learned from the labels."""
    heads = _distilled_heads(model, raw, buffer)
    return dict(
        steps=DISTIL_STEPS, batch=DISTIL_BATCH, heldout=heldout(_latent_returns(heads, buffer))
    )


def _distilled_heads(model, raw: RewardEnsemble, buffer: ReplayBuffer):
    """Fresh latent reward heads on `model`'s encoder (held fixed) regressed, member by member,
    on `raw`'s mean reward of random buffer steps."""
    heads = copy.deepcopy(model)
    heads.reset_reward()
    optim = torch.optim.Adam(heads._reward.parameters(), lr=3e-4)
    rng = np.random.default_rng(1)
    for _ in range(DISTIL_STEPS):
        idx = rng.integers(0, buffer.size, DISTIL_BATCH)
        obs, actions = buffer.segment_arrays(idx, 1)
        obs, actions = torch.as_tensor(obs[:, 0]), torch.as_tensor(actions[:, 0])
        with torch.no_grad():
            target = raw(obs, actions).mean(0)
            z = heads.encode(obs)
        reward = torch.tanh(heads.reward_logits(z, actions))  # (K_r, B)
        loss = (reward - target).square().mean(dim=1).sum()
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
    return heads


def screen(run: Path) -> list[dict]:
    kept = sorted((run / "checkpoints").glob("env*"))
    agent = _agent_for(_config(run), _buffer(kept[0]))
    rows = []
    for earlier, later in itertools.pairwise(kept):
        agent.load_state_dict(torch.load(earlier / "agent.pt", weights_only=False))
        agent.frozen_reward = None  # the live heads, which pick the pairs while planning
        seen = len(agent.labels)
        new = torch.load(later / "agent.pt", weights_only=False)["labels"]
        first, second = np.asarray(new["first"][seen:]), np.asarray(new["second"][seen:])
        targets = np.asarray(new["targets"][seen:], np.float32)
        if len(first) == 0:
            continue
        buffer = _buffer(later)
        wrong = _wrong(buffer, first, second, targets, new["length"])
        returns = agent.segment_returns(buffer, np.concatenate([first, second]), new["length"])
        m = len(first)
        second_wins = torch.sigmoid(returns[:, m:] - returns[:, :m]).float().mean(0).numpy()
        given = np.where(targets == 1.0, second_wins, 1.0 - second_wins)
        row = dict(earlier=earlier.name, later=later.name, new_labels=m, wrong=int(wrong.sum()))
        for threshold in (0.1, 0.2, 0.3):
            flagged = given < threshold
            row[f"below_{threshold}"] = [int(flagged.sum()), int((flagged & wrong).sum())]
        rows.append(row)
    return rows


def _answer_scores(returns: torch.Tensor, targets: np.ndarray) -> dict:
    """How a model's member returns (K, 2M: first segments then second) rank M decided labels:
    the share it orders as labelled and the mean log-probability of the answers given."""
    m = len(targets)
    second_wins = torch.sigmoid(returns[:, m:] - returns[:, :m]).float().mean(0).numpy()
    given = np.where(targets == 1.0, second_wins, 1.0 - second_wins)
    return dict(
        agree=round(float((given > 0.5).mean()), 3),
        log_lik=round(float(np.log(np.clip(given, 1e-6, 1.0)).mean()), 3),
    )


def select(run: Path) -> list[dict]:
    """For each pair of consecutive kept checkpoints with new labels: the earlier one's live
    heads, fresh heads fitted on its labels (heads only), B-Pref's ensemble fitted on them as
    the baselines fit (at most `reward_epochs` passes, stopping at 97%) and heads distilled from
    it, scored on the labels the later checkpoint added (which none was fitted on) and on 2,000
    random pairs of the later buffer against the true reward: whether the new labels tell
    which model generalises."""
    config = _config(run)
    kept = sorted((run / "checkpoints").glob("env*"))
    rows = []
    for earlier, later in itertools.pairwise(kept):
        agent, buffer = load_checkpoint(earlier, config)
        agent.frozen_reward = None
        labels, length = agent.labels, agent.labels.length
        new = torch.load(later / "agent.pt", weights_only=False)["labels"]
        seen = len(labels)
        targets = np.asarray(new["targets"][seen:], np.float32)
        decided = targets != 0.5
        if not decided.any() or seen == 0:
            continue
        first = np.asarray(new["first"][seen:])[decided]
        second = np.asarray(new["second"][seen:])[decided]
        targets = targets[decided]
        later_buffer = _buffer(later)
        a, b = later_buffer.sample_pairs(HELDOUT_PAIRS, length, np.random.default_rng(5))
        fresh = copy.deepcopy(agent.model)
        fresh.reset_reward()
        agent._fit_labels(fresh, buffer, trains_encoder=False)
        b_cfg = config.baseline
        raw, optim = _bpref_ensemble(config, buffer)
        fit_reward_ensemble(
            raw, optim, labels, buffer, b_cfg.reward_epochs, b_cfg.reward_batch,
            np.random.default_rng(0),
        )  # fmt: skip
        distilled = _distilled_heads(agent.model, raw, buffer)
        row = dict(
            earlier=earlier.name,
            labels=seen,
            new_labels=len(targets),
            new_wrong=int(_wrong(later_buffer, first, second, targets, length).sum()),
        )
        models = dict(
            live=_latent_returns(agent.model, later_buffer),
            fresh=_latent_returns(fresh, later_buffer),
            bpref=functools.partial(raw.buffer_segment_returns, later_buffer),
            distilled=_latent_returns(distilled, later_buffer),
        )
        starts = np.concatenate([first, second])
        for name, returns_of in models.items():
            row[name] = _answer_scores(returns_of(starts, length), targets) | dict(
                heldout=round(queries.reward_accuracy(later_buffer, returns_of, a, b, length), 3)
            )
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(np.float64)


def drift(run: Path, steps: int = 8000) -> list[dict]:
    kept = sorted((run / "checkpoints").glob("env*"))
    buffer = _buffer(kept[-1])
    agent = _agent_for(_config(run), buffer)
    starts = np.random.default_rng(0).integers(0, buffer.size, steps)
    true = buffer.oracle_segment_returns(starts, 1)
    rows, previous = [], None
    for checkpoint in kept:
        agent.load_state_dict(torch.load(checkpoint / "agent.pt", weights_only=False))
        agent.frozen_reward = None  # the live heads
        members = agent.segment_returns(buffer, starts, 1).float().numpy()  # (K_r, steps)
        mean = members.mean(0)
        row = dict(
            checkpoint=checkpoint.name,
            labels=len(agent.labels),
            mean=round(float(mean.mean()), 3),
            spread=round(float(mean.std()), 3),
            member_sd=round(float(members.std(0).mean()), 3),
            spearman_true=round(float(np.corrcoef(_ranks(mean), _ranks(true))[0, 1]), 3),
        )
        if previous is not None:
            row["corr_previous"] = round(float(np.corrcoef(mean, previous)[0, 1]), 3)
        rows.append(row)
        previous = mean
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, nargs="?", help="RUN/checkpoints/envNNNNNNN")
    parser.add_argument("--flip-rate", type=float, default=0.0)
    parser.add_argument("--screen", type=Path, metavar="RUN", help="a run with kept checkpoints")
    parser.add_argument("--drift", type=Path, metavar="RUN", help="a run with kept checkpoints")
    parser.add_argument("--select", type=Path, metavar="RUN", help="a run with kept checkpoints")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if sum(x is not None for x in (args.checkpoint, args.screen, args.drift, args.select)) != 1:
        parser.error("give one of a checkpoint, --screen RUN, --drift RUN and --select RUN")
    if not 0.0 <= args.flip_rate < 0.5:
        parser.error("--flip-rate must be in [0, 0.5)")
    torch.set_num_threads(args.threads)
    if args.screen:
        result = screen(args.screen)
    elif args.drift:
        result = drift(args.drift)
    elif args.select:
        result = select(args.select)
    else:
        result = fit(args.checkpoint, args.flip_rate)
    json.dump(result, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
