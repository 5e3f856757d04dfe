"""`ubp2 bench status`: where each run under a results folder stands.

A grid of 100k-step runs takes hours per run, so while one goes its user wants to know, without
opening CSVs: which runs are finished, which are being written now (a trainer holds the run
folder's lock, `agent/runlock.py`) and which stopped part-way and wait for the grid command to
resume them; how far each is; and how long the rest would take. A stopped run whose folder
has no checkpoint (checkpoints are git-ignored, so a fresh checkout of committed metrics has
none) is told apart: the grid command starts it again from step 0, and its time to go counts
every step.

A run's pace changes at the budget switch: while it plans and asks for labels, a model-based
run takes 2 to 9 times as long per env step as after it, when it acts with π (medians of the
committed runs: 2 to 3 on door-close, 3 to 4 on window-close, 7 to 9 on door-open, which
re-fits 2,000 labels every 1,000 env steps). So the time to go counts the steps up to the
switch at the run's own recent pace, and the steps after it at the pace that finished runs of
the same task and method kept after their switch (any teacher or seed; for a preset of UBP2
that none has finished yet, UBP2's). Without such runs, and for a run past its switch, it is
all at the recent pace. The recent pace is taken within the run's current phase, so the fast
random-action seed steps do not count as planning; a run still in those seed steps counts
its steps to the switch at the planning pace of the same finished runs. It is a guide: the
pace also follows how many runs share the cores. Reads run folders only, like `report`.
"""

from __future__ import annotations

import csv
import math
import statistics
from dataclasses import dataclass
from pathlib import Path

from agent.bench.grid import is_ubp2, parse_label, read_json, run_key
from agent.runfolder import has_checkpoint
from agent.runlock import in_use

RECENT_ENV_STEPS = 5_000
"""How far back the pace is measured."""


@dataclass
class RunStatus:
    task: str
    label: str
    seed: int
    state: str
    """"finished", "running" (another process writes it now), "stopped" (resumable from its
    checkpoint) or "restarts" (stopped without a checkpoint: resuming starts it from step 0)."""
    env_step: int
    target: int | None
    """The run's `env_steps` setting (from its config.json)."""
    phase: str
    labels: int
    last_eval: tuple[int, float] | None
    """(env step, success) of the latest evaluation."""
    wall_s: float
    recent_s_per_step: float | None
    """Seconds per env step over the last `RECENT_ENV_STEPS` of the run's current phase."""
    switch_step: int | None = None
    """For a run not finished: the env step its settings put the last round of its budget at."""
    after_switch_s_per_step: float | None = None
    """After its switch: this run's pace once finished; for one still asking, the median
    of the finished runs of the same task and method."""
    planning_s_per_step: float | None = None
    """While planning: this run's pace once finished; for one still in its seed steps, the
    median of the finished runs of the same task and method."""

    @property
    def goes_on_from(self) -> tuple[int, str]:
        """(env step, phase) the grid command goes on from: the last row, or the seed steps at
        step 0 for a run that restarts."""
        return (0, "seed") if self.state == "restarts" else (self.env_step, self.phase)

    @property
    def to_go_s(self) -> float | None:
        if self.state == "finished" or self.target is None or self.recent_s_per_step is None:
            return None
        start, phase = self.goes_on_from
        left = max(0, self.target - start)
        asking_pace = self.recent_s_per_step
        if phase == "seed" and self.planning_s_per_step is not None:
            asking_pace = self.planning_s_per_step
        if (
            self.switch_step is None
            or self.after_switch_s_per_step is None
            or start >= self.switch_step  # past it (or still asking after it: unknown)
        ):
            return left * asking_pace
        asking = min(left, max(0, self.switch_step - start))
        return asking * asking_pace + (left - asking) * self.after_switch_s_per_step


def planned_switch_step(config: dict) -> int | None:
    """When the last round of a run's budget falls, from its settings (`train.py` asks its
    first round at max(first_round_env_step, seed_env_steps), then one every
    round_every_env_steps); None if its config.json lacks them."""
    run, query = config.get("run", {}), config.get("query", {})
    try:
        rounds = math.ceil(query["budget"] / query["queries_per_round"])
        first = max(query["first_round_env_step"], run["seed_env_steps"])
        return first + (rounds - 1) * query["round_every_env_steps"]
    except (KeyError, TypeError, ZeroDivisionError):
        return None


def _pace(rows: list[dict]) -> float | None:
    """Seconds per env step from the first of `rows` to the last."""
    if len(rows) < 2:
        return None
    span = int(rows[-1]["env_step"]) - int(rows[0]["env_step"])
    wall = float(rows[-1]["wall_s"] or 0.0) - float(rows[0]["wall_s"] or 0.0)
    return wall / span if span > 0 else None


