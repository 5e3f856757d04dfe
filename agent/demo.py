"""`ubp2 demo`: the labeling service, a UBP2 agent on door-close-v3 with CPU-sized settings,
and (with `--teacher`) a scripted teacher, on one machine; Ctrl-C stops everything."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from agent.errors import ConfigError

AGENT_SETTINGS = [
    # CPU-sized: one round of 10 queries every 2,000 env steps (about a minute here) after a
    # short random start, so a person sees the first pairs within minutes.
    "--queries-per-round", "10",
    "--first-round-env-step", "2000",
    "--round-every-env-steps", "2000",
    "--seed-env-steps", "2000",
    "--threads", "1",
]  # fmt: skip


def _backend(data_dir: Path, *args: str) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "backend", *args, "--data-dir", str(data_dir)],
        capture_output=True,
        text=True,
    )
    if done.returncode:
        raise ConfigError(done.stderr.strip() or f"python -m backend {args[0]} failed")
    return done.stdout.strip()


def _token(data_dir: Path, name: str, role: str) -> str:
    """A fresh token for the demo account (created, or rotated when it exists)."""
    return _backend(data_dir, "token", "create", "--name", name, "--role", role, "--rotate")


def _wait_for(url: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ConfigError("the labeling service exited at start; see the messages above")
        try:
            if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise ConfigError(f"the labeling service did not answer at {url}")


def run_demo(args) -> int:
    data = args.data_dir.resolve()
    service_dir, agent_dir = data / "service", data / "agent"
    url = f"http://127.0.0.1:{args.port}"
    tokens = {
        "agent": _token(service_dir, "demo-agent", "agent"),
        "you": _token(service_dir, "you", "annotator"),
        "researcher": _token(service_dir, "researcher", "researcher"),
    }
    if args.teacher:
        tokens["teacher"] = _token(service_dir, f"teacher-{args.teacher}", "teacher")
    env = {**os.environ, "UBP2_DATA_DIR": str(service_dir)}
    procs: list[tuple[str, subprocess.Popen]] = []
    try:
        service = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "backend",
                "serve",
                "--host",
                args.host,
                "--port",
                str(args.port),
            ],
            env=env,
        )
        procs.append(("service", service))
        _wait_for(url, service)
        agent_cmd = [
            sys.executable, "-m", "agent.cli", "agent",
            "--server", url,
            "--task", args.task,
            "--budget", str(args.budget),
            "--env-steps", str(args.env_steps),
            "--out", str(agent_dir),
            "--no-progress",
            *AGENT_SETTINGS,
        ]  # fmt: skip
        if args.fresh:
            agent_cmd.append("--fresh")
        agent_env = {**os.environ, "UBP2_TOKEN": tokens["agent"]}
        procs.append(("agent", subprocess.Popen(agent_cmd, env=agent_env)))
        if args.teacher:
            teacher_cmd = [
                sys.executable, "-m", "agent.cli", "teacher",
                "--server", url, "--teacher", args.teacher, "--pace", "0.5",
            ]  # fmt: skip
            teacher_env = {**os.environ, "UBP2_TOKEN": tokens["teacher"]}
            procs.append(("teacher", subprocess.Popen(teacher_cmd, env=teacher_env)))
        print(
            "\n"
            f"  Annotator page:  {url}/annotate   token: {tokens['you']}\n"
            f"  Dashboard:       {url}/dashboard  token: {tokens['researcher']}\n"
            f"  API docs:        {url}/docs\n"
            f"  Data:            {data}\n"
            "  The agent explores for a minute, then asks its first 10 questions.\n"
            + (f"  Scripted teacher '{args.teacher}' answers too.\n" if args.teacher else "")
            + "  Ctrl-C stops everything (the agent resumes from its checkpoint next time).\n",
            flush=True,
        )
        while True:
            for name, proc in procs:
                if proc.poll() is not None:
                    if name == "agent" and proc.returncode == 0:
                        print("the agent finished its run; the service stays up (Ctrl-C)")
                        procs.remove((name, proc))
                        break
                    print(f"ubp2 demo: the {name} exited with status {proc.returncode}")
                    return 1
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("\nstopping…")
        return 0
    finally:
        for _, proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for _, proc in reversed(procs):
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
