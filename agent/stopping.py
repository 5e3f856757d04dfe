"""Stopping a command on Ctrl-C or SIGTERM, at a safe point where there is one.

Outside a `deferred_stop()` block a signal stops the command at once, as KeyboardInterrupt.
Inside one (the training loop, between its episodes) the first signal only asks for a stop:
the loop finishes the episode it is in, saves a checkpoint there and stops with `Stopped`, so
a resumed run goes on from that episode, exactly as if it had not stopped, instead of from the
last scheduled checkpoint, up to 10k environment steps back. A second signal stops at once.

A signal that comes within `SAME_REQUEST_S` of the first is taken as the same request: Ctrl-C
in a terminal reaches every process of the group, and a parent (a grid, the demo) forwards
SIGTERM to its children as it stops, so each child gets both at once.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)

SAME_REQUEST_S = 1.0

_deferring = 0
"""How many `deferred_stop()` blocks are open."""
_requested_at: float | None = None
"""When the stop now pending was asked for (monotonic seconds); None when none is."""


class Stopped(KeyboardInterrupt):
    """Raised by a loop that stopped at a safe point when asked to (a KeyboardInterrupt, so
    every caller that handles Ctrl-C handles it)."""


def install() -> None:
    """Route Ctrl-C and SIGTERM through `_on_signal`, even when the process was started with
    SIGINT ignored (as a background job of a script is). Only the main thread can."""
    if threading.current_thread() is not threading.main_thread():
        return
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)


def _on_signal(signum: int, frame: object) -> None:
    if not _deferring:
        raise KeyboardInterrupt
    if _requested_at is None:
        request()
        return
    if time.monotonic() - _requested_at < SAME_REQUEST_S:
        return  # the same request, reaching this process twice
    raise KeyboardInterrupt


def request() -> None:
    """Ask the open `deferred_stop()` block to stop at its next safe point (what the first
    signal does; tests and embedding code can call it directly). Nothing when none is open."""
    global _requested_at
    if _deferring and _requested_at is None:
        _requested_at = time.monotonic()
        log.warning(
            "stopping after this episode, with a checkpoint to resume from "
            "(Ctrl-C again to stop now)"
        )


def stop_requested() -> bool:
    return _requested_at is not None


@contextmanager
def deferred_stop() -> Iterator[None]:
    """A block whose loop checks `stop_requested()` at each safe point and raises `Stopped`
    after saving its state."""
    global _deferring, _requested_at
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
        if not _deferring:
            _requested_at = None
