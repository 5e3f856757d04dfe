"""The learning-benchmark grid: which runs exist, which are still to do, and who runs them.

A run is one `ubp2 train` of (task, method, seed, teacher) into
`RESULTS/TASK/LABEL/seedS/`, where LABEL is the method, or `METHOD@TEACHER` for a teacher other
than the oracle. A run is finished when its `summary.json` reports at least the environment
steps asked for; anything else is started with `--resume`, so an interrupted grid continues
from each run's last checkpoint and never redoes a finished run.

Executors: `local` runs up to `parallel` processes on this machine; `ray` submits each run as
a Ray task (`num_cpus` = torch threads) to the cluster `ray.init(address)` connects to, and
writes the files each task sends back into the same folders.
"""

from __future__ import annotations

import json
import logging
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from agent.runlock import in_use

log = logging.getLogger(__name__)

# RUNE's smaller per-task budgets and queries per session (../shared/FACTS.md); the round
# interval spreads the budget over about the first half of a 100k-step run.
TASK_SETTINGS: dict[str, dict[str, int]] = {
    "door-close-v3": {"budget": 500, "queries_per_round": 50, "round_every_env_steps": 5000},
    "window-close-v3": {"budget": 500, "queries_per_round": 10, "round_every_env_steps": 1000},
    "door-open-v3": {"budget": 2000, "queries_per_round": 50, "round_every_env_steps": 1000},
    "door-unlock-v3": {"budget": 2500, "queries_per_round": 50, "round_every_env_steps": 1000},
    "drawer-open-v3": {"budget": 5000, "queries_per_round": 100, "round_every_env_steps": 1000},
    "sweep-into-v3": {"budget": 5000, "queries_per_round": 100, "round_every_env_steps": 1000},
}
DEFAULT_SETTINGS = {"budget": 500, "queries_per_round": 50, "round_every_env_steps": 5000}
OUTPUTS = ("metrics.csv", "config.json", "summary.json")
STOPPED = 130
"""The exit status of a trainer stopped on request (Ctrl-C, SIGTERM), with a checkpoint to
resume from (`agent.cli.main`)."""
IN_USE = "running in another process, skipped"
"""What a grid reports for a run another process is writing (a second grid over the same
results, or a second grid over the same Ray workers' results)."""


def run_label(method: str, teacher: str = "oracle") -> str:
    """A run's folder name under its task: the method, or `METHOD@TEACHER` for a teacher other
    than the oracle."""
    return method if teacher == "oracle" else f"{method}@{teacher}"


BASELINES = ("mbp", "pebble", "rune", "mrn", "mbp-plain")
"""The methods UBP2 is compared with (the paper's baselines, and MBP as it ran until session 49).
Every other method of a grid is UBP2 or one of its presets (`ubp2-plain`, the ablations such
as `horizon-5`)."""


def is_ubp2(label: str) -> bool:
    """`ubp2`, `ubp2-novelty@mistake`, `horizon-5`: UBP2 or a preset of it, with any teacher."""
    return parse_label(label)[0] not in BASELINES


def parse_label(label: str) -> tuple[str, str]:
    """`pebble@mistake` -> ("pebble", "mistake"); `pebble` -> ("pebble", "oracle")."""
    method, _, teacher = label.partition("@")
    return method, teacher or "oracle"


def run_key(folder: Path) -> tuple[str, str, int]:
    """(task, label, seed) of a run folder `RESULTS/TASK/LABEL/seedS`, as `Job.folder` names it."""
    return folder.parent.parent.name, folder.parent.name, int(folder.name.removeprefix("seed"))


def read_json(path: Path) -> dict:
    """A run's `summary.json` or `config.json`; {} if it is not there (yet)."""
    return json.loads(path.read_text()) if path.exists() else {}


