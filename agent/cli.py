"""The `ubp2` command line. Reads settings once and passes typed values down."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from agent.errors import ConfigError
from backend.cli import ServiceCommandError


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


def _add_train_options(parser: argparse.ArgumentParser) -> None:
    from agent.core.config import METHOD_PRESETS, QUERY_METHODS, SIZE_PRESETS

    parser.add_argument("--task", default="door-close-v3")
    parser.add_argument("--method", default="ubp2", help=f"one of: {', '.join(METHOD_PRESETS)}")
    parser.add_argument("--budget", type=int, help="preference queries in all (default 500)")
    parser.add_argument("--env-steps", type=int, help="run length in environment steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--teacher", default="oracle", help="scripted teacher (B-Pref family)")
    parser.add_argument("--out", type=Path, default=Path("data/runs/latest"))
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    parser.add_argument("--size", help=f"model and planner size: {', '.join(SIZE_PRESETS)}")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--action-repeat", type=int)
    parser.add_argument("--seed-env-steps", type=int, help="random-action steps at the start")
    parser.add_argument("--eval-every-env-steps", type=int)
    parser.add_argument("--segment-length", type=int, help="agent steps per queried segment")
    parser.add_argument("--queries-per-round", type=int)
    parser.add_argument("--first-round-env-step", type=int)
    parser.add_argument("--round-every-env-steps", type=int)
    ablations = parser.add_argument_group("ablations")
    ablations.add_argument("--no-reward-bonus", action="store_true")
    ablations.add_argument("--no-dynamics-bonus", action="store_true")
    ablations.add_argument("--no-value-bonus", action="store_true")
    ablations.add_argument("--fixed-beta", type=float, help="fix β_r = β_d = β_v to this")
    ablations.add_argument("--queries", choices=QUERY_METHODS, help="query selection method")
    ablations.add_argument(
        "--bonus-strength", type=float, help="ρ of every auto-tuned bonus (docs/algorithm.md)"
    )
    ablations.add_argument("--horizon", type=int, help="planning horizon in agent steps")
    parser.add_argument("--no-compile", action="store_true", help="do not torch.compile")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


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


def _train_config(args: argparse.Namespace):
    from dataclasses import replace

    from agent.core.config import apply_method, apply_size, task_defaults
    from agent.envs.tasks import canonical_task
    from agent.teachers import TEACHERS

    if args.teacher not in TEACHERS:
        from agent.errors import unknown_choice

        raise unknown_choice("teacher", args.teacher, TEACHERS)
    task = canonical_task(args.task)
    config = apply_size(task_defaults(task), args.size) if args.size else task_defaults(task)
    run = {"seed": args.seed, "teacher": args.teacher, "threads": args.threads}
    for name in ("env_steps", "action_repeat", "seed_env_steps", "eval_every_env_steps"):
        if getattr(args, name) is not None:
            run[name] = getattr(args, name)
    query = {}
    for name in ("budget", "segment_length", "queries_per_round", "round_every_env_steps"):
        if getattr(args, name) is not None:
            query[name] = getattr(args, name)
    if args.first_round_env_step is not None:
        query["first_round_env_step"] = args.first_round_env_step
    config = replace(
        config,
        run=replace(config.run, **run),
        query=replace(config.query, **query),
        planner=replace(config.planner, compile=config.planner.compile and not args.no_compile),
    )
    config = apply_method(config, args.method)
    bonus, planner, query_cfg = config.bonus, config.planner, config.query
    if args.no_reward_bonus:
        bonus = replace(bonus, use_reward_bonus=False)
    if args.no_dynamics_bonus:
        bonus = replace(bonus, use_dynamics_bonus=False)
    if args.no_value_bonus:
        bonus = replace(bonus, use_value_bonus=False)
    if args.fixed_beta is not None:
        b = args.fixed_beta
        bonus = replace(bonus, mode="fixed", beta_r=b, beta_d=b, beta_v=b)
    if args.bonus_strength is not None:
        r = args.bonus_strength
        bonus = replace(bonus, strength_r=r, strength_d=r, strength_v=r)
    if args.queries is not None:
        query_cfg = replace(query_cfg, method=args.queries)
    if args.horizon is not None:
        planner = replace(planner, horizon=args.horizon)
    return replace(config, bonus=bonus, planner=planner, query=query_cfg).validate()


def _cmd_train(args: argparse.Namespace) -> int:
    import json

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from agent.feedback import TeacherFeedback
    from agent.teachers import make_teacher
    from agent.train import Trainer

    config = _train_config(args)
    feedback = TeacherFeedback(make_teacher(config.run.teacher, seed=config.run.seed + 17))
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:,.0f}/{task.total:,.0f} env steps"),
        TimeElapsedColumn(),
        TextColumn("{task.fields[live]}"),
    )
    with Progress(*columns, disable=args.no_progress) as progress:
        bar = progress.add_task(
            f"{config.method} {config.run.task} s{config.run.seed}",
            total=config.run.env_steps,
            live="",
        )
        last: dict = {}

        def show(row: dict) -> None:
            last.update({k: v for k, v in row.items() if v not in ("", None)})
            live = (
                f"success {last.get('eval_success', '-')}  labels {row['labels_used']}  "
                f"acc {last.get('reward_accuracy', '-')}  β_r {row['beta_r']}  "
                f"plan {row.get('plan_ms') or '-'} ms  update {row.get('update_ms') or '-'} ms"
            )
            progress.update(bar, completed=row["env_step"], live=live)

        trainer = Trainer(config, args.out, feedback, resume=args.resume, progress=show)
        summary = trainer.run()
    print(json.dumps(summary, indent=2))
    print(f"metrics: {(args.out / 'metrics.csv').resolve()}")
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

    train = sub.add_parser("train", help="train UBP2 or a baseline with a scripted teacher")
    _add_train_options(train)
    train.set_defaults(run=_cmd_train)

    from backend.cli import add_commands

    add_commands(sub)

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
    except (ConfigError, ServiceCommandError) as exc:
        print(f"ubp2: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
