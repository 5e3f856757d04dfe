"""The `ubp2` command line. Reads settings once and passes typed values down."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from agent.errors import ConfigError


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump) and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _add_render_options(parser: argparse.ArgumentParser) -> None:
    from agent.envs.tasks import ALL_TASKS
    from agent.render import VIDEO_CODECS

    parser.add_argument("--task", default="door-close-v3", help=f"one of: {', '.join(ALL_TASKS)}")
    parser.add_argument("--seed", type=int, default=0, help="environment seed (goal placement)")
    parser.add_argument("--camera", default=None, help="camera name (default: the task's own)")
    parser.add_argument("--size", default="224x224", help="clip size WIDTHxHEIGHT, even, 64-1024")
    parser.add_argument("--fps", type=int, default=20)
    parser.add_argument("--quality", default="fast", help="fast (no shadows/MSAA) or high")
    parser.add_argument("--codec", default="h264", help=f"one of: {', '.join(VIDEO_CODECS)}")
    parser.add_argument("--out", type=Path, default=Path("data/samples"), help="output folder")


def _render_config(args: argparse.Namespace):
    from agent.envs.tasks import canonical_task
    from agent.render import RenderConfig

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise ConfigError(f"invalid size {args.size!r}; write WIDTHxHEIGHT, e.g. 224x224") from None
    config = RenderConfig(
        camera=args.camera,
        width=width,
        height=height,
        fps=args.fps,
        quality=args.quality,
        codec=args.codec,
    )
    config.camera_for(canonical_task(args.task))
    return config


def _cmd_render_pair(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from agent.envs.tasks import canonical_task
    from agent.render import check_encoder
    from agent.sample_pair import render_sample_pair

    config = _render_config(args)
    check_encoder(config.codec)
    task = canonical_task(args.task)
    left, right = render_sample_pair(task, args.seed, args.out, config)
    table = Table(
        title=f"Sample clip pair: {task}, seed {args.seed}, camera {config.camera_for(task)}"
    )
    for column in ("policy", "env steps", "true return", "success", "frames", "size"):
        table.add_column(column)
    for sample in (left, right):
        start, stop = sample.env_step_range
        table.add_row(
            sample.policy,
            f"{start}-{stop}",
            f"{sample.true_return:.1f}",
            "yes" if sample.success else "no",
            f"{sample.clip.frame_count} x {sample.clip.width}x{sample.clip.height}",
            f"{sample.clip.num_bytes / 1024:.0f} kB",
        )
    Console().print(table)
    for sample in (left, right):
        print(f"{sample.policy} clip: {sample.clip.path.resolve()}")
    return 0


def _cmd_tasks(args: argparse.Namespace) -> int:
    from agent.envs.tasks import ALL_TASKS, DEFAULT_CAMERA

    for task in ALL_TASKS:
        print(f"{task:18s} camera={DEFAULT_CAMERA[task]}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ubp2", description="UBP2: preference-based RL with people in the loop.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    tasks = sub.add_parser("tasks", help="list the tasks and their default cameras")
    tasks.set_defaults(run=_cmd_tasks)

    pair = sub.add_parser("render-pair", help="render a sample clip pair (expert vs random)")
    _add_render_options(pair)
    pair.set_defaults(run=_cmd_render_pair)

    demo = sub.add_parser("demo", help="the main job; for now: render a sample clip pair")
    _add_render_options(demo)
    demo.set_defaults(run=_cmd_render_pair)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.run(args))
    except ConfigError as exc:
        print(f"ubp2: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