@dataclass(frozen=True)
class Job:
    task: str
    method: str
    seed: int
    env_steps: int
    teacher: str = "oracle"
    budget: int | None = None
    """None: the task's setting in TASK_SETTINGS."""
    queries_per_round: int | None = None
    round_every_env_steps: int | None = None
    train_options: tuple[str, ...] = ()
    """Further `ubp2 train` options, e.g. ("--size", "tiny")."""

    @property
    def label(self) -> str:
        return run_label(self.method, self.teacher)

    def folder(self, results: Path) -> Path:
        return results / self.task / self.label / f"seed{self.seed}"

    def settings(self) -> dict[str, int]:
        base = TASK_SETTINGS.get(self.task, DEFAULT_SETTINGS)
        given = {
            "budget": self.budget,
            "queries_per_round": self.queries_per_round,
            "round_every_env_steps": self.round_every_env_steps,
        }
        return {k: v if v is not None else base[k] for k, v in given.items()}

    def train_args(self, out: Path, threads: int) -> list[str]:
        s = self.settings()
        return [
            "train",
            "--task", self.task,
            "--method", self.method,
            "--seed", str(self.seed),
            "--teacher", self.teacher,
            "--env-steps", str(self.env_steps),
            "--budget", str(s["budget"]),
            "--queries-per-round", str(s["queries_per_round"]),
            "--round-every-env-steps", str(s["round_every_env_steps"]),
            "--threads", str(threads),
            "--out", str(out),
            "--resume",
            "--no-progress",
            *self.train_options,
        ]  # fmt: skip

    def finished(self, results: Path) -> bool:
        path = self.folder(results) / "summary.json"
        if not path.exists():
            return False
        return json.loads(path.read_text()).get("env_steps", 0) >= self.env_steps


@dataclass
class Grid:
    tasks: Sequence[str]
    methods: Sequence[str]
    seeds: Sequence[int]
    env_steps: int
    teacher: str = "oracle"
    budget: int | None = None
    queries_per_round: int | None = None
    round_every_env_steps: int | None = None
    train_options: str = ""
    jobs: list[Job] = field(init=False)

    def __post_init__(self) -> None:
        extra = tuple(shlex.split(self.train_options))
        # Seeds outermost, so every method has its first seed early in a long grid.
        self.jobs = [
            Job(
                task,
                method,
                seed,
                self.env_steps,
                self.teacher,
                self.budget,
                self.queries_per_round,
                self.round_every_env_steps,
                extra,
            )
            for seed in self.seeds
            for task in self.tasks
            for method in self.methods
        ]

    def pending(self, results: Path) -> list[Job]:
        return [job for job in self.jobs if not job.finished(results)]


Reporter = Callable[[str, Job], None]
"""Told of each run's progress: ("start" | "submitted" | "done" | "stopped" | "failed (CODE)"
| "... skipped", job)."""


def _quiet(event: str, job: Job) -> None:
    log.info("%s: %s %s seed %d", event, job.task, job.label, job.seed)


def train_command(job: Job, out: Path, threads: int) -> list[str]:
    return [sys.executable, "-m", "agent.cli", *job.train_args(out, threads)]


