"""Seconds per pass of UBP2's reward re-fit, compiled (the default) against eager, in one run.

    .venv/bin/python benchmarks/reward_fit_speed.py [--labels 256 512] [--threads 1 2]

The re-fit (`UBP2Agent.train_reward`) makes up to `reward_epochs` passes over all labels in
batches of `REWARD_FIT_BATCH` pairs after every round; on window-close and door-open (a round
every 1,000 env steps) it is the largest share of the planning phase's wall clock. This times
passes on Meta-World-shaped data (39-d observations, 4-d actions, segments of the default
length) with the default model size, in this CPU's precision. The host of a shared VM changes
speed within minutes, so eager and compiled passes alternate over `--rounds` rounds and the
table gives the median over rounds, with the fastest and slowest in brackets.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import numpy as np
import torch
from synthetic import ACT, OBS, random_buffer, spread

from agent.core.agent import UBP2Agent
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig
from agent.machine import cpu_name
from agent.preferences import Answer, Choice, QueryPair, Segment


def labelled_agent(config: AgentConfig, labels: int) -> tuple[UBP2Agent, ReplayBuffer]:
    """An agent with `labels` random labelled pairs over a buffer of random steps."""
    rng = np.random.default_rng(0)
    agent = UBP2Agent(OBS, ACT, config)
    steps = 10_000
    buffer = random_buffer(rng, steps, capacity=steps + 1)
    length = config.query.segment_length
    starts = rng.integers(0, steps - length, size=(labels, 2))
    for j, (a, b) in enumerate(starts):
        choice = Choice.FIRST if rng.random() < 0.5 else Choice.SECOND
        pair = QueryPair(j, Segment(int(a), length), Segment(int(b), length))
        agent.labels.add(pair, Answer(j, choice))
    return agent, buffer


def pass_seconds(agent: UBP2Agent, buffer: ReplayBuffer, passes: int) -> float:
    """Median seconds of one pass over all labels."""
    times: list[float] = []
    last = 0.0

    def lap(_epoch: int, _accuracy: float) -> None:
        nonlocal last
        now = time.perf_counter()
        times.append(now - last)
        last = now

    agent.config = replace(agent.config, optim=replace(agent.config.optim, reward_epochs=passes))
    last = time.perf_counter()
    agent.train_reward(buffer, on_epoch=lap)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", nargs="+", type=int, default=[256, 512])
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--passes", type=int, default=4, help="timed passes per round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    print(f"CPU: {cpu_name()}, torch {torch.__version__}")
    print("| labels | threads | eager s / pass | compiled s / pass | eager / compiled |")
    print("|---:|---:|---|---|---:|")
    base = AgentConfig()
    for labels in args.labels:
        for threads in args.threads:
            torch.set_num_threads(threads)
            agents = {}
            for compiled in (False, True):
                config = replace(base, optim=replace(base.optim, compile=compiled))
                agents[compiled] = labelled_agent(config, labels)
                pass_seconds(*agents[compiled], passes=1)  # compiles, if enabled
            eager, fast = [], []
            for _ in range(args.rounds):
                eager.append(pass_seconds(*agents[False], passes=args.passes))
                fast.append(pass_seconds(*agents[True], passes=args.passes))
            ratio = statistics.median(e / c for e, c in zip(eager, fast, strict=True))
            times = f"{spread(eager, 2)} | {spread(fast, 2)}"
            print(f"| {labels} | {threads} | {times} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
