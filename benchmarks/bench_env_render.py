"""Environment steps/s per task, clip render fps and encode time at the default settings.

    .venv/bin/python benchmarks/bench_env_render.py [--tasks ...] [--repeats 5] [--write-docs]

Ratios are against baselines measured in the same run: render fps against the 'high' quality
setting (shadows, reflections, 4x MSAA), H.264 encode time against VP9.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


from docs_section import write_section

from agent.envs import PAPER_TASKS, make_env
from agent.envs.experts import expert_policy, random_policy
from agent.envs.rollout import run_episode
from agent.render import RenderConfig, encode_clip, make_renderer

SEGMENT = 50


def env_steps_per_second(task: str, steps: int) -> float:
    env = make_env(task, seed=0)
    policy = random_policy(env.spec.action_dim, seed=0)
    obs = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        result = env.step(policy(obs))
        obs = env.reset() if result.truncated else result.obs
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def clip_timings(task: str, config: RenderConfig, repeats: int, out: Path) -> dict[str, float]:
    env = make_env(task, seed=0)
    record = run_episode(env, expert_policy(task), max_agent_steps=SEGMENT)
    snapshot_bytes = (env.snapshot().nbytes * env.spec.max_env_steps + env.context.nbytes) / (
        env.spec.max_env_steps
    )
    env.close()
    renderer = make_renderer(task, config)
    snapshots = record.snapshots[1:]
    renderer.render(record.context, snapshots[:3])  # GL context and first-frame costs
    render_s, encode_s, frames = [], [], None
    for i in range(repeats):
        t0 = time.perf_counter()
        frames = renderer.render(record.context, snapshots)
        t1 = time.perf_counter()
        encode_clip(frames, out / f"{task}-{i}{config.suffix}", config)
        t2 = time.perf_counter()
        render_s.append(t1 - t0)
        encode_s.append(t2 - t1)
    renderer.close()
    render_med, encode_med = statistics.median(render_s), statistics.median(encode_s)
    return {
        "fps": SEGMENT / render_med,
        "render_s": render_med,
        "encode_ms": encode_med * 1000,
        "clip_s": statistics.median(r + e for r, e in zip(render_s, encode_s, strict=True)),
        "snapshot_bytes": snapshot_bytes,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--env-steps", type=int, default=3000)
    parser.add_argument("--write-docs", action="store_true", help="update docs/benchmarks.md")
    args = parser.parse_args()
    default = RenderConfig()
    lines = [
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"clips of {SEGMENT} frames at {default.width}x{default.height}, {default.fps} fps, "
        f"quality '{default.quality}', {default.codec}; medians of {args.repeats} repeats.",
        "",
        "| task | camera | env steps/s | render fps | encode ms | clip s | pair s "
        "| snapshot B/env step |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for task in args.tasks:
            sps = env_steps_per_second(task, args.env_steps)
            t = clip_timings(task, default, args.repeats, out)
            row = (
                f"| {task} | {default.camera_for(task)} | {sps:,.0f} | {t['fps']:.0f} | "
                f"{t['encode_ms']:.0f} | {t['clip_s']:.2f} | {2 * t['clip_s']:.2f} | "
                f"{t['snapshot_bytes']:.0f} |"
            )
            print(row, flush=True)
            lines.append(row)
        base_task = args.tasks[0]
        high = clip_timings(base_task, RenderConfig(quality="high"), args.repeats, out)
        fast = clip_timings(base_task, default, args.repeats, out)
        vp9 = clip_timings(base_task, RenderConfig(codec="vp9"), args.repeats, out)
    lines += [
        "",
        f"Baselines on {base_task}, same run: 'fast' renders {fast['fps']:.0f} fps against "
        f"{high['fps']:.0f} fps for 'high' ({fast['fps'] / high['fps']:.1f}x); H.264 encodes in "
        f"{fast['encode_ms']:.0f} ms against {vp9['encode_ms']:.0f} ms for VP9 "
        f"({vp9['encode_ms'] / fast['encode_ms']:.1f}x faster).",
    ]
    text = "\n".join(lines)
    print(text)
    if args.write_docs:
        command = "`.venv/bin/python benchmarks/bench_env_render.py --write-docs`"
        write_section("bench_env_render", f"Command: {command}", text)


if __name__ == "__main__":
    main()
