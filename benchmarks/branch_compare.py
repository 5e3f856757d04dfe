"""Side by side: how far runs branched from one checkpoint got in the planning phase.

For each run folder, from its metrics and its kept checkpoints (`--keep-checkpoints`):
- the training episodes won in each window of `--every` env steps (the trainer's own episodes,
  acting with the planner and its optimism, so they say what the exploration reached);
- the evaluation success at each evaluation;
- at each kept checkpoint, how many of the replay buffer's steps lie in each band of true
  reward per env step (`--bands`): whether the buffer got off a plateau. Reads only the
  stored buffer, no model, so it is cheap.

Used in `docs/benchmarks.md` to compare a variant (e.g. `--novelty-coef`) with a control
branch from the same checkpoint and with the run it was branched from.

    .venv/bin/python benchmarks/branch_compare.py \\
        benchmarks/results/learning/door-close-v3/ubp2@mistake/seed1 \\
        benchmarks/results/variants/door-close-v3/ctl_mistake_s1_10k \\
        benchmarks/results/variants/door-close-v3/nov0.1_mistake_s1_10k --to-step 50000
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
from pathlib import Path

import numpy as np


def training_wins(metrics: Path, start: int, stop: int, every: int) -> list[tuple[int, int]]:
    """(won, episodes) of the training episodes that ended in each window [a, a + every)."""
    windows = {a: [0, 0] for a in range(start, stop, every)}
    with metrics.open() as f:
        for row in csv.DictReader(f):
            if row["episode_success"] == "":  # an evaluation row
                continue
            step = int(row["env_step"])
            a = start + (step - start) // every * every
            if start <= step < stop and a in windows:
                windows[a][0] += float(row["episode_success"]) > 0
                windows[a][1] += 1
    return [tuple(w) for w in windows.values()]


def evaluations(metrics: Path, stop: int) -> dict[int, float]:
    with metrics.open() as f:
        return {
            int(row["env_step"]): float(row["eval_success"])
            for row in csv.DictReader(f)
            if row["eval_success"] != "" and int(row["env_step"]) <= stop
        }


def band_masks(
    per_env_step: np.ndarray, bands: list[float]
) -> list[tuple[float, float, np.ndarray]]:
    """(low, high, mask) of the steps in each band [low, high) of true reward per env step;
    the last band is closed, [low, high]."""
    out = []
    for low, high in itertools.pairwise(bands):
        upper = (per_env_step <= high) if high == bands[-1] else (per_env_step < high)
        out.append((low, high, (per_env_step >= low) & upper))
    return out


def band_counts(buffer: Path, bands: list[float], action_repeat: int) -> list[int]:
    with np.load(buffer) as stored:
        per_env_step = stored["oracle_rewards"] / action_repeat
    return [int(mask.sum()) for _, _, mask in band_masks(per_env_step, bands)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, nargs="+", help="run folders")
    parser.add_argument("--from-step", type=int, default=10_000)
    parser.add_argument("--to-step", type=int, default=50_000)
    parser.add_argument("--every", type=int, default=10_000, help="window of env steps")
    parser.add_argument(
        "--bands", type=float, nargs="+", default=[0, 2, 4, 6, 8, 10], help="per env step"
    )
    args = parser.parse_args()
    for run in args.runs:
        config = json.loads((run / "config.json").read_text())
        repeat = config["run"]["action_repeat"]
        print(f"\n{run}")
        wins = training_wins(run / "metrics.csv", args.from_step, args.to_step, args.every)
        windows = range(args.from_step, args.to_step, args.every)
        print(
            "training episodes won: "
            + ", ".join(f"{a // 1000}k+ {w}/{n}" for a, (w, n) in zip(windows, wins, strict=True))
        )
        evals = evaluations(run / "metrics.csv", args.to_step)
        print("evaluation success: " + ", ".join(f"{s // 1000}k {v:.2f}" for s, v in evals.items()))
        header = "  ".join(
            f"[{lo:g},{hi:g}{']' if hi == args.bands[-1] else ')'}"
            for lo, hi in itertools.pairwise(args.bands)
        )
        print(f"buffer steps by true reward per env step at:  {header}")
        for step in range(args.from_step, args.to_step + 1, args.every):
            buffer = run / "checkpoints" / f"env{step:07d}" / "buffer.npz"
            if buffer.exists():
                counts = band_counts(buffer, args.bands, repeat)
                print(f"  {step // 1000:>3}k  " + "  ".join(f"{c:7d}" for c in counts))


if __name__ == "__main__":
    main()
