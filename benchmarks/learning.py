"""The learning benchmark, kept here beside the other benchmarks: `ubp2 bench` under its old verbs.

    .venv/bin/python benchmarks/learning.py run [ubp2 bench learning options]
    .venv/bin/python benchmarks/learning.py report [ubp2 bench report options]

`run` trains every (task, method, seed) not yet finished into
benchmarks/results/learning/TASK/METHOD/seedS/ (resumable); `report` aggregates them into IQM
curves with stratified-bootstrap CIs (docs/img/learning.png) and, with `--write-docs`, the
learning section of docs/benchmarks.md. See `ubp2 bench learning --help`.
"""

from __future__ import annotations

import sys

from agent.cli import main

VERBS = {"run": "learning", "report": "report"}

if __name__ == "__main__":
    argv = sys.argv[1:]
    if not argv or argv[0] not in VERBS:
        sys.exit(f"usage: {sys.argv[0]} run|report [options]")
    sys.exit(main(["bench", VERBS[argv[0]], *argv[1:]]))
