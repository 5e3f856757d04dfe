"""The whole loop over HTTP: a real uvicorn service on 127.0.0.1, the agent worker (`ubp2
agent`, tiny settings on the toy task, real clips) and the scripted teacher (`ubp2 teacher`)."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.service_helpers import ROOT, Service

BUDGET = 100  # the toy task's default


def _ubp2(*args: str, token: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "agent.cli", *args],
        cwd=ROOT,
        env={**os.environ, "UBP2_TOKEN": token},
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
    )


def _agent(svc: Service, out: Path, token: str, env_steps: int) -> subprocess.Popen:
    return _ubp2(
        "agent", "--server", svc.url, "--task", "toy-reach", "--env-steps", str(env_steps),
        "--out", str(out), "--threads", "1", "--clip-size", "64", "--no-progress",
        token=token, log=out.parent / "agent.log",
    )  # fmt: skip


def _db_labels(svc: Service) -> list[tuple[int, int]]:
    with sqlite3.connect(svc.data_dir / "ubp2.sqlite3") as conn:
        return conn.execute(
            "SELECT id, experiment_id FROM labels WHERE undone_at IS NULL ORDER BY id"
        ).fetchall()


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


@pytest.fixture
def loop(tmp_path):
    svc = Service(tmp_path / "service")
    tokens = {"agent": svc.token("agent", "agent"), "teacher": svc.token("teacher", "teacher")}
    svc.start()
    teacher = _ubp2(
        "teacher", "--server", svc.url, "--teacher", "oracle",
        token=tokens["teacher"], log=tmp_path / "teacher.log",
    )  # fmt: skip
    yield svc, tokens, tmp_path
    teacher.send_signal(signal.SIGINT)
    teacher.wait(timeout=30)
    svc.stop()


def _check_run(svc: Service, out: Path) -> dict:
    applied = json.loads((out / "labels_applied.json").read_text())
    stored = _db_labels(svc)
    # exactly the labels in the database, each once
    assert applied["labels"] == [i for i, e in stored if e == applied["experiment_id"]]
    assert len(set(applied["labels"])) == len(applied["labels"])
    assert 0 < len(applied["labels"]) <= BUDGET
    return json.loads((out / "summary.json").read_text())


def _reward_on_labels(out: Path) -> tuple[float, float, float]:
    """From the run's last checkpoint: the share of its labels that agree with the true returns
    of their two segments in its buffer, and the shares the learned and an untrained reward
    model rank as the labels do (ties in true return left out)."""
    from agent.core.buffer import ReplayBuffer
    from agent.core.config import AgentConfig
    from agent.train import build_agent

    config = AgentConfig.from_dict(json.loads((out / "config.json").read_text()))
    buffer = ReplayBuffer.from_file(out / "checkpoint" / "buffer.npz")
    dims = buffer.obs.shape[1], buffer.actions.shape[1]
    learned, untrained = build_agent(*dims, config), build_agent(*dims, config)
    learned.load_state_dict(torch.load(out / "checkpoint" / "agent.pt", weights_only=False))
    first, second, targets, _ = learned.labels.arrays()
    length = learned.labels.length
    true = buffer.oracle_segment_returns(np.concatenate([first, second]), length)
    diff = true[len(first) :] - true[: len(first)]
    decided = np.abs(diff) > 1e-6
    agree = float(np.mean((diff[decided] > 0) == (targets[decided] == 1.0)))
    first, second = first[decided], second[decided]
    return (
        agree,
        learned.reward_accuracy(buffer, first, second, length),
        untrained.reward_accuracy(buffer, first, second, length),
    )


@pytest.mark.timeout(600)  # above the agent's own 400 s wait, whose message says why
def test_agent_learns_from_the_teacher_through_the_service(loop):
    svc, tokens, tmp = loop
    agent = _agent(svc, tmp / "run", tokens["agent"], env_steps=3000)
    assert agent.wait(timeout=400) == 0, (tmp / "agent.log").read_text()[-3000:]
    summary = _check_run(svc, tmp / "run")
    assert summary["labels_used"] > 30
    # The labels the agent trained on, read back from its last checkpoint. Every one says what
    # the oracle teacher saw through the service: the segment with the higher true return in the
    # agent's own buffer (read the wrong way round, or matched to the wrong pair, this falls to
    # about 0 or 0.5). The learned reward ranks the labelled pairs as the labels do far more
    # often than an untrained one: in 10 in-process runs (seeds 0-9, 100 labels) it agreed
    # with 0.84-0.94 of them and an untrained model with 0.40-0.61 (gap at least 0.23).
    # Agreement on held-out buffer pairs is not asserted here: it is a noisy figure at 3,000
    # steps (0.63-0.92 on 5,000 pairs of the last buffer in those runs; a run through the
    # service once peaked at 0.78), and tests/agent/test_learning.py checks it on a fixed seed.
    agree, learned, untrained = _reward_on_labels(tmp / "run")
    assert agree == 1.0, agree
    assert learned > 0.75 and learned > untrained + 0.15, (learned, untrained)
    # every pair's clips were rendered and stored (identical clips are stored once)
    with sqlite3.connect(svc.data_dir / "ubp2.sqlite3") as conn:
        used = conn.execute(
            "SELECT count(*) FROM (SELECT clip_a_id FROM pairs UNION SELECT clip_b_id FROM pairs)"
        ).fetchone()[0]
        clips = conn.execute("SELECT count(*) FROM clips").fetchone()[0]
        pairs = conn.execute("SELECT count(*) FROM pairs").fetchone()[0]
    assert pairs >= summary["labels_used"] and used == clips
    assert len(list(svc.data_dir.rglob("*.mp4"))) == clips


@pytest.mark.timeout(1200)  # above its own waits (300 + 300 + 400 s), whose messages say why
def test_killing_the_service_and_the_agent_loses_and_doubles_nothing(loop):
    svc, tokens, tmp = loop
    out = tmp / "run"
    agent = _agent(svc, out, tokens["agent"], env_steps=2500)
    _wait(lambda: len(_db_labels(svc)) >= 20, 300, "the first labels")
    svc.stop(kill=True)
    time.sleep(2)
    svc.start()
    _wait(lambda: len(_db_labels(svc)) >= 50, 300, "labels after the service restart")
    agent.send_signal(signal.SIGKILL)
    agent.wait(timeout=30)
    assert (out / "checkpoint" / "trainer.json").exists()
    agent = _agent(svc, out, tokens["agent"], env_steps=2500)
    assert agent.wait(timeout=400) == 0, (tmp / "agent.log").read_text()[-3000:]
    assert "resuming from" in (tmp / "agent.log").read_text()
    _check_run(svc, out)
    assert _reward_on_labels(out)[0] == 1.0  # each label still on the pair it answered
