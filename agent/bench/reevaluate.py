"""`ubp2 bench reevaluate`: re-play a grid's kept checkpoints with more evaluation episodes.

The trainer evaluates with 3 episodes per point (a planning evaluation costs about 16 s an
episode on one thread), so one episode moves a seed's figure by 0.33. This loads every
checkpoint a run kept (`ubp2 train --keep-checkpoints` writes `RUN/checkpoints/envNNNNNNN/`)
and plays `episodes` evaluation episodes exactly as the trainer's evaluation does
(`eval_action`: no bonus, no noise; UBP2/MBP plan if they were planning at that checkpoint and
act with π after the budget switch). Every run and checkpoint sees one goal sequence
(`goal_seed`), so methods are compared on the same goals.

`act` changes how UBP2 and MBP act: "plan" plans at every checkpoint (with β = 0) and
"policy" acts with π at every checkpoint, so the planner and the policy it trains can be
compared on the same weights and goals; "sample" acts with π's sampled actions (every
method), as the training episodes after the budget switch do, so π's mean and its noisy
actions can be compared too (the CLI writes each to its own folder).

Results go to `OUT/TASK/LABEL/seedS.csv`, one row per checkpoint. Checkpoints already there
are skipped, so an interrupted re-evaluation resumes (whatever episode count and goal seed
made the row; delete a CSV to redo its run with other settings). `ubp2 bench report` adds a table of
these figures (IQM over seeds with bootstrap CIs) when the folder exists.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from agent.runfolder import MARKER

FIELDS = ("env_step", "phase", "episodes", "successes", "success", "mean_return", "wall_s")


def evaluate_checkpoint(
    agent, config, checkpoint: Path, episodes: int, goal_seed: int, act: str = "trainer"
) -> dict:
    """One CSV row: `episodes` evaluation episodes of `agent` (built for the run's `config`)
    with the weights saved in `checkpoint`. UBP2/MBP act as the trainer's evaluation did at
    the checkpoint (`act` "trainer"), always plan ("plan") or always use π's mean action
    ("policy"); with "sample" every method acts with π's sampled actions."""
    from agent.train import LoopState, evaluate, evaluation_plans

    state = LoopState(**json.loads((checkpoint / MARKER).read_text())["state"])
    if act != "trainer":
        state = replace(state, planning=act == "plan")
    agent.load_state_dict(torch.load(checkpoint / "agent.pt", weights_only=False))
    start = time.perf_counter()
    successes, returns = evaluate(agent, config, state, goal_seed, episodes, act == "sample")
    return {
        "env_step": state.env_step,
        "phase": "plan" if evaluation_plans(state, config.run) else "policy",
        "episodes": episodes,
        "successes": int(np.sum(successes)),
        "success": f"{np.mean(successes):.3f}",
        "mean_return": f"{np.mean(returns):.1f}",
        "wall_s": f"{time.perf_counter() - start:.1f}",
    }


def reevaluate(
    results: Path,
    out: Path,
    runs: Iterable[tuple[str, str, int]],
    episodes: int,
    from_step: int = 0,
    goal_seed: int = 50_000,
    report: Callable[[str, str, int, dict], None] | None = None,
    act: str = "trainer",
) -> int:
    """Evaluate every kept checkpoint at or after `from_step` of each (task, label, seed) run
    that `out` does not have yet; returns how many it evaluated."""
    from agent.core.config import AgentConfig
    from agent.envs import make_env
    from agent.train import build_agent

    count = 0
    for task, label, seed in runs:
        run = results / task / label / f"seed{seed}"
        path = out / task / label / f"seed{seed}.csv"
        done = read(path)
        todo = [
            c
            for c in sorted((run / "checkpoints").glob("env*"))
            if (step := int(c.name.removeprefix("env"))) >= from_step and step not in done
        ]
        if not todo:
            continue
        # One agent per run (so a planner compiles once); each checkpoint loads its weights.
        config = AgentConfig.from_dict(json.loads((run / "config.json").read_text()))
        env = make_env(config.run.task, goal_seed, config.run.action_repeat)
        agent = build_agent(env.spec.obs_dim, env.spec.action_dim, config)
        env.close()
        for checkpoint in todo:
            row = evaluate_checkpoint(agent, config, checkpoint, episodes, goal_seed, act)
            _append(path, row)
            count += 1
            if report:
                report(task, label, seed, row)
    return count


def read(path: Path) -> dict[int, dict[str, str]]:
    """env step -> CSV row, from one run's re-evaluation CSV ({} when there is none)."""
    if not path.exists():
        return {}
    return {int(r["env_step"]): r for r in csv.DictReader(path.open())}


def load(out: Path) -> dict[tuple[str, str], dict[int, dict[int, dict[str, str]]]]:
    """(task, label) -> seed -> env step -> CSV row, for every CSV under `out`."""
    found: dict[tuple[str, str], dict[int, dict[int, dict[str, str]]]] = {}
    for path in sorted(out.glob("*/*/seed*.csv")):
        task, label = path.parent.parent.name, path.parent.name
        found.setdefault((task, label), {})[int(path.stem.removeprefix("seed"))] = read(path)
    return found


def _append(path: Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        if new:
            writer.writeheader()
        writer.writerow(row)
