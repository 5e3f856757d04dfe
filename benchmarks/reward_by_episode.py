"""What a run's learned reward says about each episode in its replay buffer.

Loads a checkpoint (model and buffer) and prints, per episode: the true reward per step, the
ensemble-mean learned reward per step, the std over reward members (averaged over steps),
how many labelled segments start in it, and whether it succeeded; then the correlation of
true and learned reward over all steps, and the mean learned reward of the steps in each band
of true reward per env step (`--bands`), with how many labelled segments reach each band;
`--split-env-step N` adds that table for the steps before env step N and for those after.
Used in `docs/benchmarks.md` to tell a reward model that ranks the buffer's episodes from one
that has saturated at the tanh ceiling on them, and to ask whether a reward model ranks the
rare high-reward steps (a door opening) above the common plateau below them (the hand on the
handle). Works for UBP2/MBP runs and for the PEBBLE/RUNE/MRN baselines; with
`--reward-after-switch frozen` it reads the reward copied at the switch, the one the TD target uses.

    .venv/bin/python benchmarks/reward_by_episode.py \\
        benchmarks/results/learning/door-close-v3/mbp/seed2 --checkpoint \\
        benchmarks/results/learning/door-close-v3/mbp/seed2/checkpoints/env0020000
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig
from agent.train import build_agent

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.branch_compare import band_masks

BAND_HEADER = "true reward/env step  steps  learned/step  member std  labelled segments reaching it"


def load_checkpoint(folder: Path, config: AgentConfig):
    """The agent (built for `config`, with the checkpoint's weights) and replay buffer of a
    checkpoint folder."""
    buffer = ReplayBuffer.from_file(folder / "buffer.npz")
    obs_dim, action_dim = buffer.obs.shape[1], buffer.actions.shape[1]
    agent = build_agent(obs_dim, action_dim, config)
    agent.load_state_dict(torch.load(folder / "agent.pt", weights_only=False))
    return agent, buffer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run folder (any method)")
    parser.add_argument("--checkpoint", type=Path, help="default: RUN/checkpoint")
    parser.add_argument(
        "--bands",
        type=float,
        nargs="+",
        default=[0, 1, 2, 4, 8, 10],
        help="edges of the true-reward bands, per env step (Meta-World: 0 to 10)",
    )
    parser.add_argument(
        "--split-env-step",
        type=int,
        help="also give the band table for the buffer's steps before this env step and for "
        "those from it on (what the learned reward pays for what the agent added later)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    folder = args.checkpoint or args.run / "checkpoint"
    config = AgentConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    agent, buffer = load_checkpoint(folder, config)
    with np.load(folder / "buffer.npz") as stored:
        succeeded = stored["oracle_success"]
    n = buffer.size
    obs, actions = torch.as_tensor(buffer.obs[:n]), torch.as_tensor(buffer.actions[:n])
    with torch.no_grad():
        if hasattr(agent, "model"):  # UBP2, MBP: the reward heads on the latent
            model = agent.model  # the reward the TD target uses: the switch's copy if any
            if agent.frozen_reward is not None:
                model = agent.frozen_reward
                print("reward: the encoder and reward heads frozen at the budget switch")
            learned = model.reward(model.encode(obs), actions).float().numpy()
        else:  # the model-free baselines' reward ensemble on raw observations
            learned = agent.reward_model(obs, actions).float().numpy()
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
    # Bands of true reward per env step (the buffer's steps are action_repeat env steps).
    per_env_step = true / config.run.action_repeat
    starts = np.concatenate([first, second])
    segment_peak = np.array([per_env_step[s : s + agent.labels.length].max() for s in starts])
    parts = [("all steps", np.ones(n, dtype=bool))]
    if args.split_env_step is not None:
        before = np.arange(n) < args.split_env_step // config.run.action_repeat
        parts += [
            (f"steps before env step {args.split_env_step}", before),
            (f"steps from env step {args.split_env_step} on", ~before),
        ]
    for title, part in parts:
        if len(parts) > 1:
            print(title)
        print(BAND_HEADER)
        for low, high, band_mask in band_masks(per_env_step, args.bands):
            mask = band_mask & part
            mean = f"{learned[:, mask].mean():12.3f}" if mask.any() else f"{'-':>12}"
            std = f"{learned[:, mask].std(0).mean():10.3f}" if mask.any() else f"{'-':>10}"
            reaching = int((segment_peak >= low).sum())
            band = f"[{low:5.2f}, {high:5.2f}{']' if high == args.bands[-1] else ')'}"
            print(f"{band:20s}  {mask.sum():5d}  {mean}  {std}  {reaching:8d}")


if __name__ == "__main__":
    main()
