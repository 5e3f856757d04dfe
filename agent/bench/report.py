"""`ubp2 bench report`: aggregate every run under the results folder into tables and plots.

For each task and method: IQM evaluation success over seeds against environment steps with
95% stratified-bootstrap CIs (`agent.bench.stats`), a table at fixed steps, the mean rank per
task, reward accuracy, the budget-switch step and wall-clock hours per 10k environment steps.
Across tasks, the same IQM over every (seed, task) of the methods that ran on all of them;
while a task is incomplete, also over the tasks on which every method has finished all its
seeds, so that a new task's first runs do not hide the comparison on the finished ones.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.bench.grid import BASELINES, is_ubp2, parse_label, read_json, run_key
from agent.bench.stats import iqm, mean_ranks, stratified_bootstrap_ci

ORDER = ("ubp2", *BASELINES)
FIXED_STEPS = (20_000, 50_000, 100_000)
TIME_COLUMNS = {
    "select_s": "query selection",
    "reward_fit_s": "reward fits",
    "eval_s": "evaluation",
    "checkpoint_s": "checkpoints",
}
"""The trainer's timed parts (`agent.train.TIMED_PARTS`; read here without importing torch)."""
TARGET = 0.8
"""Evaluation success the issues ask a method to reach within the last fixed step."""
SECTION = "learning"
NOT_RECORDED = "not recorded"


@dataclass
class Run:
    task: str
    label: str
    seed: int
    evals: dict[int, float]
    """env step -> evaluation success."""
    accuracy: dict[int, float]
    env_steps: int
    wall_s: float
    switch_env_step: int | None
    finished: bool
    plan_success: float | None = None
    """Fraction of the training episodes of the planning phase that succeeded (what the
    optimistic planner's exploration costs in episodes that reach the goal)."""
    spent: dict[str, float] | None = None
    """Seconds in each of `TIME_COLUMNS`, when every row has them (runs from before the
    columns existed have none)."""
    cpus: tuple[str, ...] = ()
    """The CPUs its starts and resumes ran on (`summary.json`'s `machines`), with
    `NOT_RECORDED` for the steps before the first record."""


@dataclass
class Curve:
    steps: list[int]
    iqm: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    runs: int


@dataclass
class Results:
    runs: list[Run] = field(default_factory=list)

    def tasks(self) -> list[str]:
        return sorted({r.task for r in self.runs})

    def labels(self, task: str | None = None) -> list[str]:
        found = {r.label for r in self.runs if task is None or r.task == task}
        return sorted(found, key=_method_key)

    def select(self, task: str, label: str) -> list[Run]:
        return sorted(
            (r for r in self.runs if r.task == task and r.label == label), key=lambda r: r.seed
        )


def _accuracy_at_switch(run: Run) -> float | None:
    """The reward accuracy first measured at or after the budget switch: what the frozen
    reward ensemble knew when the last label came in."""
    if run.switch_env_step is None:
        return None
    after = [step for step in run.accuracy if step >= run.switch_env_step]
    return run.accuracy[min(after)] if after else None


def _method_key(label: str) -> tuple[int, str]:
    """UBP2 first, then its presets, then the baselines in their order."""
    method = _method(label)
    if method == "ubp2":
        return (0, label)
    return (1, label) if is_ubp2(label) else (2 + BASELINES.index(method), label)


def _won(success: float, episodes: int | None) -> float:
    """An evaluation's success as the exact fraction of its `episodes` won (as written when
    the run's episode count is unknown)."""
    return round(success * episodes) / episodes if episodes else success