def run_local(
    jobs: Iterable[Job],
    results: Path,
    parallel: int,
    threads: int,
    report: Reporter = _quiet,
) -> dict[Job, int]:
    """Run `jobs` as up to `parallel` subprocesses; returns each job's exit status.

    A run is looked at again just before it starts, since another grid over the same results
    may have finished it, or be writing it, since `jobs` was made: such a run is skipped
    (reported, and not in the returned statuses). So is one whose trainer found its folder
    taken by another process at its start.

    A run stopped on request (its trainer was sent Ctrl-C or SIGTERM alone, and exited
    `STOPPED` with a checkpoint) ends the grid's work: no further run starts, and the ones
    running go on to their ends. The stopped run and those not started are what a later grid
    resumes.
    """
    pending = list(jobs)
    running: list[tuple[subprocess.Popen, Job, object]] = []
    status: dict[Job, int] = {}
    try:
        while pending or running:
            while pending and len(running) < parallel:
                job = pending.pop(0)
                out = job.folder(results)
                if job.finished(results):
                    report("finished by another process, skipped", job)
                    continue
                if in_use(out):
                    report(IN_USE, job)
                    continue
                out.mkdir(parents=True, exist_ok=True)
                logfile = (out / "train.log").open("a")
                proc = subprocess.Popen(
                    train_command(job, out, threads), stdout=logfile, stderr=subprocess.STDOUT
                )
                running.append((proc, job, logfile))
                report("start", job)
            time.sleep(0.5)
            for proc, job, logfile in list(running):
                if proc.poll() is None:
                    continue
                logfile.close()
                running.remove((proc, job, logfile))
                if proc.returncode != 0 and in_use(job.folder(results)):
                    report(IN_USE, job)  # it started first
                    continue
                status[job] = proc.returncode
                if proc.returncode == STOPPED:
                    report("stopped", job)
                    pending.clear()  # the stop was meant for the grid's work, not one run
                    continue
                report("done" if proc.returncode == 0 else f"failed ({proc.returncode})", job)
    finally:  # an interrupted grid stops its runs; each resumes from its checkpoint later
        for proc, _, logfile in running:
            proc.terminate()
            proc.wait()
            logfile.close()
    return status


def _ray_train(args: list[str], out: str) -> dict[str, bytes | int]:
    """Body of the Ray task: train into `out` on the worker, send the result files back.

    A folder another process is writing on the worker (a second grid over the same worker
    results) is left to it, as `run_local` leaves it: nothing is trained and no file comes
    back (`in_use`), so that process's unfinished files never land in the driver's results.
    """
    folder = Path(out)
    if in_use(folder):
        return {"returncode": 0, "in_use": 1}
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "train.log").open("a") as logfile:
        code = subprocess.call(
            [sys.executable, "-m", "agent.cli", *args], stdout=logfile, stderr=subprocess.STDOUT
        )
    if code != 0 and in_use(folder):  # another process took the folder first
        return {"returncode": code, "in_use": 1}
    files: dict[str, bytes | int] = {"returncode": code}
    for name in OUTPUTS:
        if (folder / name).exists():
            files[name] = (folder / name).read_bytes()
    return files


def run_ray(
    jobs: Iterable[Job],
    results: Path,
    threads: int,
    address: str | None = None,
    worker_results: str | None = None,
    report: Reporter = _quiet,
) -> dict[Job, int]:
    """Run `jobs` as Ray tasks on the cluster at `address` (None: start or join a local one).

    Each task trains into `worker_results/TASK/LABEL/seedS` on its node (default: the same
    path as here, right for a shared filesystem, where resume also works across nodes) and
    returns metrics.csv, config.json and summary.json, which are written under `results`. A
    run another process is writing on its node is skipped (reported, and not in the returned
    statuses), as `run_local` skips one here.
    """
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        from agent.errors import ConfigError

        raise ConfigError("the ray executor needs Ray: pip install 'ubp2[ray]'") from exc
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    remote = ray.remote(num_cpus=threads, max_retries=2)(_ray_train)
    base = Path(worker_results) if worker_results else results
    futures = {}
    for job in jobs:
        args = job.train_args(job.folder(base), threads)
        futures[remote.remote(args, str(job.folder(base)))] = job
        report("submitted", job)
    status: dict[Job, int] = {}
    waiting = list(futures)
    while waiting:
        ready, waiting = ray.wait(waiting, num_returns=1)
        job = futures[ready[0]]
        files = ray.get(ready[0])
        if files.get("in_use"):
            report(IN_USE, job)
            continue
        out = job.folder(results)
        out.mkdir(parents=True, exist_ok=True)
        for name in OUTPUTS:
            if name in files and (out / name).resolve() != (job.folder(base) / name).resolve():
                (out / name).write_bytes(files[name])
        status[job] = int(files["returncode"])
        report("done" if status[job] == 0 else f"failed ({status[job]})", job)
    return status
