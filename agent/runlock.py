"""One process per run folder.

A second trainer on a folder in use (a second `ubp2 bench learning` over the same grid,
`ubp2 train --resume` or `ubp2 agent` in another terminal) would append its rows to the same
`metrics.csv` and replace the other's checkpoints, and a fresh run would start that file anew.
So a trainer holds an exclusive `flock` on `<run folder>/run.lock` while it writes there; the
kernel releases it when the process ends, however it ends, so a crashed run never leaves the
folder locked. No torch here: the grid asks `in_use` before it starts a run.

`in_use` finds out by taking the lock for a moment, so a trainer that starts in that moment
would find the folder locked; `lock_run_folder` therefore tries for `WAIT_S` before it gives up.
A trainer holds the lock for the hours its run takes, so the wait costs a refused second
trainer a second and nothing else.

The lock lives in the folder, so a folder removed while its run goes on (`rm -r`, a cleanup
script) takes the lock with it, and a second run could start there and share it with the
first. `check_held` catches that: the trainer calls it before each write, and it raises
`RunFolderGoneError` once the folder's `run.lock` is no longer the file the trainer locked.
"""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path
from typing import IO

from agent.errors import ConfigError

LOCK_NAME = "run.lock"
WAIT_S = 1.0
"""How long `lock_run_folder` keeps trying a lock held by someone else."""


class RunFolderInUseError(ConfigError):
    """Another process is writing this run folder."""


class RunFolderGoneError(ConfigError):
    """The run folder was removed or replaced while its run was writing it."""


def lock_run_folder(folder: Path) -> IO[str]:
    """Take the folder's lock, or raise RunFolderInUseError naming the process that holds it.

    Keep the returned file open for as long as the run writes; closing it releases the lock.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    handle = (folder / LOCK_NAME).open("a+")
    deadline = time.monotonic() + WAIT_S
    while True:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() >= deadline:
                handle.seek(0)
                holder = handle.read().strip() or "unknown"
                handle.close()
                raise RunFolderInUseError(
                    f"{folder} is in use by another run (pid {holder}); let it finish or stop "
                    "it, then resume, or give this run another folder"
                ) from None
            time.sleep(0.02)
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle


def in_use(folder: Path) -> bool:
    """Whether some process holds `folder`'s lock now."""
    path = Path(folder) / LOCK_NAME
    if not path.exists():
        return False
    with path.open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
    return False  # closing the file released the lock just taken


def check_held(handle: IO[str], folder: Path) -> None:
    """Raise RunFolderGoneError unless `folder`'s lock file is still the one `handle` (from
    `lock_run_folder`) holds."""
    path = Path(folder) / LOCK_NAME
    try:
        found = path.stat()
    except FileNotFoundError:
        found = None
    held = os.fstat(handle.fileno())
    if found is None or (found.st_dev, found.st_ino) != (held.st_dev, held.st_ino):
        raise RunFolderGoneError(
            f"{folder} was removed or replaced while this run was writing it, so another run "
            "may be writing there now; this run stops and writes nothing more (resume it from "
            "a copy of its folder, or start it again)"
        )
