import os
import subprocess
import sys
from pathlib import Path

import pytest

# Before anything imports MuJoCo: render offscreen through EGL (Mesa software on CPU machines).
os.environ.setdefault("MUJOCO_GL", "egl")

from tests.service_helpers import FIGURE

# A measured figure a test reports (tests/frontend's `report_figure`) rides on its report's
# user_properties, which pytest-xdist sends from the worker that ran it to the controller.
_FIGURES: list[str] = []


def pytest_runtest_logreport(report) -> None:
    if report.when == "call":
        _FIGURES.extend(text for key, text in report.user_properties if key == FIGURE)


def pytest_terminal_summary(terminalreporter) -> None:
    if _FIGURES:
        terminalreporter.section("frontend figures")
        for text in _FIGURES:
            terminalreporter.write_line(text)


_HOLD = (
    "import sys, time\n"
    "from agent.runlock import lock_run_folder\n"
    "handle = lock_run_folder(sys.argv[1])\n"
    "print('locked', flush=True)\n"
    "time.sleep(120)\n"
)


@pytest.fixture
def hold_run_folder():
    """`hold_run_folder(folder)` -> the pid of another process that holds `folder`'s run lock
    (as a running trainer does) until the test ends, or until it is killed."""
    procs: list[subprocess.Popen] = []

    def hold(folder: Path) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-c", _HOLD, str(folder)], stdout=subprocess.PIPE, text=True
        )
        procs.append(proc)
        assert proc.stdout.readline().strip() == "locked"
        return proc

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()
