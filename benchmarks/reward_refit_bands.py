"""Is a flat learned reward at the top a matter of the fit or of the labels? Re-fit and see.

Loads a UBP2/MBP checkpoint (model, buffer, labels) and, for each variant, re-fits fresh reward
heads on the checkpoint's encoder (held fixed, so every variant sees the same features) as the
trainer fits after a round (`UBP2Agent.train_reward`), then prints the ensemble-mean learned
reward per step in each band of true reward per env step (`--bands`), over the whole buffer,
and the agreement with the true reward on random held-out pairs of the buffer.

Variants: `--penalties` (the logit penalty λ; the run's own is the default), `--extra`
(that many more labels, each a pair of random segments that start at or after
`--extra-from-step` env steps, answered by the oracle: what labels asked where the policy went
after the switch would have taught the reward), `--answers` (the checkpoint's own pairs as the
teacher answered them, `given`, or answered again by the oracle, `oracle`: what a teacher's
flipped labels cost the fit), `--ties` (exact ties as answered, `kept`: the scripted teachers
say FIRST there, as B-Pref does; or `equal`: what that rule costs the fit) and `--reward-epochs`
(the most passes of a fit; the run's own is the default). The labels' agreement with the oracle
is printed first, over all pairs and over the pairs with both segments in the top tenth of the
true segment return, then the checkpoint's own reward heads, as the reference. Offline: no
environment step is taken, nothing is written.

`--buffer-from LATER` scores every variant on a later checkpoint's buffer of the same run (the
fits read the same labelled transitions, which a later buffer holds unchanged): what the reward
fitted at the checkpoint pays the states the agent went on to reach. `--split-env-step N` adds
the bands and the held-out accuracy over the steps before env step N and over those from it on.
`--min-with-own` also reports, for each variant, the per-step lower of its reward and the
checkpoint's own heads' (ensemble means).

    .venv/bin/python benchmarks/reward_refit_bands.py \\
        benchmarks/results/learning/door-close-v3/ubp2-novelty/seed1 --checkpoint \\
        benchmarks/results/learning/door-close-v3/ubp2-novelty/seed1/checkpoints/env0100000 \\
        --penalties 0.1 0.01 0 --extra 0 50 200 --extra-from-step 50000
    .venv/bin/python benchmarks/reward_refit_bands.py RUN --checkpoint CHECKPOINT \\
        --answers given oracle --ties kept equal --reward-epochs 10 100
    .venv/bin/python benchmarks/reward_refit_bands.py RUN --checkpoint RUN/checkpoints/env0050000 \\
        --buffer-from RUN/checkpoints/env0100000 --split-env-step 50000
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig
from agent.preferences import Answer, Choice, QueryPair, Segment
from agent.train import build_agent

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.branch_compare import band_masks
from benchmarks.reward_by_episode import load_checkpoint


def oracle_pairs(buffer: ReplayBuffer, length: int, count: int, first_index: int, rng):
    """`count` oracle-answered pairs of random segments starting at or after `first_index`."""
    starts = buffer.valid_starts(length)
    starts = starts[starts >= first_index]
    out = []
    for i in range(count):
        a, b = rng.choice(starts, size=2, replace=False)
        ra, rb = buffer.oracle_segment_returns(np.array([a, b]), length)
        choice = Choice.EQUAL if ra == rb else (Choice.SECOND if rb > ra else Choice.FIRST)
        pair = QueryPair(10**9 + i, Segment(int(a), length), Segment(int(b), length))
        out.append((pair, Answer(pair.query_id, choice)))
    return out


@torch.no_grad()
def learned_per_step(agent, buffer: ReplayBuffer) -> np.ndarray:
    n = buffer.size
    obs, actions = torch.as_tensor(buffer.obs[:n]), torch.as_tensor(buffer.actions[:n])
    out = []
    for begin in range(0, n, 4096):
        z = agent.model.encode(obs[begin : begin + 4096])
        out.append(agent.model.reward(z, actions[begin : begin + 4096]).float().mean(0))
    return torch.cat(out).numpy()


def oracle_targets(buffer: ReplayBuffer, labels) -> tuple[np.ndarray, np.ndarray]:
    """The oracle's target for each labelled pair (1 = second better, 0.5 = tie) and both
    segments' true returns, shape (M, 2)."""
    first, second, _, _ = labels.arrays()
    returns = np.stack(
        [
            buffer.oracle_segment_returns(first, labels.length),
            buffer.oracle_segment_returns(second, labels.length),
        ],
        axis=1,
    )
    targets = np.where(returns[:, 1] > returns[:, 0], 1.0, 0.0)
    targets[returns[:, 0] == returns[:, 1]] = 0.5
    return targets.astype(np.float32), returns


