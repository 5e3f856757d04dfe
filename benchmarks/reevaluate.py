"""Re-evaluate a learning grid's kept checkpoints with more episodes, on goals shared by every run.

The trainer evaluates with 3 episodes per point (planning evaluations cost about 16 s each on
one thread), so one episode moves a seed's figure by 0.33. This loads every checkpoint a run
kept (`--keep-checkpoints` writes `RUN/checkpoints/envNNNNNNN/`) and plays `--episodes`
evaluation episodes exactly as the trainer's `_evaluate` does (`eval_action`: no bonus, no
noise; UBP2/MBP plan while they were planning at that checkpoint and act with π after the
budget switch). Every run and checkpoint sees the same goal sequence (`--goal-seed`), so
methods are compared on the same goals.

Results go to `OUT/TASK/METHOD/seedS.csv`, one row per checkpoint; checkpoints already there
are skipped, so an interrupted run resumes. At the end it prints, per task and method, the
mean success over seeds at each step (with 3 seeds the IQM is the mean) and each seed's figure.

    .venv/bin/python benchmarks/reevaluate.py benchmarks/results/learning \\
        --tasks door-close-v3 --methods ubp2 mbp --from-step 50000 --episodes 20
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from agent.core.config import AgentConfig
from agent.envs import make_env
from agent.train import build_agent

FIELDS = ("env_step", "phase", "episodes", "successes", "success", "mean_return", "wall_s")


def evaluate(run: Path, checkpoint: Path, episodes: int, goal_seed: int) -> dict:
    config = AgentConfig.from_dict(json.loads((run / "config.json").read_text()))
    state = json.loads((checkpoint / "trainer.json").read_text())["state"]
    env = make_env(config.run.task, goal_seed, config.run.action_repeat)
    agent = build_agent(env.spec.obs_dim, env.spec.action_dim, config)
    agent.load_state_dict(torch.load(checkpoint / "agent.pt", weights_only=False))
    planning = bool(state["planning"]) and state["env_step"] > config.run.seed_env_steps
    start = time.perf_counter()
    successes, returns = [], []
    for _ in range(episodes):
        obs, success, total = env.reset(), False, 0.0
        agent.start_episode()
        while True:
            result = env.step(agent.eval_action(obs, planning))
            success = success or result.oracle.success
            total += result.oracle.true_reward
            obs = result.obs
            if result.truncated:
                break
        successes.append(success)
        returns.append(total)
    env.close()
    return {
        "env_step": state["env_step"],
        "phase": "plan" if planning else "policy",
        "episodes": episodes,
        "successes": int(np.sum(successes)),
        "success": f"{np.mean(successes):.3f}",
        "mean_return": f"{np.mean(returns):.1f}",
        "wall_s": f"{time.perf_counter() - start:.1f}",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, help="a grid's folder: TASK/METHOD/seedS/")
    parser.add_argument("--tasks", nargs="+", required=True)
    parser.add_argument("--methods", nargs="+", required=True)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--from-step", type=int, default=0, help="skip earlier checkpoints")
    parser.add_argument("--goal-seed", type=int, default=50_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/reevaluate"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    table: dict[tuple[str, str], dict[int, dict[int, float]]] = defaultdict(dict)
    for task in args.tasks:
        for method in args.methods:
            for seed in args.seeds:
                run = args.results / task / method / f"seed{seed}"
                kept = sorted((run / "checkpoints").glob("env*"))
                path = args.out / task / method / f"seed{seed}.csv"
                done = _read(path)
                for checkpoint in kept:
                    step = int(checkpoint.name[3:])
                    if step < args.from_step or step in done:
                        continue
                    row = evaluate(run, checkpoint, args.episodes, args.goal_seed)
                    _append(path, row)
                    done[step] = row
                    print(f"{task} {method} seed {seed} {step:>7,}: {row['success']}", flush=True)
                table[task, method][seed] = {
                    s: float(r["success"]) for s, r in done.items() if s >= args.from_step
                }
    print(_markdown(table, args.episodes))


def _read(path: Path) -> dict[int, dict]:
    if not path.exists():
        return {}
    return {int(row["env_step"]): row for row in csv.DictReader(path.open())}


def _append(path: Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def _markdown(table: dict[tuple[str, str], dict[int, dict[int, float]]], episodes: int) -> str:
    steps = sorted({s for seeds in table.values() for by in seeds.values() for s in by})
    head = " | ".join(f"{s // 1000}k" for s in steps)
    lines = [
        f"Evaluation success, {episodes} episodes per point: mean over seeds "
        "(seeds' figures in brackets)",
        "",
        f"| task | method | {head} |",
        "|---|---|" + "---|" * len(steps),
    ]
    for (task, method), seeds in table.items():
        cells = []
        for s in steps:
            values = [by[s] for by in seeds.values() if s in by]
            if len(values) < len(seeds) or not values:
                cells.append("–")
                continue
            each = ", ".join(f"{v:.2f}" for v in values)
            cells.append(f"{np.mean(values):.2f} ({each})")
        lines.append(f"| {task} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
