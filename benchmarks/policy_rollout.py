"""Where a run's policy takes the robot, and what its learned reward says about it.

Loads a run's checkpoint and plays greedy π episodes (the mean action) on fresh goals of the
run's task. Every `--every` agent steps it prints the hand position (observation 0:3), the
first object's position (4:7), the goal (36:39), the true return so far and the
ensemble-mean learned reward of the state and π's action. For Meta-World tasks only; used in
`docs/benchmarks.md` to tell a policy that does the task from one that parks where the learned
reward saturates. With `--plan` it acts as a planning-phase training episode does instead:
the optimistic planner with the checkpoint's tuned β and exploration noise; `--beta-scale 0`
plans the same way with every β = 0 (does the bonus or the learned reward lead it there?).

    .venv/bin/python benchmarks/policy_rollout.py \\
        benchmarks/results/learning/door-close-v3/ubp2/seed1
"""

from __future__ import annotations

import argparse
import json
from dataclasses import astuple
from pathlib import Path

import numpy as np
import torch

from agent.core.agent import UBP2Agent
from agent.core.bonus import Betas
from agent.core.config import AgentConfig
from agent.envs import make_env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a UBP2 or MBP run folder with a checkpoint/")
    parser.add_argument("--checkpoint", type=Path, help="default: RUN/checkpoint")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--every", type=int, default=50, help="agent steps between lines")
    parser.add_argument("--goal-seed", type=int, default=777)
    parser.add_argument(
        "--plan", action="store_true", help="act with the optimistic planner, not with π"
    )
    parser.add_argument(
        "--beta-scale",
        type=float,
        default=1.0,
        help="with --plan: multiply the tuned β by this (0 plans as MBP does, noise kept)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = AgentConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    env = make_env(config.run.task, args.goal_seed, config.run.action_repeat)
    agent = UBP2Agent(env.spec.obs_dim, env.spec.action_dim, config)
    folder = args.checkpoint or args.run / "checkpoint"
    agent.load_state_dict(torch.load(folder / "agent.pt", weights_only=False))
    model = agent.model
    if args.beta_scale != 1.0:
        tuned = agent.tuner.betas
        agent.tuner.betas = lambda: Betas(*(args.beta_scale * b for b in astuple(tuned())))
    for episode in range(args.episodes):
        obs, step, total, success = env.reset(), 0, 0.0, False
        agent.start_episode()
        while True:
            if step % args.every == 0:
                with torch.no_grad():
                    z = model.encode(torch.as_tensor(obs, dtype=torch.float32)[None])
                    reward = model.reward(z, model.pi(z, deterministic=True)[0]).float().mean()
                print(
                    f"episode {episode} step {step:3d}  hand {np.round(obs[:3], 3)}  "
                    f"object {np.round(obs[4:7], 3)}  goal {np.round(obs[36:39], 3)}  "
                    f"true return {total:7.1f}  learned reward {reward.item():.3f}"
                    + (f"  β {agent.betas}" if args.plan else "")
                )
            action = agent.plan(obs) if args.plan else agent.policy_action(obs, explore=False)
            result = env.step(action)
            obs, step = result.obs, step + 1
            total += result.oracle.true_reward
            success = success or result.oracle.success
            if result.truncated:
                break
        print(f"episode {episode}: true return {total:.1f}, success {success}")
    env.close()


if __name__ == "__main__":
    main()
