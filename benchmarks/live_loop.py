"""The live loop measured: the same run in process (scripted teacher answering at once) and
through the service (real uvicorn, `ubp2 agent` rendering and uploading clips in a worker
process, `ubp2 teacher` answering over HTTP), same task, seed, budget and steps.

    .venv/bin/python benchmarks/live_loop.py --task door-close-v3 --env-steps 6000 [--write-docs]

Reports: how long after the agent selected a round its pairs were visible to annotators
(per pair, and the whole round), environment steps per second in episodes with and without
a round being rendered, and the final reward accuracy of both runs.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks.docs_section import write_section  # noqa: E402
from tests.service_helpers import Service  # noqa: E402


def _settings(args) -> list[str]:
    return [
        "--task", args.task, "--seed", str(args.seed), "--env-steps", str(args.env_steps),
        "--budget", str(args.budget), "--queries-per-round", str(args.per_round),
        "--first-round-env-step", str(args.first_round), "--seed-env-steps", str(args.first_round),
        "--round-every-env-steps", str(args.round_every), "--threads", "1", "--no-progress",
    ]  # fmt: skip


def _run(cmd: list[str], env: dict | None = None, log: Path | None = None) -> None:
    with (log or Path(os.devnull)).open("ab") as out:
        subprocess.run(
            cmd, cwd=ROOT, env={**os.environ, **(env or {})}, stdout=out, stderr=out, check=True
        )


def run(args) -> dict:
    py = sys.executable
    with tempfile.TemporaryDirectory(prefix="ubp2-live-") as tmp:
        tmp = Path(tmp)
        _run([py, "-m", "agent.cli", "train", *_settings(args), "--out", str(tmp / "inproc")])
        svc = Service(tmp / "service")
        agent_token, teacher_token = svc.token("agent", "agent"), svc.token("t", "teacher")
        svc.start()
        teacher = subprocess.Popen(
            [py, "-m", "agent.cli", "teacher", "--server", svc.url, "--teacher", "oracle"],
            cwd=ROOT,
            env={**os.environ, "UBP2_TOKEN": teacher_token},
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            _run(
                [py, "-m", "agent.cli", "agent", *_settings(args), "--server", svc.url,
                 "--out", str(tmp / "http"), "--clip-size", str(args.clip_size)],
                env={"UBP2_TOKEN": agent_token},
                log=tmp / "agent.log",
            )  # fmt: skip
        finally:
            teacher.send_signal(signal.SIGINT)
            teacher.wait(timeout=30)
            svc.stop()
        inproc = json.loads((tmp / "inproc" / "summary.json").read_text())
        http = json.loads((tmp / "http" / "summary.json").read_text())
        rates = {name: _rates(tmp / name / "metrics.csv") for name in ("inproc", "http")}
    uploads = np.asarray(http["upload_seconds"])
    per_round = args.per_round
    rounds = [uploads[i : i + per_round].max() for i in range(0, len(uploads), per_round)]
    return dict(
        inproc_accuracy=inproc["final_reward_accuracy"],
        http_accuracy=http["final_reward_accuracy"],
        inproc_labels=inproc["labels_used"],
        http_labels=http["labels_used"],
        pair_s=uploads.tolist(),
        round_s=[float(r) for r in rounds],
        rates=rates,
    )


def _rates(path: Path) -> dict:
    """Env steps per second of the episodes right after a round was asked (in the service
    run its clips render meanwhile) and of the other episodes; seed and eval episodes out."""
    rates = {"round": [], "other": []}
    prev_wall, prev_steps, prev_asked = 0.0, 0, 0
    for row in csv.DictReader(path.open()):
        wall, steps, asked = float(row["wall_s"]), int(row["env_step"]), int(row["queries_asked"])
        if row["phase"] != "seed" and not row["eval_success"]:
            rate = (steps - prev_steps) / max(wall - prev_wall, 1e-9)
            rates["round" if asked > prev_asked else "other"].append(rate)
        prev_wall, prev_steps, prev_asked = wall, steps, asked
    return {k: float(np.mean(v)) if v else None for k, v in rates.items()}


def _f(value: float | None) -> str:
    return "–" if value is None else f"{value:.0f}"


def report(r: dict, args) -> str:
    pair = np.asarray(r["pair_s"])
    lines = [
        f"Machine: {platform.machine()}, 2 cores; {args.task}, seed {args.seed}, "
        f"{args.env_steps} env steps, budget {args.budget}, {args.per_round} queries per round "
        f"every {args.round_every} env steps; clips {args.clip_size}×{args.clip_size}, one "
        "render worker process; oracle teacher.",
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| round of {args.per_round} pairs: selected → all visible to annotators, per round | "
        + ", ".join(f"{s:.1f} s" for s in r["round_s"])
        + " | ≤ 15 s |",
        f"| one pair: selected → visible (median, max) | {np.median(pair):.1f} s, "
        f"{pair.max():.1f} s | |",
        f"| env steps/s, episodes after a round was asked (service run: its clips render "
        f"meanwhile): service / in process | {_f(r['rates']['http']['round'])} / "
        f"{_f(r['rates']['inproc']['round'])} | |",
        f"| env steps/s, other episodes: service / in process | "
        f"{_f(r['rates']['http']['other'])} / {_f(r['rates']['inproc']['other'])} | |",
        f"| final reward accuracy, in process / through the service | "
        f"{r['inproc_accuracy']:.3f} / {r['http_accuracy']:.3f} "
        f"(labels {r['inproc_labels']} / {r['http_labels']}) | within 0.05 |",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="door-close-v3")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env-steps", type=int, default=6000)
    parser.add_argument("--budget", type=int, default=20)
    parser.add_argument("--per-round", type=int, default=10)
    parser.add_argument("--first-round", type=int, default=2000)
    parser.add_argument("--round-every", type=int, default=2000)
    parser.add_argument("--clip-size", type=int, default=224)
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    results = run(args)
    text = report(results, args)
    print(text)
    out = ROOT / "benchmarks" / "results" / f"live_loop_{args.task}.json"
    out.write_text(json.dumps(results, indent=2))
    if args.write_docs:
        command = "`.venv/bin/python benchmarks/live_loop.py " + " ".join(sys.argv[1:]) + "`"
        write_section(f"live_loop_{args.task}", command.replace(" --write-docs", ""), text)


if __name__ == "__main__":
    main()
