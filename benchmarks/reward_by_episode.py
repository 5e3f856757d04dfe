"""What a run's learned reward says about each episode in its replay buffer.

Loads a checkpoint (model and buffer) and prints, per episode: the true reward per step, the
ensemble-mean learned reward per step, the std over reward members (averaged over steps),
how many labelled segments start in it, and whether it succeeded; then the correlation of
true and learned reward over all steps. Used in `docs/benchmarks.md` to tell a reward model
that ranks the buffer's episodes from one that has saturated at the tanh ceiling on them.

    .venv/bin/python benchmarks/reward_by_episode.py \\
        benchmarks/results/learning/door-close-v3/mbp/seed2 --checkpoint \\
        benchmarks/results/learning/door-close-v3/mbp/seed2/checkpoints/env0020000
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from agent.core.agent import UBP2Agent
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a UBP2 or MBP run folder")
    parser.add_argument("--checkpoint", type=Path, help="default: RUN/checkpoint")
    args = parser.parse_args()
    torch.set_num_threads(1)
    folder = args.checkpoint or args.run / "checkpoint"
    config = AgentConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    with np.load(folder / "buffer.npz") as stored:
        capacity, obs_dim = stored["obs"].shape
        action_dim, snapshot_dim = stored["actions"].shape[1], stored["snapshots"].shape[1]
        succeeded = stored["oracle_success"]
    buffer = ReplayBuffer(capacity, obs_dim, action_dim, snapshot_dim)
    buffer.load(folder / "buffer.npz")
    agent = UBP2Agent(obs_dim, action_dim, config)
    agent.load_state_dict(torch.load(folder / "agent.pt", weights_only=False))
    n = buffer.size
    with torch.no_grad():
        z = agent.model.encode(torch.as_tensor(buffer.obs[:n]))
        learned = agent.model.reward(z, torch.as_tensor(buffer.actions[:n])).float().numpy()
    first, second, _, _ = agent.labels.arrays()
    labelled = np.bincount(
        buffer.episode[np.concatenate([first, second])], minlength=buffer.episode[:n].max() + 1
    )
    true = buffer.oracle_segment_returns(np.arange(n), 1)
    episodes = buffer.episode[:n]
    print(f"{len(first)} labelled pairs; {n} transitions")
    print("episode  true/step  learned/step  member std  labelled segments  success")
    for e in np.unique(episodes):
        mask = episodes == e
        success = bool(succeeded[mask].any())
        print(
            f"{e:7d}  {true[mask].mean():9.2f}  {learned[:, mask].mean():12.3f}  "
            f"{learned[:, mask].std(0).mean():10.3f}  {labelled[e]:17d}  {success}"
        )
    print(
        f"correlation of true and learned reward over steps: "
        f"{np.corrcoef(true, learned.mean(0))[0, 1]:.3f}"
    )


if __name__ == "__main__":
    main()