def load(results: Path) -> Results:
    out = Results()
    for path in sorted(results.glob("*/*/seed*/metrics.csv")):
        folder = path.parent
        rows = list(csv.DictReader(path.open()))
        if not rows:
            continue
        # The trainer writes each evaluation's fraction of episodes won to 3 decimals (1/3 as
        # 0.333); back to the exact fraction, so runs with the same wins compare equal.
        config = read_json(folder / "config.json")
        episodes = config.get("run", {}).get("eval_episodes")
        evals = {
            int(r["env_step"]): _won(float(r["eval_success"]), episodes)
            for r in rows
            if r["eval_success"]
        }
        accuracy = {
            int(r["env_step"]): float(r["reward_accuracy"])
            for r in rows
            if r.get("reward_accuracy") not in (None, "", "nan")
        }
        planned = [
            float(r["episode_success"])
            for r in rows
            if r.get("phase") == "plan" and r.get("episode_success") not in (None, "")
        ]
        summary = read_json(folder / "summary.json")
        task, label, seed = run_key(folder)
        # bf16 applies to the model-based agents' forward passes only
        model_based = is_ubp2(label) or _method(label) == "mbp"
        bf16 = config.get("model", {}).get("bf16") if model_based else None
        out.runs.append(
            Run(
                task=task,
                label=label,
                seed=seed,
                evals=evals,
                accuracy=accuracy,
                env_steps=int(rows[-1]["env_step"]),
                wall_s=float(rows[-1]["wall_s"] or 0.0),
                switch_env_step=summary.get("budget_switch_env_step"),
                finished=bool(summary),
                plan_success=float(np.mean(planned)) if planned else None,
                spent=_spent(rows),
                cpus=_cpus(summary, bf16),
            )
        )
    return out


def _cpus(summary: dict, bf16: bool | None = None) -> tuple[str, ...]:
    machines = summary.get("machines", [])
    cpus = [] if machines and machines[0]["from_env_step"] == 0 else [NOT_RECORDED]
    for label in (_cpu_label(machine, bf16) for machine in machines):
        if label not in cpus:
            cpus.append(label)
    return tuple(cpus)


def _cpu_label(machine: dict, bf16: bool | None = None) -> str:
    """A machine record's CPU, told apart from CPUs of the same model name by its bf16 units:
    cloud CPUs often report a bare family name ("AMD EPYC") for different generations, and a
    step's cost differs between them (docs/benchmarks.md, session 47). `bf16`: the run's
    precision (None where it has none to choose), named where it is not the CPU's default, which
    changes a step's cost as much again (1.9x with bf16 units, 10x without)."""
    native = bool(machine.get("native_bf16"))
    label = machine["cpu"] + (" with bf16 units" if native else "")
    if bf16 is not None and bf16 != native:
        label += ", in bf16" if bf16 else ", in fp32"
    return label


def _spent(rows: list[dict]) -> dict[str, float] | None:
    if not all(row.get(c) not in (None, "") for row in rows for c in TIME_COLUMNS):
        return None
    return {c: sum(float(row[c]) for row in rows) for c in TIME_COLUMNS}


def curve(runs_by_task: list[list[Run]], reps: int = 2000) -> Curve | None:
    """IQM and CI at every evaluation step that every given run reached.

    `runs_by_task`: one list of runs per task, the same number of runs in each."""
    if not runs_by_task or not all(runs_by_task):
        return None
    every = [set(r.evals) for runs in runs_by_task for r in runs]
    steps = sorted(set.intersection(*every))
    if not steps:
        return None
    n = min(len(runs) for runs in runs_by_task)
    scores = np.array(
        [[[runs[i].evals[s] for s in steps] for runs in runs_by_task] for i in range(n)]
    )  # (runs, tasks, steps)
    lower, upper = stratified_bootstrap_ci(scores, reps=reps)
    return Curve(steps, np.asarray(iqm(scores)), np.asarray(lower), np.asarray(upper), n)


def _at(c: Curve | None, step: int) -> str:
    if c is None or step not in c.steps:
        return "–"
    i = c.steps.index(step)
    return f"{c.iqm[i]:.2f} [{c.lower[i]:.2f}, {c.upper[i]:.2f}]"


