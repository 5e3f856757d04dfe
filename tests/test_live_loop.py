"""The whole loop over HTTP: a real uvicorn service on 127.0.0.1, the agent worker (`ubp2
agent`, tiny settings on the toy task, real clips) and the scripted teacher (`ubp2 teacher`)."""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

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


@pytest.mark.timeout(600)  # above the agent's own 400 s wait, whose message says why
def test_agent_learns_from_the_teacher_through_the_service(loop):
    svc, tokens, tmp = loop
    agent = _agent(svc, tmp / "run", tokens["agent"], env_steps=3000)
    assert agent.wait(timeout=400) == 0, (tmp / "agent.log").read_text()[-3000:]
    summary = _check_run(svc, tmp / "run")
    assert summary["labels_used"] > 30
    # Agreement with the true reward on 500 held-out pairs drawn from the buffer as it is at
    # each evaluation. The untrained reward model scores 0.70 on this task (the first
    # evaluation, before any label). One evaluation is a noisy figure: the pairs come from a
    # buffer that changes as the agent acts, and the labels that have arrived by then depend
    # on timing. In 20 in-process runs (seeds 1-10 with the reward following the encoder
    # after the switch, seeds 0-9 frozen at it) the last evaluation fell below 0.8 in 5; one
    # frozen reward scored 0.86, then 0.77 on the buffer 500 steps later; and a run through
    # the service once ended at 0.61 with 100 labels. Every one of those runs reached 0.85 at
    # some evaluation with labels, and none had its median below 0.81. With the service's
    # answers read the wrong way round, no evaluation reaches 0.8.
    evals = [
        r for r in csv.DictReader((tmp / "run" / "metrics.csv").open()) if r["reward_accuracy"]
    ]
    untrained = float(evals[0]["reward_accuracy"])
    assert evals[0]["labels_used"] == "0"
    learned = [float(r["reward_accuracy"]) for r in evals if int(r["labels_used"]) >= 20]
    assert len(learned) >= 4, evals
    assert max(learned) > max(0.8, untrained + 0.1), (learned, untrained)
    assert statistics.median(learned) > untrained + 0.05, (learned, untrained)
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
