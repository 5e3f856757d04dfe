"""UBP2 against MBP with the oracle teacher: success against environment steps.

    .venv/bin/python benchmarks/learning.py run [--tasks ...] [--methods ...] [--seeds ...]
    .venv/bin/python benchmarks/learning.py report [--write-docs]

`run` trains every (task, method, seed) not yet finished, `--parallel` at a time, each through
`ubp2 train --resume` into benchmarks/results/learning/TASK/METHOD/seedS/, so an interrupted
grid continues where it stopped. `report` reads every metrics.csv, plots mean evaluation
success (with the spread over seeds) against environment steps to docs/img/learning.png and
tabulates it at fixed steps.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from docs_section import write_section

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "learning"
PLOT = ROOT / "docs" / "img" / "learning.png"
UBP2 = ROOT / ".venv" / "bin" / "ubp2"

# Budgets per task (RUNE's smaller setting where it has one) and queries per round.
TASK_SETTINGS: dict[str, dict[str, int]] = {
    "door-close-v3": {"budget": 500, "queries_per_round": 50},
    "window-close-v3": {"budget": 500, "queries_per_round": 50},
    "drawer-open-v3": {"budget": 1000, "queries_per_round": 100},
    "door-open-v3": {"budget": 1000, "queries_per_round": 100},
}


def run_dir(task: str, method: str, seed: int) -> Path:
    return RESULTS / task / method / f"seed{seed}"


def command(task: str, method: str, seed: int, env_steps: int, threads: int) -> list[str]:
    settings = TASK_SETTINGS.get(task, {"budget": 500, "queries_per_round": 50})
    return [
        str(UBP2),
        "train",
        "--task", task,
        "--method", method,
        "--seed", str(seed),
        "--env-steps", str(env_steps),
        "--budget", str(settings["budget"]),
        "--queries-per-round", str(settings["queries_per_round"]),
        "--threads", str(threads),
        "--out", str(run_dir(task, method, seed)),
        "--resume",
        "--no-progress",
    ]  # fmt: skip


def run_grid(args: argparse.Namespace) -> None:
    pending = [  # seeds outermost, so every method gets its first seed early
        (t, m, s)
        for s, t, m in itertools.product(args.seeds, args.tasks, args.methods)
        if not (run_dir(t, m, s) / "summary.json").exists()
    ]
    running: list[tuple[subprocess.Popen, tuple, object]] = []
    while pending or running:
        while pending and len(running) < args.parallel:
            job = pending.pop(0)
            out = run_dir(*job)
            out.mkdir(parents=True, exist_ok=True)
            log = (out / "train.log").open("a")
            cmd = command(*job, args.env_steps, args.threads)
            print("start", " ".join(cmd[1:]), flush=True)
            running.append((subprocess.Popen(cmd, stdout=log, stderr=log), job, log))
        time.sleep(5)
        for proc, job, log in list(running):
            if proc.poll() is not None:
                log.close()
                running.remove((proc, job, log))
                print(
                    "done" if proc.returncode == 0 else f"failed ({proc.returncode})",
                    *job,
                    flush=True,
                )


def load_curves() -> dict[tuple[str, str], dict[int, list[tuple[int, float, float]]]]:
    """(task, method) -> seed -> [(env_step, eval_success, reward_accuracy)]."""
    curves: dict = {}
    for path in sorted(RESULTS.glob("*/*/seed*/metrics.csv")):
        seed = int(path.parent.name.removeprefix("seed"))
        method, task = path.parent.parent.name, path.parent.parent.parent.name
        rows = [r for r in csv.DictReader(path.open()) if r["eval_success"]]
        points = [
            (int(r["env_step"]), float(r["eval_success"]), float(r["reward_accuracy"]))
            for r in rows
        ]
        if points:  # a run that has not evaluated yet has nothing to show
            curves.setdefault((task, method), {})[seed] = points
    return curves


def _wall_hours_per_10k(folder: Path) -> float:
    last = list(csv.DictReader((folder / "metrics.csv").open()))[-1]
    return float(last["wall_s"]) / max(int(last["env_step"]), 1) * 10_000 / 3600


def report(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = load_curves()
    tasks = sorted({t for t, _ in curves})
    if not tasks:
        sys.exit("no results under benchmarks/results/learning yet")
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    lines = [
        "Oracle teacher; evaluation success (3 episodes, exploitation: β = 0, no noise) "
        "against environment steps; mean over seeds (min–max band in the plot).",
        "",
        "| task | method | seeds | env steps reached | success @ 20k | @ 50k | @ 100k "
        "| reward accuracy (last) | budget switch (env step) | wall h per 10k env steps |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for ax, task in zip(axes[0], tasks, strict=True):
        for (t, method), seeds in sorted(curves.items()):
            if t != task or not seeds:
                continue
            steps = sorted({s for points in seeds.values() for s, _, _ in points})
            table = np.full((len(seeds), len(steps)), np.nan)
            for i, points in enumerate(seeds.values()):
                for s, success, _ in points:
                    table[i, steps.index(s)] = success
            mean = np.nanmean(table, axis=0)
            ax.plot(steps, mean, label=f"{method} ({len(seeds)} seeds)")
            ax.fill_between(steps, np.nanmin(table, axis=0), np.nanmax(table, axis=0), alpha=0.2)

            def at(step: int, steps=steps, mean=mean) -> str:
                return f"{mean[steps.index(step)]:.2f}" if step in steps else "–"

            summaries = [
                json.loads((run_dir(task, method, s) / "summary.json").read_text())
                for s in seeds
                if (run_dir(task, method, s) / "summary.json").exists()
            ]
            switch = [s["budget_switch_env_step"] for s in summaries if s["budget_switch_env_step"]]
            last_acc = np.mean([points[-1][2] for points in seeds.values() if points])
            wall = [_wall_hours_per_10k(run_dir(task, method, s)) for s in seeds if seeds[s]]
            switch_text = str(int(np.mean(switch))) if switch else "–"
            lines.append(
                f"| {task} | {method} | {len(seeds)} | {max(steps):,} | {at(20_000)} "
                f"| {at(50_000)} | {at(100_000)} | {last_acc:.3f} | {switch_text} "
                f"| {np.mean(wall):.2f} |"
            )
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation success")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    PLOT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(PLOT, dpi=110)
    lines += ["", "![success against environment steps](img/learning.png)"]
    text = "\n".join(lines)
    print(text)
    if args.write_docs:
        cmd = "`.venv/bin/python benchmarks/learning.py run` then `... report --write-docs`"
        write_section("learning", f"Commands: {cmd}", text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    run.add_argument("--tasks", nargs="+", default=["door-close-v3", "drawer-open-v3"])
    run.add_argument("--methods", nargs="+", default=["ubp2", "mbp"])
    run.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    run.add_argument("--env-steps", type=int, default=100_000)
    run.add_argument("--parallel", type=int, default=2)
    run.add_argument("--threads", type=int, default=1, help="torch threads per run")
    rep = sub.add_parser("report")
    rep.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    run_grid(args) if args.command == "run" else report(args)


if __name__ == "__main__":
    main()
