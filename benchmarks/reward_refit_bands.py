"""Is a flat learned reward at the top a matter of the fit or of the labels? Re-fit and see.

Loads a UBP2/MBP checkpoint (model, buffer, labels) and, for each variant, re-fits fresh reward
heads on the checkpoint's encoder (held fixed, so every variant sees the same features) as the
trainer fits after a round (`UBP2Agent.train_reward`), then prints the ensemble-mean learned
reward per step in each band of true reward per env step (`--bands`), over the whole buffer,
and the agreement with the true reward on random held-out pairs of the buffer.

Variants: `--penalties` (the logit penalty λ; the run's own is the default) and `--extra`
(that many more labels, each a pair of random segments that start at or after
`--extra-from-step` env steps, answered by the oracle: what labels asked where the policy went
after the switch would have taught the reward). The checkpoint's own reward heads come first,
as the reference. Offline: no environment step is taken, nothing is written.

    .venv/bin/python benchmarks/reward_refit_bands.py \\
        benchmarks/results/learning/door-close-v3/ubp2-novelty/seed1 --checkpoint \\
        benchmarks/results/learning/door-close-v3/ubp2-novelty/seed1/checkpoints/env0100000 \\
        --penalties 0.1 0.01 0 --extra 0 50 200 --extra-from-step 50000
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
    parser.add_argument("--bands", type=float, nargs="+", default=[0, 1, 2, 4, 6, 8, 10])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    folder = args.checkpoint or args.run / "checkpoint"
    base = AgentConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    base = replace(base, model=replace(base.model, bf16=False))
    penalties = args.penalties or [base.optim.reward_logit_penalty]
    repeat = base.run.action_repeat
    reference, buffer = load_checkpoint(folder, base)
    weights = torch.load(folder / "agent.pt", weights_only=False)
    n, length = buffer.size, reference.labels.length
    true = buffer.oracle_segment_returns(np.arange(n), 1)
    per_env_step = true / repeat
    masks = band_masks(per_env_step, args.bands)
    starts = buffer.valid_starts(length)
    head = "  ".join(f"[{lo:g},{hi:g})" for lo, hi, _ in masks)
    print(
        f"{len(reference.labels)} labels, {n} steps; steps per band: "
        + " ".join(str(int(m.sum())) for _, _, m in masks)
    )
    print(f"{'variant':28s}  {head}  held-out accuracy")

    def report(name: str, agent) -> None:
        learned = learned_per_step(agent, buffer)
        cells = "  ".join(
            f"{learned[m].mean():7.3f}" if m.any() else f"{'-':>7}" for _, _, m in masks
        )
        acc = heldout_accuracy(learned, true, length, starts, np.random.default_rng(args.seed))
        print(f"{name:28s}  {cells}  {acc:.3f}", flush=True)

    report("checkpoint's own heads", reference)
    obs_dim, action_dim = buffer.obs.shape[1], buffer.actions.shape[1]
    fresh_heads = build_agent(obs_dim, action_dim, base)
    fresh_heads = fresh_heads.model._reward.state_dict()
    for extra in args.extra:
        for penalty in penalties:
            config = replace(
                base,
                optim=replace(
                    base.optim, reward_logit_penalty=penalty, reward_trains_encoder=False
                ),
            )
            agent = build_agent(obs_dim, action_dim, config)  # buffer and weights read once
            agent.load_state_dict(weights)
            agent.model._reward.load_state_dict(fresh_heads)
            rng = np.random.default_rng(args.seed + 1)
            for pair, answer in oracle_pairs(
                buffer, length, extra, args.extra_from_step // repeat, rng
            ):
                agent.labels.add(pair, answer)
            fit = agent.train_reward(buffer)
            report(f"λ={penalty:g} +{extra} labels ({fit['reward_epochs']} passes)", agent)


if __name__ == "__main__":
    main()
