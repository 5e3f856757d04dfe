"""Ctrl-C and SIGTERM (`agent.stopping`): at once outside training; inside it, the first asks
for a stop at the next episode end, a second one later stops at once, and two that come
together (a terminal's Ctrl-C and a parent's SIGTERM) are one request."""

import os
import signal

import pytest

from agent import stopping


@pytest.fixture
def handlers():
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    stopping.install()
    yield
    for sig, handler in before.items():
        signal.signal(sig, handler)


def _signal(sig=signal.SIGTERM):
    os.kill(os.getpid(), sig)  # the handler runs in this (the main) thread, right away


def test_a_signal_outside_training_stops_at_once(handlers, caplog):
    for sig in (signal.SIGINT, signal.SIGTERM):
        with pytest.raises(KeyboardInterrupt):
            _signal(sig)
    assert not stopping.stop_requested()
    stopping.request()  # nothing to stop at a safe point: no request is left behind
    assert not stopping.stop_requested() and not caplog.records


def test_in_training_the_first_signal_asks_and_a_later_second_one_stops_at_once(
    handlers, monkeypatch, caplog
):
    clock = [100.0]
    monkeypatch.setattr(stopping.time, "monotonic", lambda: clock[0])
    with stopping.deferred_stop():
        _signal(signal.SIGINT)  # no exception: the loop stops at its next episode end
        assert stopping.stop_requested()
        assert "stopping after this episode" in caplog.text
        clock[0] += 0.2
        _signal(signal.SIGTERM)  # the same request reaching this process twice
        assert stopping.stop_requested()
        clock[0] += stopping.SAME_REQUEST_S
        with pytest.raises(KeyboardInterrupt):
            _signal(signal.SIGINT)
    assert not stopping.stop_requested()  # the request ends with the block
    with pytest.raises(KeyboardInterrupt):
        _signal()