def label_agreement(
    buffer: ReplayBuffer, labels, starts, oracle: np.ndarray, returns: np.ndarray
) -> None:
    """Print how often the labels agree with the oracle, overall and on top-tenth pairs.

    An exact tie has no right answer (the scripted teachers say FIRST, as B-Pref does), so ties
    are counted apart and left out of the agreement. `oracle`, `returns`: `oracle_targets`."""
    given = np.asarray(labels.targets, np.float32)
    top = np.quantile(buffer.oracle_segment_returns(starts, labels.length), 0.9)
    both_top = (returns >= top).all(axis=1)
    tie = returns[:, 0] == returns[:, 1]
    gap = np.abs(returns[:, 0] - returns[:, 1])
    for name, mask in (("all pairs", np.ones_like(both_top)), ("both in top tenth", both_top)):
        ranked = mask & ~tie
        agree = given[ranked] == oracle[ranked]
        print(
            f"labels, {name}: {int(mask.sum())}, of them exact ties {int((mask & tie).sum())}; "
            f"the rest agree with the oracle {agree.mean() if ranked.any() else float('nan'):.3f}"
            f", median return gap {np.median(gap[ranked]) if ranked.any() else float('nan'):.1f}"
        )


def heldout_accuracy(learned: np.ndarray, true: np.ndarray, length: int, starts, rng) -> float:
    """Agreement with the oracle on 2,000 random pairs of segments (ties dropped)."""
    pairs = rng.choice(starts, size=(2000, 2))
    csum_l = np.concatenate([[0.0], np.cumsum(learned)])
    csum_t = np.concatenate([[0.0], np.cumsum(true)])
    seg_l = csum_l[pairs + length] - csum_l[pairs]
    seg_t = csum_t[pairs + length] - csum_t[pairs]
    keep = seg_t[:, 0] != seg_t[:, 1]
    agree = (seg_l[:, 0] > seg_l[:, 1]) == (seg_t[:, 0] > seg_t[:, 1])
    return float(agree[keep].mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a UBP2/MBP run folder")
    parser.add_argument("--checkpoint", type=Path, help="default: RUN/checkpoint")
    parser.add_argument("--penalties", type=float, nargs="+", help="λ values (default: the run's)")
    parser.add_argument("--extra", type=int, nargs="+", default=[0], help="extra oracle labels")
    parser.add_argument("--extra-from-step", type=int, default=0, help="env step they start at")
    parser.add_argument(
        "--answers",
        nargs="+",
        choices=["given", "oracle"],
        default=["given"],
        help="the checkpoint's labels as the teacher gave them, or answered again by the oracle",
    )
    parser.add_argument(
        "--ties",
        nargs="+",
        choices=["kept", "equal"],
        default=["kept"],
        help="exact ties as answered (the oracle teacher's FIRST for --answers oracle), or EQUAL",
    )
    parser.add_argument(
        "--reward-epochs", type=int, nargs="+", help="most passes per fit (default: the run's)"
    )
    parser.add_argument(
        "--buffer-from", type=Path, help="score on this later checkpoint's buffer of the run"
    )
    parser.add_argument(
        "--split-env-step", type=int, help="also report the steps before and from this env step"
    )
    parser.add_argument(
        "--min-with-own",
        action="store_true",
        help="also report each variant's per-step minimum with the checkpoint's own heads",
    )
    parser.add_argument("--bands", type=float, nargs="+", default=[0, 1, 2, 4, 6, 8, 10])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    folder = args.checkpoint or args.run / "checkpoint"
    base = AgentConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    base = replace(base, model=replace(base.model, bf16=False))
    penalties = args.penalties or [base.optim.reward_logit_penalty]
    most_passes = args.reward_epochs or [base.optim.reward_epochs]
    repeat = base.run.action_repeat
    reference, buffer = load_checkpoint(folder, base)
    if args.buffer_from is not None:
        later, held = ReplayBuffer.from_file(args.buffer_from / "buffer.npz"), buffer.size
        if later.size < held or not np.array_equal(later.obs[:held], buffer.obs[:held]):
            sys.exit(f"{args.buffer_from} is not a later checkpoint of the same run")
        buffer = later
    weights = torch.load(folder / "agent.pt", weights_only=False)
    n, length = buffer.size, reference.labels.length
    true = buffer.oracle_segment_returns(np.arange(n), 1)
    per_env_step = true / repeat
    masks = band_masks(per_env_step, args.bands)
    starts = buffer.valid_starts(length)
    parts = [("all", np.ones(n, dtype=bool))]
    if args.split_env_step is not None:
        before = np.arange(n) < args.split_env_step // repeat
        parts += [(f"<{args.split_env_step}", before), (f">={args.split_env_step}", ~before)]
    head = "  ".join(f"[{lo:g},{hi:g})" for lo, hi, _ in masks)
    print(
        f"{len(reference.labels)} labels, {n} steps; steps per band: "
        + " ".join(str(int(m.sum())) for _, _, m in masks)
    )
    print(f"{'variant':44s}  {'steps':>8}  {head}  held-out accuracy")

    own: list[np.ndarray] = []  # the checkpoint's own heads' reward per step (the first report)

    def report(name: str, agent) -> None:
        learned = learned_per_step(agent, buffer)
        print_rows(name, learned)
        if not own:
            own.append(learned)
        elif args.min_with_own:
            print_rows(f"{name}, min with own", np.minimum(learned, own[0]))

    def print_rows(name: str, learned: np.ndarray) -> None:
        for part, in_part in parts:
            cells = "  ".join(
                f"{learned[m & in_part].mean():7.3f}" if (m & in_part).any() else f"{'-':>7}"
                for _, _, m in masks
            )
            acc = heldout_accuracy(
                learned, true, length, starts[in_part[starts]], np.random.default_rng(args.seed)
            )
            print(f"{name:44s}  {part:>8}  {cells}  {acc:.3f}", flush=True)

    oracle, returns = oracle_targets(buffer, reference.labels)  # the same labels every variant
    tie = returns[:, 0] == returns[:, 1]
    label_agreement(buffer, reference.labels, starts, oracle, returns)
    report("checkpoint's own heads", reference)
    obs_dim, action_dim = buffer.obs.shape[1], buffer.actions.shape[1]
    fresh_heads = build_agent(obs_dim, action_dim, base)
    fresh_heads = fresh_heads.model._reward.state_dict()
    variants = [
        (a, t, e, p, n)
        for a in args.answers
        for t in args.ties
        for e in args.extra
        for p in penalties
        for n in most_passes
    ]
    for answers, ties, extra, penalty, passes in variants:
        config = replace(
            base,
            optim=replace(
                base.optim,
                reward_logit_penalty=penalty,
                reward_trains_encoder=False,
                reward_epochs=passes,
            ),
        )
        agent = build_agent(obs_dim, action_dim, config)  # buffer and weights read once
        agent.load_state_dict(weights)
        agent.model._reward.load_state_dict(fresh_heads)
        if (answers, ties) != ("given", "kept"):
            targets = oracle if answers == "oracle" else np.asarray(agent.labels.targets)
            targets = np.where(tie, 0.5 if ties == "equal" else 0.0, targets)  # 0.0: FIRST
            state = agent.labels.state_dict()
            state["targets"] = targets.tolist()
            agent.labels.load_state_dict(state)
        rng = np.random.default_rng(args.seed + 1)
        for pair, answer in oracle_pairs(
            buffer, length, extra, args.extra_from_step // repeat, rng
        ):
            agent.labels.add(pair, answer)
        fit = agent.train_reward(buffer)
        name = f"{answers}, ties {ties}, λ={penalty:g} +{extra} ({fit['reward_epochs']} passes)"
        report(name, agent)


if __name__ == "__main__":
    main()
