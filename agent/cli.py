"""The `ubp2` command line. Reads settings once and passes typed values down."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from agent import stopping
from agent.errors import ConfigError
from agent.runfolder import has_checkpoint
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
    from agent.core.config import (
        METHOD_PRESETS,
        QUERY_METHODS,
        REWARD_AFTER_SWITCH,
        SIZE_PRESETS,
        VALUE_TARGETS,
    )

    parser.add_argument("--task", default="door-close-v3")
    parser.add_argument("--method", default="ubp2", help=f"one of: {', '.join(METHOD_PRESETS)}")
    parser.add_argument("--budget", type=int, help="preference queries in all (default 500)")
    parser.add_argument("--env-steps", type=int, help="run length in environment steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--teacher", default="oracle", help="scripted teacher (B-Pref family)")
    parser.add_argument("--out", type=Path, default=Path("data/runs/latest"))
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    parser.add_argument(
        "--keep-checkpoints",
        action="store_true",
        help="also keep every checkpoint as OUT/checkpoints/env<step>/ (to branch from)",
    )
    parser.add_argument("--size", help=f"model and planner size: {', '.join(SIZE_PRESETS)}")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--action-repeat", type=int)
    parser.add_argument("--seed-env-steps", type=int, help="random-action steps at the start")
    parser.add_argument("--eval-every-env-steps", type=int)
    parser.add_argument("--segment-length", type=int, help="agent steps per queried segment")
    parser.add_argument("--queries-per-round", type=int)
    parser.add_argument("--first-round-env-step", type=int)
    parser.add_argument("--round-every-env-steps", type=int)
    parser.add_argument(
        "--labels-after-switch",
        type=int,
        help="queries of the budget kept for rounds while π acts, after the planner stops "
        "(default 0: the planner runs until the budget is spent)",
    )
    ablations = parser.add_argument_group("ablations")
    ablations.add_argument("--no-reward-bonus", action="store_true")
    ablations.add_argument("--no-dynamics-bonus", action="store_true")
    ablations.add_argument("--no-value-bonus", action="store_true")
    ablations.add_argument("--fixed-beta", type=float, help="fix β_r = β_d = β_v to this")
    ablations.add_argument("--queries", choices=QUERY_METHODS, help="query selection method")
    ablations.add_argument(
        "--top-pairs",
        type=float,
        metavar="SHARE",
        help="share of the candidate query pairs drawn with both segments from the top of the "
        "predicted return (default 0.5; 0 in mbp, the baselines and the -plain presets)",
    )
    ablations.add_argument(
        "--top-quantile",
        type=float,
        metavar="Q",
        help="the top fraction of the predicted return --top-pairs draws from (default 0.1)",
    )
    ablations.add_argument(
        "--bonus-strength", type=float, help="ρ of every auto-tuned bonus (docs/algorithm.md)"
    )
    ablations.add_argument(
        "--no-budget-anneal",
        action="store_true",
        help="keep auto-tuned β from fading with the preference budget left",
    )
    ablations.add_argument("--horizon", type=int, help="planning horizon in agent steps")
    ablations.add_argument(
        "--reward-logit-penalty",
        type=float,
        help="λ on the mean square of the reward members' pre-tanh outputs (default 0.1)",
    )
    ablations.add_argument(
        "--reward-label-noise",
        type=float,
        metavar="EPS",
        help="share of flipped answers the reward heads' BT likelihood assumes: P(label σ¹) = "
        "EPS + (1 − 2 EPS) · sigmoid(R¹ − R⁰) (default 0, plain BT); UBP2/MBP only",
    )
    ablations.add_argument(
        "--reward-epochs",
        type=int,
        help="most passes over the labels in each round's reward re-fit, which stops early "
        "above 97%% training accuracy (default 10; 100 in the -plain presets)",
    )
    ablations.add_argument(
        "--reward-fit-from",
        choices=["grown", "fresh", "rolling"],
        help="where each round's reward fit starts: the live heads as earlier rounds left them "
        "(grown, the default), freshly initialised heads (fresh), or the live heads with one "
        "of them re-initialised, the next one each round (rolling); UBP2/MBP only",
    )
    ablations.add_argument(
        "--reward-fit-at-switch",
        choices=["rounds", "fresh"],
        help="the live reward heads the policy phase starts from: as the last round's fit left "
        "them (rounds, the default) or freshly initialised and fitted on every label at the "
        "budget switch (fresh); UBP2/MBP only",
    )
    ablations.add_argument(
        "--reward-learner",
        choices=["latent", "distilled"],
        help="what learns the reward from the labels: the latent reward heads by BT (latent, "
        "the default) or B-Pref's ensemble on raw observations, the latent heads regressed on "
        "it (distilled); UBP2/MBP only",
    )
    ablations.add_argument(
        "--distil-steps",
        type=int,
        help="with --reward-learner distilled: batches of 1,024 buffer steps regressing fresh "
        "heads on the raw-observation ensemble after each round (default 300)",
    )
    ablations.add_argument(
        "--reward-between-rounds",
        choices=["joint", "fixed"],
        help="what moves the reward heads between rounds while planning: the BT term of every "
        "joint update (joint, the default) or nothing (fixed: only the rounds' fits, the BT "
        "term back from the switch); UBP2/MBP only",
    )
    ablations.add_argument(
        "--value-targets",
        choices=VALUE_TARGETS,
        help="TD targets of the Q members: one shared (default) or one per reward member",
    )
    ablations.add_argument(
        "--reward-after-switch",
        choices=REWARD_AFTER_SWITCH,
        help="TD reward once the budget is spent: the live reward heads (follow; the "
        "-plain presets, and the default with --labels-after-switch), a copy frozen at the "
        "switch, fresh reward heads fitted on the labels at the switch and again every round's "
        "env steps after it (refit; refit_min, the default: each step the lower of that and "
        "the live heads'), or the task's true reward (oracle: a diagnostic upper bound, not a "
        "preference learner); UBP2/MBP only",
    )
    ablations.add_argument(
        "--refit-every-rounds",
        type=int,
        help="with --reward-after-switch refit or refit_min: re-fit every N rounds' env steps "
        "after the switch (default 1: every round)",
    )
    ablations.add_argument(
        "--reward-pessimism",
        type=float,
        help="κ_p: once the budget is spent, the TD reward is the reward members' mean minus "
        "κ_p times their std (UBP2/MBP; default 0: the mean)",
    )
    ablations.add_argument(
        "--novelty-coef",
        type=float,
        help="β_n of a k-NN state-novelty reward in the TD target while planning, faded with "
        "the budget left (UBP2/MBP; default 0: off)",
    )
    ablations.add_argument(
        "--policy-target-entropy",
        type=float,
        metavar="NATS",
        help="learn π's entropy coefficient so that π's entropy tracks NATS, as SAC does "
        "(e.g. -4, minus the action dimension; UBP2/MBP; default: TD-MPC2's fixed 1e-4)",
    )
    parser.add_argument("--no-compile", action="store_true", help="do not torch.compile")
    parser.add_argument(
        "--bf16",
        action=argparse.BooleanOptionalAction,
        help="bfloat16 forward passes for UBP2/MBP (default: on where the CPU multiplies bf16 "
        "natively, AMX or AVX512-BF16; elsewhere bf16 is far slower than fp32)",
    )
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
    if args.keep_checkpoints:
        run["keep_checkpoints"] = True
    for name in ("env_steps", "action_repeat", "seed_env_steps", "eval_every_env_steps"):
        if getattr(args, name) is not None:
            run[name] = getattr(args, name)
    query = {}
    for name in (
        "budget",
        "segment_length",
        "queries_per_round",
        "first_round_env_step",
        "round_every_env_steps",
        "labels_after_switch",
        "refit_labels",  # this one and the next: `ubp2 agent` only
        "refit_after_s",
    ):
        if getattr(args, name, None) is not None:
            query[name] = getattr(args, name)
    config = replace(
        config,
        run=replace(config.run, **run),
        query=replace(config.query, **query),
        model=config.model if args.bf16 is None else replace(config.model, bf16=args.bf16),
        planner=replace(config.planner, compile=config.planner.compile and not args.no_compile),
        optim=replace(config.optim, compile=config.optim.compile and not args.no_compile),
    )
    config = apply_method(config, args.method, frozenset(run) | frozenset(query))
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
    if args.no_budget_anneal:
        bonus = replace(bonus, anneal_with_budget=False)
    if args.bonus_strength is not None:
        r = args.bonus_strength
        bonus = replace(bonus, strength_r=r, strength_d=r, strength_v=r)
    if args.queries is not None:
        query_cfg = replace(query_cfg, method=args.queries)
    if args.top_pairs is not None:
        query_cfg = replace(query_cfg, top_pairs=args.top_pairs)
    if args.top_quantile is not None:
        query_cfg = replace(query_cfg, top_quantile=args.top_quantile)
    if args.horizon is not None:
        planner = replace(planner, horizon=args.horizon)
    optim = config.optim
    if args.value_targets is not None:
        optim = replace(optim, value_targets=args.value_targets)
    if args.reward_after_switch is not None:
        optim = replace(optim, reward_after_switch=args.reward_after_switch)
    if args.refit_every_rounds is not None:
        optim = replace(optim, refit_every_rounds=args.refit_every_rounds)
    if args.reward_fit_from is not None:
        optim = replace(optim, reward_fit_from=args.reward_fit_from)
    if args.reward_fit_at_switch is not None:
        optim = replace(optim, reward_fit_at_switch=args.reward_fit_at_switch)
    if args.reward_between_rounds is not None:
        optim = replace(optim, reward_between_rounds=args.reward_between_rounds)
    if args.reward_learner is not None:
        optim = replace(optim, reward_learner=args.reward_learner)
    if args.distil_steps is not None:
        optim = replace(optim, distil_steps=args.distil_steps)
    if args.reward_logit_penalty is not None:
        optim = replace(optim, reward_logit_penalty=args.reward_logit_penalty)
    if args.reward_label_noise is not None:
        optim = replace(optim, reward_label_noise=args.reward_label_noise)
    if args.reward_pessimism is not None:
        optim = replace(optim, reward_pessimism=args.reward_pessimism)
    if args.novelty_coef is not None:
        optim = replace(optim, novelty_coef=args.novelty_coef)
    if args.policy_target_entropy is not None:
        optim = replace(optim, policy_target_entropy=args.policy_target_entropy)
    baseline = config.baseline
    if args.reward_epochs is not None:
        optim = replace(optim, reward_epochs=args.reward_epochs)
        baseline = replace(baseline, reward_epochs=args.reward_epochs)
    config = replace(
        config, bonus=bonus, planner=planner, query=query_cfg, optim=optim, baseline=baseline
    )
    return config.validate()


def _keep_precision(
    config, args: argparse.Namespace, path: Path | None, said: str = "resuming in %s, as it started"
):
    """A resumed run keeps the precision it started in (`path`, its config.json) unless `--bf16`
    or `--no-bf16` says otherwise: the default follows the CPU, and a resume on another kind of
    CPU would otherwise change it mid-run. A branch keeps its source run's precision the same
    way, so that it differs from its source only in the settings given."""
    from dataclasses import replace

    if args.bf16 is not None or path is None or not path.exists():
        return config
    recorded = json.loads(path.read_text()).get("model", {}).get("bf16")
    if recorded is None or recorded == config.model.bf16:
        return config
    precision = "bf16" if recorded else "fp32"
    logging.getLogger(__name__).info(said, precision)
    return replace(config, model=replace(config.model, bf16=recorded))


def _source_config(checkpoint: Path) -> Path | None:
    """The config.json of the run a checkpoint folder belongs to (a checkpoint holds none): a
    run's `checkpoint/` lies in the run folder, a kept `checkpoints/env<step>/` one level
    further down."""
    for folder in (checkpoint.parent, checkpoint.parent.parent):
        if (folder / "config.json").exists():
            return folder / "config.json"
    return None


def _cmd_train(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from agent.errors import ConfigError
    from agent.feedback import TeacherFeedback
    from agent.teachers import make_teacher
    from agent.train import Trainer, branch, unbranch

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

        resume, branched = args.resume, False
        continuing = resume and has_checkpoint(args.out)
        if continuing:
            config = _keep_precision(config, args, args.out / "config.json")
        if args.branch_from is not None and not continuing:
            source = _source_config(args.branch_from)
            config = _keep_precision(config, args, source, "branching in %s, as its source ran")
            step = branch(args.branch_from, args.out)
            resume = branched = True
        try:
            trainer = Trainer(config, args.out, feedback, resume=resume, progress=show)
        except ConfigError:
            if branched:
                unbranch(args.out)
            raise
        except (RuntimeError, KeyError) as exc:
            if not branched:
                raise
            unbranch(args.out)
            first_line = str(exc).strip().splitlines()[0].rstrip(":")
            raise ConfigError(
                f"the checkpoint in {args.branch_from} does not fit these settings "
                f"(a different --size or method?): {first_line}"
            ) from None
        if branched:
            progress.console.print(f"branched from {args.branch_from} at env step {step:,}")
        summary = trainer.run()
    print(json.dumps(summary, indent=2))
    print(f"metrics: {(args.out / 'metrics.csv').resolve()}")
    return 0


def _add_bench_commands(sub) -> None:
    from agent.bench.grid import TASK_SETTINGS

    bench = sub.add_parser("bench", help="learning benchmark: run a grid, report IQM curves")
    kinds = bench.add_subparsers(dest="bench", required=True, parser_class=_Parser)
    learning = kinds.add_parser(
        "learning", help="train every (task, method, seed) not yet finished; resumable"
    )
    learning.add_argument("--tasks", nargs="+", default=["door-close-v3"])
    learning.add_argument("--methods", nargs="+", default=["ubp2", "mbp"])
    learning.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    learning.add_argument("--env-steps", type=int, default=100_000)
    learning.add_argument("--teacher", default="oracle", help="scripted teacher of every run")
    learning.add_argument(
        "--budget",
        type=int,
        help="queries per run (default: RUNE's per-task budget, "
        + ", ".join(f"{t} {v['budget']}" for t, v in TASK_SETTINGS.items())
        + ")",
    )
    learning.add_argument("--queries-per-round", type=int, help="default: per task")
    learning.add_argument("--round-every-env-steps", type=int, help="default: per task")
    learning.add_argument(
        "--train-options",
        default="",
        help="more `ubp2 train` options, written with '=': --train-options='--size tiny'",
    )
    learning.add_argument("--results", type=Path, default=Path("benchmarks/results/learning"))
    learning.add_argument("--executor", choices=("local", "ray"), default="local")
    learning.add_argument(
        "--parallel", type=int, help="local: runs at a time (default: cores // threads)"
    )
    learning.add_argument("--threads", type=int, default=1, help="torch threads per run")
    learning.add_argument("--ray-address", help="ray: cluster address (default: local Ray)")
    learning.add_argument(
        "--worker-results", help="ray: results folder on the workers (default: --results)"
    )
    learning.add_argument("--dry-run", action="store_true", help="list what would run")
    learning.set_defaults(run=_cmd_bench_learning)
    report = kinds.add_parser("report", help="IQM success curves, tables and plots")
    report.add_argument("--results", type=Path, default=Path("benchmarks/results/learning"))
    report.add_argument(
        "--plot",
        type=Path,
        help="the PNG of the curves (default: img/learning.png beside the --write-docs file, "
        "else learning.png beside --results)",
    )
    report.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    report.add_argument(
        "--write-docs",
        type=Path,
        nargs="?",
        const=Path("docs/benchmarks.md"),
        help="replace the learning section of this file (default docs/benchmarks.md)",
    )
    report.add_argument(
        "--reevaluated",
        type=Path,
        help="add the table of `bench reevaluate`'s figures from this folder, if it exists "
        "(default: 'reevaluate' beside --results)",
    )
    report.set_defaults(run=_cmd_bench_report)
    status = kinds.add_parser(
        "status",
        help="each run: finished, running, stopped or restarts (no checkpoint); how far; "
        "how long to go",
    )
    status.add_argument("--results", type=Path, default=Path("benchmarks/results/learning"))
    status.set_defaults(run=_cmd_bench_status)
    again = kinds.add_parser(
        "reevaluate",
        help="re-play kept checkpoints with more evaluation episodes on shared goals",
    )
    again.add_argument("--tasks", nargs="+", default=["door-close-v3"])
    again.add_argument("--methods", nargs="+", default=["ubp2", "mbp"], help="or METHOD@TEACHER")
    again.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    again.add_argument("--episodes", type=int, default=20, help="per checkpoint")
    again.add_argument("--from-step", type=int, default=0, help="skip earlier checkpoints")
    again.add_argument("--goal-seed", type=int, default=50_000, help="of the shared goals")
    again.add_argument("--threads", type=int, default=1, help="torch threads")
    again.add_argument("--results", type=Path, default=Path("benchmarks/results/learning"))
    again.add_argument(
        "--act",
        choices=["trainer", "plan", "policy", "sample"],
        default="trainer",
        help="how UBP2/MBP act: as the trainer evaluated (default), always plan (β = 0), or "
        "always with π's mean action; compares the planner with its policy on the same "
        "checkpoints. 'sample': every method acts with π's sampled actions, as training "
        "episodes do after the budget switch",
    )
    again.add_argument(
        "--out",
        type=Path,
        help="default: 'reevaluate' beside --results ('reevaluate-ACT' with another --act)",
    )
    again.set_defaults(run=_cmd_bench_reevaluate)


def _cmd_bench_learning(args: argparse.Namespace) -> int:
    import os

    from agent.bench.grid import IN_USE, STOPPED, Grid, run_local, run_ray
    from agent.core.config import METHOD_PRESETS
    from agent.envs.tasks import canonical_task
    from agent.errors import unknown_choice
    from agent.runlock import in_use
    from agent.teachers import TEACHERS

    for method in args.methods:
        if method not in METHOD_PRESETS:
            raise unknown_choice("method", method, METHOD_PRESETS)
    if args.teacher not in TEACHERS:
        raise unknown_choice("teacher", args.teacher, TEACHERS)
    grid = Grid(
        tasks=[canonical_task(t) for t in args.tasks],
        methods=args.methods,
        seeds=args.seeds,
        env_steps=args.env_steps,
        teacher=args.teacher,
        budget=args.budget,
        queries_per_round=args.queries_per_round,
        round_every_env_steps=args.round_every_env_steps,
        train_options=args.train_options,
    )
    pending = grid.pending(args.results)
    finished = len(grid.jobs) - len(pending)
    # a run another process is writing (a second grid over the same results) is left to it
    elsewhere = [job for job in pending if in_use(job.folder(args.results))]
    pending = [job for job in pending if job not in elsewhere]
    print(f"{finished} of {len(grid.jobs)} runs finished; {len(pending)} to go")
    for job in elsewhere:
        print(f"{IN_USE}: {job.task} {job.label} seed {job.seed}")
    if args.dry_run or not pending:
        for job in pending:
            print(f"  {job.task} {job.label} seed {job.seed}")
        return 0

    def show(event: str, job) -> None:
        print(f"{event}: {job.task} {job.label} seed {job.seed}", flush=True)

    if args.executor == "ray":
        status = run_ray(
            pending, args.results, args.threads, args.ray_address, args.worker_results, show
        )
    else:
        parallel = args.parallel or max(1, (os.cpu_count() or 1) // args.threads)
        status = run_local(pending, args.results, parallel, args.threads, show)
    failed = [job for job, code in status.items() if code not in (0, STOPPED)]
    for job in failed:
        print(f"failed: {job.task} {job.label} seed {job.seed} (see its train.log)")
    if STOPPED in status.values():
        print("stopped on request: the same command resumes the runs not finished")
        return 1 if failed else STOPPED
    return 1 if failed else 0


def _cmd_bench_status(args: argparse.Namespace) -> int:
    from agent.bench.status import collect, render

    runs = collect(args.results)
    print(render(runs) if runs else f"no runs under {args.results}")
    return 0


def _cmd_bench_report(args: argparse.Namespace) -> int:
    from agent.bench.report import build, write_docs_section

    try:
        reevaluated = args.reevaluated or args.results.parent / "reevaluate"
        if args.write_docs:  # the Markdown links the plot relative to the file it lands in
            plot = args.plot or args.write_docs.parent / "img" / "learning.png"
            link = Path(os.path.relpath(plot, args.write_docs.parent)).as_posix()
        else:  # printed only: beside the results, not over this repository's docs
            plot = args.plot or args.results.parent / "learning.png"
            link = plot.as_posix()
        text = build(args.results, plot, args.reps, reevaluated, link)
    except FileNotFoundError as exc:
        raise ConfigError(str(exc)) from exc
    print(text)
    if args.write_docs:
        command = (
            "Commands: `ubp2 bench learning --tasks ... --methods ... --seeds ...` (resumable), "
            "then `ubp2 bench report --write-docs`."
        )
        write_docs_section(args.write_docs, command, text)
    return 0


def _cmd_bench_reevaluate(args: argparse.Namespace) -> int:
    import torch

    from agent.bench.reevaluate import reevaluate

    if args.act == "plan":
        from agent.baselines import BASELINE_METHODS
        from agent.bench.grid import parse_label

        model_free = sorted({m for m in args.methods if parse_label(m)[0] in BASELINE_METHODS})
        if model_free:
            names = ", ".join(model_free)
            raise ConfigError(f"--act plan needs methods that plan ({names} do not)")
    runs = [(t, m, s) for t in args.tasks for m in args.methods for s in args.seeds]
    missing = [
        str(folder)
        for t, m, s in runs
        if not (folder := args.results / t / m / f"seed{s}" / "checkpoints").is_dir()
    ]
    if missing:
        raise ConfigError(
            "no kept checkpoints (train with --keep-checkpoints) in: " + ", ".join(missing)
        )
    folder = "reevaluate" if args.act == "trainer" else f"reevaluate-{args.act}"
    out = args.out or args.results.parent / folder
    torch.set_num_threads(args.threads)

    def show(task: str, label: str, seed: int, row: dict) -> None:
        print(f"{task} {label} seed {seed} {row['env_step']:>7,}: {row['success']}", flush=True)

    count = reevaluate(
        args.results, out, runs, args.episodes, args.from_step, args.goal_seed, show, args.act
    )
    print(f"{count} checkpoints evaluated; results in {out}")
    return 0


def _token(args: argparse.Namespace) -> str:
    import os

    token = args.token or os.environ.get("UBP2_TOKEN")
    if not token:
        raise ConfigError("give the account's token with --token or UBP2_TOKEN")
    return token


def _cmd_agent(args: argparse.Namespace) -> int:
    import time
    from dataclasses import asdict

    from agent.render import RenderConfig
    from agent.service import HttpFeedback, ServiceClient, ServiceError
    from agent.train import Trainer

    config = _train_config(args)
    r = config.run
    resume = not args.fresh and has_checkpoint(args.out)
    if resume:
        config = _keep_precision(config, args, args.out / "config.json")
    # A resumed run keeps its experiment; a new one gets a new experiment (pair keys are
    # query ids, which start again at 0), unless named explicitly.
    marker = args.out / "experiment.json"
    if resume and marker.exists():
        name = json.loads(marker.read_text())["name"]
    else:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        name = args.experiment or f"{r.task}-{config.method}-s{r.seed}-{stamp}"
    render = RenderConfig(width=args.clip_size, height=args.clip_size, fps=args.clip_fps)
    client = ServiceClient(args.server, _token(args))
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        feedback = HttpFeedback(
            client,
            _token(args),
            dict(
                name=name,
                task=r.task,
                method=config.method,
                config=config.to_dict(),
                budget=config.query.budget,
                gold_fraction=args.gold_fraction,
                description=args.description,
            ),
            render=render,
            action_repeat=r.action_repeat,
            seed=r.seed,
            workers=args.render_workers,
            log_path=args.out / "labels_used.jsonl",
        )
    except ServiceError as exc:
        raise ConfigError(str(exc)) from None
    marker.write_text(json.dumps({"name": name, "id": feedback.experiment_id}))
    print(
        f"agent on {r.task} ({config.method}), experiment {name!r} (id {feedback.experiment_id}) "
        f"at {args.server}; {'resuming from' if resume else 'run folder'} {args.out}",
        flush=True,
    )
    try:
        trainer = Trainer(config, args.out, feedback, resume=resume)
        summary = trainer.run()
    finally:
        feedback.close()
    summary["upload_seconds"] = feedback.upload_seconds
    summary["render"] = asdict(render)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "upload_seconds"}, indent=2))
    return 0


def _cmd_teacher(args: argparse.Namespace) -> int:
    from agent.service import ServiceClient, run_teacher
    from agent.teachers import make_teacher

    teacher = make_teacher(args.teacher, seed=args.seed)
    client = ServiceClient(args.server, _token(args))
    print(f"teacher {args.teacher!r} answering at {args.server}", flush=True)
    try:
        given = run_teacher(
            client,
            teacher,
            pace_s=args.pace,
            experiment_id=args.experiment_id,
            max_labels=args.max_labels,
            until_budget_reached=args.until_done,
            gold_only=args.gold_only,
        )
    finally:
        client.close()
    print(f"teacher gave {given} labels")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from agent.demo import run_demo

    return run_demo(args)


def _add_client_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", default="http://127.0.0.1:8000", help="the labeling service")
    parser.add_argument("--token", help="this account's token (or UBP2_TOKEN)")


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
    train.add_argument(
        "--branch-from",
        type=Path,
        metavar="CHECKPOINT",
        help="start OUT from another run's checkpoint folder (e.g. RUN/checkpoints/env0020000)"
        " and go on with these settings",
    )
    train.set_defaults(run=_cmd_train)

    from backend.cli import add_commands

    add_commands(sub)

    agent = sub.add_parser("agent", help="the agent worker: UBP2 with people via the service")
    _add_train_options(agent)
    _add_client_options(agent)
    agent.add_argument(
        "--experiment", help="experiment name (default TASK-METHOD-sSEED-DATE-TIME of the start)"
    )
    agent.add_argument(
        "--description",
        default="Which clip shows the robot closer to doing the task well?",
        help="what 'better' means, shown to annotators",
    )
    agent.add_argument(
        "--gold-fraction",
        type=float,
        default=0.0,
        help="share of pairs the teacher role answers too, to score people (0-1)",
    )
    agent.add_argument("--clip-size", type=int, default=224, help="clip width and height")
    agent.add_argument("--clip-fps", type=int, default=10, help="clip frame rate")
    agent.add_argument("--render-workers", type=int, default=1, help="render processes")
    agent.add_argument(
        "--refit-labels",
        type=int,
        help="re-fit the reward once this many new labels are in (default: a round's worth)",
    )
    agent.add_argument(
        "--refit-after-s",
        type=float,
        help="...or this many seconds after the first of them came in (default 60)",
    )
    agent.add_argument(
        "--fresh", action="store_true", help="start over (discards the folder's checkpoint)"
    )
    agent.set_defaults(run=_cmd_agent, out=Path("data/agent"))

    teacher = sub.add_parser("teacher", help="a scripted teacher answering through the service")
    _add_client_options(teacher)
    teacher.add_argument("--teacher", default="oracle", help="oracle, noisy, myopic, mistake, ...")
    teacher.add_argument("--seed", type=int, default=0)
    teacher.add_argument("--pace", type=float, default=0.0, help="seconds per answer")
    teacher.add_argument("--experiment-id", type=int, help="only this experiment's pairs")
    teacher.add_argument("--max-labels", type=int, help="stop after this many")
    teacher.add_argument("--until-done", action="store_true", help="stop at budget reached")
    teacher.add_argument(
        "--gold-only", action="store_true", help="answer only gold pairs (to score people)"
    )
    teacher.set_defaults(run=_cmd_teacher)

    _add_bench_commands(sub)

    demo = sub.add_parser(
        "demo", help="the main job: service + UBP2 agent on door-close-v3, ready for labelling"
    )
    demo.add_argument("--data-dir", type=Path, default=Path("data/demo"))
    demo.add_argument("--host", default="127.0.0.1", help="address the service listens on")
    demo.add_argument("--port", type=int, default=8000)
    demo.add_argument("--task", default="door-close-v3")
    demo.add_argument("--teacher", help="also start this scripted teacher (e.g. oracle)")
    demo.add_argument("--budget", type=int, default=200)
    demo.add_argument("--env-steps", type=int, default=100_000)
    demo.add_argument("--fresh", action="store_true", help="start the agent over")
    demo.set_defaults(run=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    stopping.install()  # Ctrl-C and SIGTERM: at once, or at a safe point in training
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("httpx").setLevel(logging.WARNING)
    try:
        return int(args.run(args))
    except (ConfigError, ServiceCommandError) as exc:
        print(f"ubp2: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130  # agent.bench.grid.STOPPED: a grid tells a stopped run from a failed one


if __name__ == "__main__":
    sys.exit(main())
