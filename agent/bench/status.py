"""`ubp2 bench status`: where each run under a results folder stands.

A grid of 100k-step runs takes hours per run, so while one goes its user wants to know, without
opening CSVs: which runs are finished, which are being written now (a trainer holds the run
folder's lock, `agent/runlock.py`) and which stopped part-way and wait for the grid command to
resume them; how far each is; and how long the rest would take at the pace of its last few
thousand environment steps (a run's pace changes at the budget switch, so this is a guide).
Reads run folders only, like `report`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from agent.bench.grid import read_json, run_key
from agent.runlock import in_use

RECENT_ENV_STEPS = 5_000
"""How far back the pace is measured."""


@dataclass
class RunStatus:
    task: str
    label: str
    seed: int
    state: str
    """"finished", "running" (another process writes it now) or "stopped" (resumable)."""
    env_step: int
    target: int | None
    """The run's `env_steps` setting (from its config.json)."""
    phase: str
    labels: int
    last_eval: tuple[int, float] | None
    """(env step, success) of the latest evaluation."""
    wall_s: float
    recent_s_per_step: float | None

    @property
    def to_go_s(self) -> float | None:
        if self.state == "finished" or self.target is None or self.recent_s_per_step is None:
            return None
        return max(0, self.target - self.env_step) * self.recent_s_per_step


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
        else:
            state = "stopped"
        evals = [r for r in rows if r.get("eval_success")]
        first = next(r for r in rows if int(r["env_step"]) >= step - recent_env_steps)
        span = step - int(first["env_step"])
        pace = (wall - float(first["wall_s"] or 0.0)) / span if span > 0 else None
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
                recent_s_per_step=pace,
            )
        )
    return out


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
        "to go",
    )
    lines = [head]
    for r in runs:
        target = f" / {r.target:,}" if r.target is not None else ""
        last_eval = f"{r.last_eval[0] // 1000}k: {r.last_eval[1]:.2f}" if r.last_eval else "-"
        pace = f"{r.recent_s_per_step * 10_000 / 3600:.2f}" if r.recent_s_per_step else "-"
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
    text.append(", ".join(f"{n} {state}" for state, n in counts.items()))
    return "\n".join(text)
