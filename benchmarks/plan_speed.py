"""Planning and update time per agent step, against the matmul floor measured in the same run.

    .venv/bin/python benchmarks/plan_speed.py [--sizes cpu tdmpc2] [--threads 1 2]
        [--precisions bf16 fp32] [--write-docs]

For each size and thread count: median ms of one planning step (`UBP2Agent.plan`) and one joint
update (`UBP2Agent.update`, compiled as the default runs it, and eager as the baseline measured in
the same run) on Meta-World-shaped data (39-d observations, 4-d actions), in the precision
the size has on this CPU (`native_bf16`) or in each of `--precisions`. The
floor is the plan's matrix-multiply FLOPs (counted by torch's FlopCounterMode) divided by the
throughput of one large matmul in the same precision, measured here; the ratio says how far
above pure arithmetic the planner runs.

The host of a shared VM changes speed by up to 2x within minutes, so each setting is measured
in `--rounds` rounds, each with its own matmul just before it: the table gives the median over
rounds, with the fastest and slowest round in brackets.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from dataclasses import replace
from itertools import product

import numpy as np
import torch
from docs_section import write_section
from synthetic import ACT, OBS, random_buffer, spread
from torch.utils.flop_counter import FlopCounterMode

from agent.core.agent import UBP2Agent
from agent.core.buffer import ReplayBuffer
from agent.core.config import AgentConfig, apply_size
from agent.preferences import Answer, Choice, QueryPair, Segment


def matmul_gflops(dtype: torch.dtype, n: int = 1024, repeats: int = 20) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(3):
        a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n**3 * repeats / (time.perf_counter() - start) / 1e9


def filled_agent(config: AgentConfig) -> tuple[UBP2Agent, ReplayBuffer]:
    agent = UBP2Agent(OBS, ACT, config)
    buffer = random_buffer(np.random.default_rng(0), steps=4000, capacity=5000)
    length = config.query.segment_length
    for j in range(200):
        pair = QueryPair(j, Segment(j * 17, length), Segment(j * 17 + 5, length))
        agent.labels.add(pair, Answer(j, Choice.FIRST))
    return agent, buffer


def update_ms(config: AgentConfig, repeats: int) -> float:
    agent, buffer = filled_agent(config)
    for _ in range(3):  # compiles, if enabled
        agent.update(buffer)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        agent.update(buffer)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1000


def measure(config: AgentConfig, repeats: int) -> dict[str, float]:
    agent, buffer = filled_agent(config)
    obs = np.random.default_rng(1).normal(size=OBS)
    start = time.perf_counter()
    agent.plan(obs)  # compiles, if enabled
    first_plan_s = time.perf_counter() - start
    for _ in range(3):
        agent.plan(obs)
        agent.update(buffer)
    plan, update = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent.plan(obs)
        t1 = time.perf_counter()
        agent.update(buffer)
        t2 = time.perf_counter()
        plan.append(t1 - t0)
        update.append(t2 - t1)
    uncompiled = replace(config, planner=replace(config.planner, compile=False))
    counter = FlopCounterMode(display=False)
    counting_agent, _ = filled_agent(uncompiled)
    with counter:
        counting_agent.plan(obs)
    return {
        "plan_ms": statistics.median(plan) * 1000,
        "update_ms": statistics.median(update) * 1000,
        "plan_gflop": counter.get_total_flops() / 1e9,
        "first_plan_s": first_plan_s,
        "eager_update_ms": update_ms(
            replace(config, optim=replace(config.optim, compile=False)), repeats
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["cpu", "tdmpc2"])
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument(
        "--precisions", nargs="+", choices=("bf16", "fp32"), help="default: the size's, here"
    )
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    lines = [
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}; "
        f"medians of {args.repeats} steps per round, {args.rounds} rounds (median over rounds, "
        "fastest–slowest round in brackets); Meta-World shapes (obs 39, action 4).",
        "",
        "| size | threads | precision | plan ms | update ms | plan + update ms | eager update ms "
        "| eager / compiled update | plan GFLOP | matmul GFLOP/s | floor ms | plan / floor "
        "| first plan s |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for threads in args.threads:
        torch.set_num_threads(threads)
        for size, precision in product(args.sizes, args.precisions or [None]):
            config = apply_size(AgentConfig(), size)
            if precision is not None:
                config = replace(config, model=replace(config.model, bf16=precision == "bf16"))
            precision = "bf16" if config.model.bf16 else "fp32"
            dtype = torch.bfloat16 if config.model.bf16 else torch.float32
            rounds = []
            for _ in range(args.rounds):
                peak = matmul_gflops(dtype)
                m = measure(config, args.repeats)
                m["peak"] = peak
                m["floor_ms"] = m["plan_gflop"] / peak * 1000
                rounds.append(m)

            def column(key, digits=1, rounds=rounds):
                return spread([r[key] for r in rounds], digits)

            def derived(f, digits=1, rounds=rounds):
                return spread([f(r) for r in rounds], digits)

            row = (
                f"| {size} | {threads} | {precision} | {column('plan_ms')} | "
                f"{column('update_ms')} | {derived(lambda r: r['plan_ms'] + r['update_ms'])} | "
                f"{column('eager_update_ms')} | "
                f"{derived(lambda r: r['eager_update_ms'] / r['update_ms'], 2)} | "
                f"{rounds[0]['plan_gflop']:.2f} | {column('peak', 0)} | {column('floor_ms')} | "
                f"{derived(lambda r: r['plan_ms'] / r['floor_ms'])} | "
                f"{rounds[0]['first_plan_s']:.1f} |"
            )
            print(row, flush=True)
            lines.append(row)
    text = "\n".join(lines)
    print(text)
    if args.write_docs:
        command = "`.venv/bin/python benchmarks/plan_speed.py --write-docs`"
        write_section("plan_speed", f"Command: {command}", text)


if __name__ == "__main__":
    main()