def build(
    results: Path,
    plot: Path | None,
    reps: int = 2000,
    reevaluated: Path | None = None,
    link: str | None = None,
) -> str:
    """The report as Markdown; also draws `plot` (PNG) when given, linked as `link` (default
    `img/<its name>`), and adds the table of `ubp2 bench reevaluate`'s figures when
    `reevaluated` holds any."""
    everything = load(results)
    if not everything.runs:
        raise FileNotFoundError(f"no runs under {results}")
    # Curves and tables use finished runs only, so a run still going does not cut every
    # curve of its method short; it is listed on its own at the end.
    data = Results([r for r in everything.runs if r.finished])
    running = [r for r in everything.runs if not r.finished]
    tasks = data.tasks()
    per_task: dict[str, dict[str, Curve | None]] = {
        task: {label: curve([data.select(task, label)], reps) for label in data.labels(task)}
        for task in tasks
    }
    lines = [
        "Evaluation success (3 episodes, exploiting: no optimism bonus, no action noise) against "
        "environment steps. IQM over seeds with 95% stratified-bootstrap confidence intervals "
        f"({reps} replications); with 3 seeds the IQM of one task is the mean. "
        f"'Seeds ≥ {TARGET}': runs whose evaluation success reached {TARGET} at some evaluation "
        f"up to {FIXED_STEPS[-1]:,} env steps. 'Training episodes won while planning': fraction "
        "of the training episodes before the budget switch that succeeded. 'Reward accuracy': "
        "agreement of the reward ensemble with the oracle on held-out pairs from the replay "
        "buffer, at the first measurement after the budget was spent and at the run's end.",
        "",
        "| task | method | seeds | env steps | success @ 20k | @ 50k | @ 100k "
        f"| seeds ≥ {TARGET} by {FIXED_STEPS[-1] // 1000}k "
        "| training episodes won while planning "
        "| reward accuracy at budget switch | reward accuracy (last) | budget spent at "
        "| wall h / 10k env steps |",
        "|---|---|---:|---:|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for task in tasks:
        for label in data.labels(task):
            runs = data.select(task, label)
            c = per_task[task][label]
            acc = [r.accuracy[max(r.accuracy)] for r in runs if r.accuracy]
            at_switch = [a for a in map(_accuracy_at_switch, runs) if a is not None]
            switch = [r.switch_env_step for r in runs if r.switch_env_step]
            wall = [r.wall_s / r.env_steps * 10_000 / 3600 for r in runs if r.env_steps]
            cells = [task, label, str(len(runs)), f"{min(r.env_steps for r in runs):,}"]
            cells += [_at(c, s) for s in FIXED_STEPS]
            reached = sum(
                any(v >= TARGET for step, v in r.evals.items() if step <= FIXED_STEPS[-1])
                for r in runs
            )
            cells.append(f"{reached}/{len(runs)}")
            planned = [r.plan_success for r in runs if r.plan_success is not None]
            cells.append(f"{np.mean(planned):.2f}" if planned else "–")
            cells.append(f"{np.mean(at_switch):.3f}" if at_switch else "–")
            cells.append(f"{np.mean(acc):.3f}" if acc else "–")
            cells.append(f"{np.mean(switch):,.0f}" if switch else "–")
            cells.append(f"{np.mean(wall):.2f}" if wall else "–")
            lines.append("| " + " | ".join(cells) + " |")
    lines += _machines_lines(data)
    rank_table, unranked = _rank_table(per_task)
    if rank_table:
        ranks = mean_ranks(rank_table)
        lines += [
            "",
            "Mean rank over tasks (1 = best; each task ranks by IQM success at the last "
            "evaluation every method on it reached, among the methods with the same teacher "
            "that have finished runs on every task that teacher has):",
            "",
            "| method | teacher | mean rank | tasks |",
            "|---|---|---:|---:|",
        ]
        # the oracle's ranks first, then each other teacher's: ranks compare within a teacher
        for label in sorted(ranks, key=lambda k: (_teacher(k), ranks[k], _method_key(k))):
            count = sum(label in v for v in rank_table.values())
            teacher = _teacher(label) or "oracle"
            lines.append(f"| {label} | {teacher} | {ranks[label]:.2f} | {count} |")
        if unranked:
            lines += [
                "",
                "Not ranked until they have finished runs on every task of their teacher: "
                + ", ".join(f"{k} ({n} of {total} tasks)" for k, (n, total) in unranked.items())
                + ".",
            ]
    # Across tasks: methods with the same number of seeds on every task.
    overall: dict[str, Curve | None] = {}
    if len(tasks) > 1:
        for label in data.labels():
            groups = [data.select(task, label) for task in tasks]
            if all(groups):
                overall[label] = curve(groups, reps)
        lines += _overall_table(
            overall,
            len(tasks),
            f"All {len(tasks)} tasks together (IQM over seeds × tasks, bootstrap stratified "
            "by task; a method counts as many seeds on every task as it finished on its "
            "least-run one, the lowest seeds: the runs column):",
        )
    # While a task is incomplete the table above loses methods and seeds; this one compares
    # every method, with all its seeds, on the tasks where all of them have finished.
    complete, full = _complete_tasks(data)
    finished: dict[str, Curve | None] = {}
    if len(complete) > 1 and (complete != tasks or len(overall) < len(full)):
        finished = {
            label: curve([data.select(task, label) for task in complete], reps) for label in full
        }
        lines += _overall_table(
            finished,
            len(complete),
            f"The {len(complete)} tasks on which every method has finished all its seeds "
            f"({', '.join(complete)}), together:",
        )
    lines += _time_table(data)
    lines += ["", *_where_ubp2_lost(per_task)]
    if reevaluated is not None and reevaluated.is_dir():
        lines += _reevaluated_table(reevaluated, reps)
    if running:
        lines += [
            "",
            "Runs still going (not in the tables or curves above): evaluation success so far.",
            "",
            "| task | method | seed | env steps | evaluations (k env steps: success) |",
            "|---|---|---:|---:|---|",
        ]
        for r in sorted(running, key=lambda r: (r.task, _method_key(r.label), r.seed)):
            evals = ", ".join(f"{s // 1000}k: {v:.2f}" for s, v in sorted(r.evals.items()))
            evals = evals or "none yet"
            lines.append(f"| {r.task} | {r.label} | {r.seed} | {r.env_steps:,} | {evals} |")
    if plot is not None:
        _plot(per_task, overall, plot, finished)
        link = link or f"img/{plot.name}"
        lines += ["", f"![IQM success against environment steps]({link})"]
    return "\n".join(lines)


def _complete_tasks(data: Results) -> tuple[list[str], list[str]]:
    """The tasks on which every oracle-teacher method has as many finished seeds as on its
    best-covered task, and those methods. Teacher variants (`method@teacher`) are left out:
    each is run on one task, beside the methods it varies."""
    labels = [label for label in data.labels() if not _teacher(label)]
    seeds = {label: max(len(data.select(t, label)) for t in data.tasks()) for label in labels}
    complete = [
        task
        for task in data.tasks()
        if labels and all(len(data.select(task, label)) == seeds[label] for label in labels)
    ]
    return complete, labels


def _overall_table(curves: dict[str, Curve | None], tasks: int, title: str) -> list[str]:
    if not any(curves.values()):
        return []
    lines = ["", title, "", "| method | runs | @ 20k | @ 50k | @ 100k |", "|---|---:|---|---|---|"]
    for label, c in curves.items():
        if c is not None:
            cells = "".join(f"| {_at(c, s)} " for s in FIXED_STEPS)
            lines.append(f"| {label} | {c.runs}×{tasks} {cells}|")
    return lines


def _machines_lines(data: Results) -> list[str]:
    """Which CPU each run's wall clock was measured on: the wall column compares only runs on
    the same one."""
    by_cpus: dict[tuple[str, ...], list[Run]] = {}
    for run in data.runs:
        by_cpus.setdefault(run.cpus, []).append(run)
    if len(by_cpus) < 2:
        cpus = next(iter(by_cpus), ())
        return [] if cpus in ((), (NOT_RECORDED,)) else ["", f"Every run ran on {', '.join(cpus)}."]
    parts = []
    for cpus, runs in sorted(by_cpus.items(), key=lambda kv: (NOT_RECORDED in kv[0], kv[0])):
        groups = Counter((r.task, r.label) for r in runs)
        where = ", ".join(f"{task} {label} ×{n}" for (task, label), n in sorted(groups.items()))
        if cpus == (NOT_RECORDED,):
            where = f"{len(runs)} run" + "s" * (len(runs) != 1)
        parts.append(f"{' then '.join(cpus)}: {where}")
    return [
        "",
        "The CPUs the wall clocks were measured on (`summary.json`'s `machines`; the wall "
        "column compares only runs on the same CPU): " + "; ".join(parts) + ".",
    ]


def _time_table(data: Results) -> list[str]:
    """Where the wall time of the runs that time their parts went, as shares of it."""
    rows = []
    for task in data.tasks():
        for label in data.labels(task):
            runs = [r for r in data.select(task, label) if r.spent and r.wall_s > 0]
            if not runs:
                continue
            wall = sum(r.wall_s for r in runs)
            shares = [sum(r.spent[c] for r in runs) / wall for c in TIME_COLUMNS]
            cells = [task, label, str(len(runs))]
            cells += [f"{share:.0%}" for share in shares] + [f"{1 - sum(shares):.0%}"]
            rows.append("| " + " | ".join(cells) + " |")
    if not rows:
        return []
    return [
        "",
        "Where the wall time went, in the runs that time it (share of their wall time, all "
        "seeds together; 'the rest' is acting, updates and the environment):",
        "",
        "| task | method | seeds | " + " | ".join(TIME_COLUMNS.values()) + " | the rest |",
        "|---|---|---:|" + "---:|" * (len(TIME_COLUMNS) + 1),
        *rows,
    ]


def _reevaluated_table(folder: Path, reps: int) -> list[str]:
    """IQM [95% CI] over seeds of the re-evaluated checkpoints, at the steps where every seed
    of a (task, method) has a figure."""
    from agent.bench.reevaluate import load as load_reevaluated

    found = load_reevaluated(folder)
    if not found:
        return []
    rows = [row for seeds in found.values() for by in seeds.values() for row in by.values()]
    steps = sorted({int(row["env_step"]) for row in rows})
    counts = ", ".join(map(str, sorted({int(row["episodes"]) for row in rows})))
    lines = [
        "",
        f"Re-evaluated checkpoints (`ubp2 bench reevaluate`): {counts} evaluation episodes per "
        "point on one goal sequence shared by every run, as the trainer evaluates. IQM over "
        "seeds [95% stratified-bootstrap CI].",
        "",
        "| task | method | seeds | " + " | ".join(f"{s // 1000}k" for s in steps) + " |",
        "|---|---|---:|" + "---|" * len(steps),
    ]
    for (task, label), seeds in sorted(
        found.items(), key=lambda kv: (kv[0][0], _method_key(kv[0][1]))
    ):
        cells = []
        for step in steps:
            values = [float(by[step]["success"]) for by in seeds.values() if step in by]
            if len(values) < len(seeds):
                cells.append("–")
                continue
            scores = np.array(values)[:, None]  # (runs, 1 task)
            lower, upper = stratified_bootstrap_ci(scores, reps=reps)
            cells.append(f"{iqm(scores):.2f} [{lower:.2f}, {upper:.2f}]")
        lines.append(f"| {task} | {label} | {len(seeds)} | " + " | ".join(cells) + " |")
    return lines


def _method(label: str) -> str:
    """`pebble@mistake` -> `pebble`."""
    return parse_label(label)[0]


def _teacher(label: str) -> str:
    """`pebble@mistake` -> `mistake`; "" for the oracle (a label without a teacher)."""
    teacher = parse_label(label)[1]
    return "" if teacher == "oracle" else teacher


def _rank_table(
    per_task: dict[str, dict[str, Curve | None]],
) -> tuple[dict[str, dict[str, float]], dict[str, tuple[int, int]]]:
    """Each task's IQM at the last step all of its ranked methods reached, methods taught by
    one teacher against each other (a noisy teacher is another condition), as
    `{"task@teacher": {label: iqm}}`; and the methods left out, `{label: (tasks it has, tasks
    its teacher has)}`.

    A method is ranked only once it has finished runs on every task its teacher has: a new
    preset run on one task so far would otherwise be ranked on that task alone, and would
    push the others' ranks there down without meeting them on the rest."""
    by_teacher: dict[str, dict[str, dict[str, Curve]]] = {}
    for task, curves in per_task.items():
        for label, c in curves.items():
            if c is not None:
                by_teacher.setdefault(_teacher(label), {}).setdefault(task, {})[label] = c
    table: dict[str, dict[str, float]] = {}
    unranked: dict[str, tuple[int, int]] = {}
    for teacher, tasks in sorted(by_teacher.items()):
        tasks = {task: curves for task, curves in tasks.items() if len(curves) >= 2}
        labels = {label for curves in tasks.values() for label in curves}
        complete = {label for label in labels if all(label in c for c in tasks.values())}
        for label in sorted(labels - complete, key=_method_key):
            unranked[label] = (sum(label in c for c in tasks.values()), len(tasks))
        for task, curves in tasks.items():
            curves = {k: c for k, c in curves.items() if k in complete}
            if len(curves) < 2:
                continue
            common = sorted(set.intersection(*(set(c.steps) for c in curves.values())))
            if common:
                last = common[-1]
                table[f"{task}@{teacher}"] = {
                    k: float(c.iqm[c.steps.index(last)]) for k, c in curves.items()
                }
    return table, unranked


def _where_ubp2_lost(per_task: dict[str, dict[str, Curve | None]]) -> list[str]:
    """One generated line per task, UBP2 (or a preset of it) and baseline with the same
    teacher, where the baseline's IQM at their last common evaluation is above UBP2's."""
    out, compared = [], 0
    for task, curves in per_task.items():
        for mine_label, mine in curves.items():
            if not is_ubp2(mine_label) or mine is None:
                continue
            teacher = _teacher(mine_label)
            name = "UBP2" + (f"@{teacher}" if teacher else "")
            if _method(mine_label) != "ubp2":
                name = mine_label
            for label, c in curves.items():
                if is_ubp2(label) or c is None or _teacher(label) != teacher:
                    continue
                common = sorted(set(mine.steps) & set(c.steps))
                if not common:
                    continue
                s = common[-1]
                compared += 1
                ours, theirs = mine.iqm[mine.steps.index(s)], c.iqm[c.steps.index(s)]
                if theirs > ours + 1e-9:  # IQMs of equal wins may differ in the last bit
                    out.append(
                        f"- {task}: {label} is above {name} at {s:,} env steps "
                        f"({theirs:.2f} against {ours:.2f})."
                    )
    if not compared:
        return []
    if not out:
        return ["UBP2's IQM is at or above every baseline's at their last common evaluation."]
    return ["Where UBP2 did not win (generated from the runs):", "", *out]


def _plot(
    per_task: dict[str, dict[str, Curve | None]],
    overall: dict[str, Curve | None],
    path: Path,
    finished: dict[str, Curve | None] | None = None,
) -> None:
    import matplotlib.pyplot as plt

    fig = _figure(per_task, overall, finished)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")  # the legends below the panels included
    plt.close(fig)


def _figure(
    per_task: dict[str, dict[str, Curve | None]],
    overall: dict[str, Curve | None],
    finished: dict[str, Curve | None] | None = None,
):
    """One panel per task, after an all-tasks panel and a finished-tasks panel when they
    exist; a method has one colour in every panel, whichever methods a panel lacks, and its
    noisy-teacher runs (`METHOD@TEACHER`) are dashed in the same colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(per_task.items())
    if finished and any(finished.values()):
        panels = [("tasks every method finished", finished), *panels]
    if any(overall.values()):
        panels = [("all tasks", overall), *panels]
    methods = sorted({_method(label) for _, curves in panels for label in curves}, key=_method_key)
    # the default ten, then tab20's lighter ten, so that up to 20 methods differ in colour
    cycle = [
        *plt.rcParams["axes.prop_cycle"].by_key()["color"],
        *(matplotlib.colors.to_hex(c) for c in matplotlib.colormaps["tab20"].colors[1::2]),
    ]
    # the methods of ORDER keep their colours from one report to the next; presets take the rest
    named = [*ORDER, *(m for m in methods if m not in ORDER)]
    colour = {method: cycle[i % len(cycle)] for i, method in enumerate(named)}
    legend_rows = max(math.ceil(len([c for c in curves.values() if c]) / 2) for _, curves in panels)
    fig, axes = plt.subplots(
        1,
        len(panels),
        figsize=(4.6 * len(panels), 3.6 + 0.16 * legend_rows),
        squeeze=False,
        sharey=True,
    )
    for ax, (title, curves) in zip(axes[0], panels, strict=True):
        for label, c in curves.items():
            if c is None:
                continue
            noisy, colour_of = bool(_teacher(label)), colour[_method(label)]
            ax.plot(
                c.steps,
                c.iqm,
                label=f"{label} ({c.runs})",
                color=colour_of,
                linestyle="--" if noisy else "-",
            )
            ax.fill_between(
                c.steps, c.lower, c.upper, alpha=0.08 if noisy else 0.18, color=colour_of
            )
        ax.set_title(title)
        ax.set_xlabel("environment steps")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        # below the panel, so that a task with many presets hides neither its curves nor title
        ax.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.18))
    axes[0][0].set_ylabel("IQM evaluation success")
    fig.tight_layout()
    return fig


def write_docs_section(doc: Path, command: str, text: str, name: str = SECTION) -> None:
    """Replace what lies between `<!-- NAME:begin -->` and `<!-- NAME:end -->` in `doc`."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    head, rest = doc.read_text().split(begin)
    _, tail = rest.split(end)
    doc.write_text(f"{head}{begin}\n{command}\n\n{text}\n{end}{tail}")
