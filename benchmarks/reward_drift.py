"""How a round's reward fit fares over the joint updates that follow it, from grown or fresh heads.

Loads a UBP2/MBP checkpoint (model, optimisers, buffer, labels), makes the round's fit as the
trainer does (`UBP2Agent.train_reward`, encoder included as the run's config says) once from
the live heads as the checkpoint holds them (`grown`) and once from freshly initialised heads
(`fresh`, `--reward-fit-from fresh`), then runs the joint updates that the trainer makes until
the next round (`--updates`, by default one round's agent steps) on the checkpoint's buffer,
with the BT term of those updates weighted as the run's config says or as each of
`--reward-coefs` (0: the heads move only in the rounds' fits, while the encoder moves on), and
prints the ensemble's agreement with the true reward on 2,000 random held-out pairs of buffer
segments after the fit and every `--every` updates. No environment step is taken (the buffer
does not grow as it would in the run), nothing is written.

    .venv/bin/python benchmarks/reward_drift.py \\
        benchmarks/results/learning/door-close-v3/ubp2@mistake/seed2 --checkpoint \\
        benchmarks/results/learning/door-close-v3/ubp2@mistake/seed2/checkpoints/env0020000
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from agent.core.config import AgentConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.reward_by_episode import load_checkpoint
from benchmarks.reward_refit_bands import heldout_accuracy, learned_per_step


def accuracy(agent, buffer, seed: int) -> float:
    """The ensemble mean's agreement with the true reward on 2,000 random segment pairs (the
    same pairs for the same `seed`)."""
    learned = learned_per_step(agent, buffer)
    true = buffer.oracle_segment_returns(np.arange(buffer.size), 1)
    starts = buffer.valid_starts(agent.labels.length)
    length = agent.labels.length
    return heldout_accuracy(learned, true, length, starts, np.random.default_rng(seed))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a UBP2/MBP run folder")
    parser.add_argument("--checkpoint", type=Path, help="default: RUN/checkpoint")
    parser.add_argument(
        "--starts", nargs="+", choices=["grown", "fresh"], default=["grown", "fresh"]
    )
    parser.add_argument(
        "--reward-coefs",
        type=float,
        nargs="+",
        help="weights of the joint updates' BT term to try (default: the run's)",
    )
    parser.add_argument("--updates", type=int, help="default: one round's agent steps")
    parser.add_argument("--every", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    folder = args.checkpoint or args.run / "checkpoint"
    base = AgentConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    base = replace(
        base,
        model=replace(base.model, bf16=False),
        optim=replace(base.optim, compile=False),
        planner=replace(base.planner, compile=False),
    )
    r = base.run
    updates = args.updates or (
        base.query.round_every_env_steps // r.action_repeat * r.updates_per_agent_step
    )
    coefs = args.reward_coefs or [base.optim.reward_coef]
    for start, coef in [(s, c) for s in args.starts for c in coefs]:
        optim = replace(base.optim, reward_fit_from=start, reward_coef=coef)
        config = replace(base, optim=optim)
        agent, buffer = load_checkpoint(folder, config)
        torch.manual_seed(args.seed)
        before = accuracy(agent, buffer, args.seed)
        line = [f"{start:6s} BT weight {coef:g}, before the fit {before:.3f}"]
        fit = agent.train_reward(buffer)
        passes = fit["reward_epochs"]
        line.append(f"after it ({passes} passes) {accuracy(agent, buffer, args.seed):.3f}")
        clock = time.perf_counter()
        for done in range(1, updates + 1):
            agent.update(buffer)
            if done % args.every == 0 or done == updates:
                line.append(f"{done} updates {accuracy(agent, buffer, args.seed):.3f}")
        line.append(f"({time.perf_counter() - clock:.0f} s)")
        print(f"{len(agent.labels)} labels; " + "; ".join(line), flush=True)


if __name__ == "__main__":
    main()
