"""What one round of new labels does to a running UBP2 agent, with and without the encoder in
the reward re-fit.

From a run's checkpoint: evaluate (planning with β = 0, and π), ask the next round of queries
(the agent's own selection, the oracle answers), re-fit the reward ensemble
(`UBP2Agent.train_reward`) either on the reward heads and the encoder (the default) or on the
heads alone, then report how far the latents moved, how much Q(z, π(z)) changed, the reward
accuracy, and the evaluation again, right after the fit and after `--updates` joint updates.

    .venv/bin/python benchmarks/round_disruption.py \\
        benchmarks/results/learning/door-close-v3/ubp2/seed0 --episodes 6 --updates 500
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
from agent.envs import make_env
from agent.train import Trainer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.scratch_run import ask_one_round, resume_copy


def evaluate(trainer: Trainer, episodes: int, planning: bool, seed: int) -> float:
    r = trainer.config.run
    env = make_env(r.task, seed, r.action_repeat)
    wins = 0
    for _ in range(episodes):
        obs = env.reset()
        trainer.agent.start_episode()
        success = False
        while True:
            result = env.step(trainer.agent.eval_action(obs, planning))
            success = success or result.oracle.success
            obs = result.obs
            if result.truncated:
                break
        wins += success
    env.close()
    return wins / episodes


@torch.no_grad()
def probe(trainer: Trainer, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    model = trainer.agent.model
    z = model.encode(obs)
    q = model.Q(z, model.pi(z, deterministic=True)[0]).float().mean(0)
    return z.float(), q


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run folder with a checkpoint/")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--updates", type=int, default=500)
    parser.add_argument("--out", type=Path, default=Path("/tmp/round_disruption"))
    args = parser.parse_args()
    base = AgentConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    results = []
    for trains_encoder in (True, False):
        config = replace(
            base,
            run=replace(base.run, threads=1),
            optim=replace(base.optim, reward_trains_encoder=trains_encoder),
        )
        work = args.out / f"encoder-{trains_encoder}"
        trainer, feedback = resume_copy(args.run, work, config, "oracle", base.run.seed)
        agent, buffer = trainer.agent, trainer.buffer
        rng = np.random.default_rng(0)
        idx = rng.integers(0, buffer.size, size=2000)
        obs = torch.as_tensor(buffer.obs[idx], dtype=torch.float32)
        row = {"reward_trains_encoder": trains_encoder, "env_step": trainer.state.env_step}
        eval_seed = 50_000 + trainer.state.env_step
        row["plan_before"] = evaluate(trainer, args.episodes, True, eval_seed)
        row["pi_before"] = evaluate(trainer, args.episodes, False, eval_seed)
        row["accuracy_before"] = trainer._reward_accuracy()
        z0, q0 = probe(trainer, obs)
        ask_one_round(trainer, feedback)
        t0 = time.perf_counter()
        fit = agent.train_reward(buffer)
        row["fit_s"] = time.perf_counter() - t0
        row["fit_epochs"] = fit["reward_epochs"]
        z1, q1 = probe(trainer, obs)
        spread = (z0 - z0.mean(0)).square().sum(-1).mean().item()
        row["latent_shift"] = (z1 - z0).square().sum(-1).mean().item() / spread
        row["q_shift"] = ((q1 - q0).abs().mean() / q0.abs().mean()).item()
        row["accuracy_after_fit"] = trainer._reward_accuracy()
        row["plan_after_fit"] = evaluate(trainer, args.episodes, True, eval_seed)
        row["pi_after_fit"] = evaluate(trainer, args.episodes, False, eval_seed)
        for _ in range(args.updates):
            agent.update(buffer)
        _, q2 = probe(trainer, obs)
        row["q_shift_after_updates"] = ((q2 - q0).abs().mean() / q0.abs().mean()).item()
        row[f"plan_after_{args.updates}_updates"] = evaluate(
            trainer, args.episodes, True, eval_seed
        )
        row[f"pi_after_{args.updates}_updates"] = evaluate(trainer, args.episodes, False, eval_seed)
        results.append(row)
        print(json.dumps(row), flush=True)
        del trainer, agent
    (args.out / "results.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
