import os
import subprocess
import sys
from pathlib import Path

import pytest

# Before anything imports MuJoCo: render offscreen through EGL (Mesa software on CPU machines).
os.environ.setdefault("MUJOCO_GL", "egl")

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