def _recent(rows: list[dict], recent_env_steps: int) -> list[dict]:
    """The rows of the last `recent_env_steps` env steps within the current phase, from the
    phase's last row before it (where the phase started) when that falls inside them."""
    step, phase = int(rows[-1]["env_step"]), rows[-1].get("phase")
    start = len(rows) - 1
    while start > 0 and int(rows[start - 1]["env_step"]) >= step - recent_env_steps:
        start -= 1
        if rows[start].get("phase") != phase:
            break
    return rows[start:]


def collect(results: Path, recent_env_steps: int = RECENT_ENV_STEPS) -> list[RunStatus]:
    out = []
    for metrics in sorted(results.glob("*/*/seed*/metrics.csv")):
        folder = metrics.parent
        rows = list(csv.DictReader(metrics.open()))
        if not rows:
            continue
        config = read_json(folder / "config.json")
        summary = read_json(folder / "summary.json")
        target = config.get("run", {}).get("env_steps")
        last = rows[-1]
        step, wall = int(last["env_step"]), float(last["wall_s"] or 0.0)
        if summary and (target is None or summary.get("env_steps", 0) >= target):
            state = "finished"
        elif in_use(folder):
            state = "running"
        elif has_checkpoint(folder):
            state = "stopped"
        else:
            state = "restarts"
        evals = [r for r in rows if r.get("eval_success")]
        finished = state == "finished"
        out.append(
            RunStatus(
                *run_key(folder),
                state=state,
                env_step=step,
                target=target,
                phase=last.get("phase", ""),
                labels=int(last.get("labels_used") or 0),
                last_eval=(int(evals[-1]["env_step"]), float(evals[-1]["eval_success"]))
                if evals
                else None,
                wall_s=wall,
                recent_s_per_step=_pace(_recent(rows, recent_env_steps)),
                switch_step=None if finished else planned_switch_step(config),
                after_switch_s_per_step=_pace([r for r in rows if r.get("phase") == "policy"])
                if finished
                else None,
                planning_s_per_step=_pace([r for r in rows if r.get("phase") == "plan"])
                if finished
                else None,
            )
        )
    for run in out:
        phase = run.goes_on_from[1]
        if run.state == "finished" or phase == "policy":
            continue
        method = parse_label(run.label)[0]
        peers = _finished(out, run.task, method)
        if not peers and is_ubp2(run.label):  # a preset nobody has finished yet: UBP2's pace
            peers = _finished(out, run.task, "ubp2")
        run.after_switch_s_per_step = _median([r.after_switch_s_per_step for r in peers])
        if phase == "seed":
            run.planning_s_per_step = _median([r.planning_s_per_step for r in peers])
    return out


def _finished(runs: list[RunStatus], task: str, method: str) -> list[RunStatus]:
    """The finished runs of `method` on `task`, with any teacher or seed."""
    return [
        r
        for r in runs
        if r.state == "finished" and (r.task, parse_label(r.label)[0]) == (task, method)
    ]


def _median(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return statistics.median(known) if known else None


def render(runs: list[RunStatus], recent_env_steps: int = RECENT_ENV_STEPS) -> str:
    """A plain table, one run per line, then the counts per state."""
    head = (
        "task",
        "method",
        "seed",
        "state",
        "env steps",
        "phase",
        "labels",
        "last eval",
        "wall h",
        f"h / 10k (last {recent_env_steps // 1000}k)",
        "h / 10k after switch",
        "to go",
    )
    lines = [head]
    for r in runs:
        target = f" / {r.target:,}" if r.target is not None else ""
        last_eval = f"{r.last_eval[0] // 1000}k: {r.last_eval[1]:.2f}" if r.last_eval else "-"
        pace = f"{r.recent_s_per_step * 10_000 / 3600:.2f}" if r.recent_s_per_step else "-"
        after = r.after_switch_s_per_step
        after = f"{after * 10_000 / 3600:.2f}" if after is not None else "-"
        to_go = f"{r.to_go_s / 3600:.1f} h" if r.to_go_s is not None else "-"
        lines.append(
            (
                r.task,
                r.label,
                str(r.seed),
                r.state,
                f"{r.env_step:,}{target}",
                r.phase,
                str(r.labels),
                last_eval,
                f"{r.wall_s / 3600:.2f}",
                pace,
                after,
                to_go,
            )
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    text = [
        "  ".join(cell.ljust(width) for cell, width in zip(line, widths, strict=True)).rstrip()
        for line in lines
    ]
    counts = {
        state: sum(r.state == state for r in runs) for state in ("finished", "running", "stopped")
    }
    summary = ", ".join(f"{n} {state}" for state, n in counts.items())
    restarts = sum(r.state == "restarts" for r in runs)
    if restarts:
        summary += f", {restarts} without a checkpoint (the grid command starts them again at 0)"
    text.append(summary)
    return "\n".join(text)
