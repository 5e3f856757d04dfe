"""Cost of the model-free baselines (PEBBLE, RUNE, MRN) per environment step, on 1 torch thread.

    .venv/bin/python benchmarks/baseline_speed.py [--size cpu|tiny] [--threads 1]

Meta-World shapes (39-d observations, 4-d actions), a replay buffer of random transitions.
Prints median milliseconds of: acting (a sample from the actor), one SAC update during k-NN
pre-training at several buffer sizes (the k-NN reference is the whole buffer), one SAC update
on the learned reward, one MRN bi-level update, one pass of reward fitting over 500 labels,
relabelling 100k transitions, and choosing 50 queries from 500 candidate pairs.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
from synthetic import ACT, OBS, random_buffer

from agent.baselines import build_baseline
from agent.core.config import apply_method, apply_size, task_defaults
from agent.preferences import Answer, Choice, QueryPair, Segment

EPISODE = 500  # steps per episode of the random buffer


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--size", default="cpu", choices=["cpu", "tiny"])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    buffer = random_buffer(rng, 100_000, 100_000, episode=EPISODE, snapshot=1)
    config = apply_size(apply_method(task_defaults("door-close-v3"), "mrn"), args.size)
    config = replace(config, run=replace(config.run, threads=args.threads))
    agent = build_baseline(OBS, ACT, config)
    obs = rng.normal(size=OBS)
    rows: list[tuple[str, float]] = []

    def timed(name: str, fn: Callable[[], object], repeats: int) -> None:
        rows.append((name, median_ms(fn, repeats)))

    timed("act (a sample from the actor)", lambda: agent.plan(obs), 200)
    for size in (1_000, 5_000, 10_000):
        buffer.size = size
        timed(f"pre-training update, buffer {size:,}", lambda: agent.update(buffer), 20)

    buffer.size = 100_000
    length = config.query.segment_length
    for j in range(500):
        first, second = rng.integers(0, 99_000, size=2)
        pair = QueryPair(j, Segment(int(first), length), Segment(int(second), length))
        agent.labels.add(pair, Answer(j, Choice.FIRST))
    c = config.baseline
    agent.config = replace(config, baseline=replace(c, reward_epochs=1, reset_updates=0))
    timed("reward fit, one pass over 500 labels", lambda: agent.train_reward(buffer), 3)
    timed("relabel 100k transitions", lambda: agent.relabel(buffer), 3)
    timed("select 50 queries (500 candidates)", lambda: agent.select_queries(buffer, 50, 0), 3)
    agent.next_meta_env_step = 10**9
    timed("update on the learned reward", lambda: agent.update(buffer), 30)
    agent.relabel = lambda buffer: None  # timed above; MRN relabels after each bi-level update
    timed("MRN bi-level update (relabel not included)", lambda: agent.meta_update(buffer), 10)

    print(
        f"Machine: {platform.machine()}, torch {torch.__version__}, {args.threads} thread(s);"
        f" size {args.size}: batch {c.batch_size}, MLPs {c.layers} x {c.hidden_dim}"
    )
    print("| step | ms |\n|---|---:|")
    for name, ms in rows:
        print(f"| {name} | {ms:.1f} |")


if __name__ == "__main__":
    main()
