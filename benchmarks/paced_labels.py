"""How much of the agent worker's time goes to reward fits when answers come at a person's
pace: the service (real uvicorn), `ubp2 agent` and `ubp2 teacher --pace S` over HTTP.

    .venv/bin/python benchmarks/paced_labels.py --pace 3 --out /tmp/paced
    .venv/bin/python benchmarks/paced_labels.py --pace 3 --refit-after-s 0  # a fit per label

Prints one JSON line: the wall time, the seconds in reward fits (`reward_fit_s` of
metrics.csv), their share, the labels, the final reward accuracy, and per row
(env step, labels, reward-fit seconds, wall seconds).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks.live_loop import _run, _settings  # noqa: E402
from tests.service_helpers import Service  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pace", type=float, default=3.0, help="teacher's seconds per answer")
    parser.add_argument("--task", default="door-close-v3")
    parser.add_argument("--env-steps", type=int, default=6000)
    parser.add_argument("--budget", type=int, default=60)
    parser.add_argument("--per-round", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--first-round", type=int, default=2000)
    parser.add_argument("--round-every", type=int, default=1000)
    parser.add_argument(
        "--refit-after-s", type=float, help="the agent's option (0: fit every label at once)"
    )
    parser.add_argument("--out", type=Path, default=Path("/tmp/paced_labels"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    svc = Service(args.out / "service")
    agent_token, teacher_token = svc.token("agent", "agent"), svc.token("t", "teacher")
    svc.start()
    teacher = subprocess.Popen(
        [py, "-m", "agent.cli", "teacher", "--server", svc.url, "--teacher", "oracle",
         "--pace", str(args.pace)],
        cwd=ROOT,
        env={**os.environ, "UBP2_TOKEN": teacher_token},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    settings = _settings(args)
    if args.refit_after_s is not None:
        settings += ["--refit-after-s", str(args.refit_after_s)]
    try:
        _run(
            [py, "-m", "agent.cli", "agent", *settings, "--server", svc.url,
             "--out", str(args.out / "http")],
            env={"UBP2_TOKEN": agent_token},
            log=args.out / "agent.log",
        )  # fmt: skip
    finally:
        teacher.send_signal(signal.SIGINT)
        teacher.wait(timeout=30)
        svc.stop()
    rows = list(csv.DictReader((args.out / "http" / "metrics.csv").open()))
    summary = json.loads((args.out / "http" / "summary.json").read_text())
    wall = float(rows[-1]["wall_s"])
    fits = sum(float(r["reward_fit_s"] or 0) for r in rows)
    print(
        json.dumps(
            dict(
                pace_s=args.pace,
                refit_after_s=args.refit_after_s,
                wall_s=wall,
                reward_fit_s=round(fits, 1),
                reward_fit_share=round(fits / wall, 3),
                labels=summary["labels_used"],
                final_reward_accuracy=summary["final_reward_accuracy"],
                rows=[
                    (int(r["env_step"]), int(r["labels_used"]), float(r["reward_fit_s"]),
                     float(r["wall_s"]))
                    for r in rows
                ],
            )
        )
    )  # fmt: skip


if __name__ == "__main__":
    main()
