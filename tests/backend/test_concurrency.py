"""The queue's rules under real concurrency: threads, each on its own database connection,
calling the same functions the routes call (SQLite serialises them with BEGIN IMMEDIATE;
PostgreSQL runs them truly in parallel)."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

from sqlalchemy import text

from backend import db, queue
from backend.accounts import create_account
from tests.service_helpers import seed_experiment

THREADS = 8


def _annotators(api, n):
    ids = []
    with db.write(api.engine) as conn:
        for i in range(n):
            create_account(conn, f"crowd-{i}", "annotator")
    with api.engine.connect() as conn:
        for i in range(n):
            ids.append(
                conn.execute(
                    text("SELECT id FROM annotators WHERE name=:n"), {"n": f"crowd-{i}"}
                ).scalar_one()
            )
    return ids


def _lease(api, annotator_id):
    with db.write(api.engine) as conn:
        _state, held = queue.next_pair(
            conn, annotator_id, exclude=[], experiment_id=None, lease_seconds=60, max_leases=1
        )
    return held


def test_concurrent_next_never_leases_a_pair_twice(api):
    seed_experiment(api.agent_client(), pairs=6)
    people = _annotators(api, THREADS * 2)
    barrier = threading.Barrier(len(people))

    def grab(who):
        barrier.wait()
        return _lease(api, who)

    with ThreadPoolExecutor(len(people)) as pool:
        got = [h for h in pool.map(grab, people) if h is not None]
    assert len(got) == 6
    assert len({h.pair_id for h in got}) == 6


def test_budget_is_never_exceeded_by_concurrent_submissions(api):
    budget = 5
    exp, pairs = seed_experiment(api.agent_client(), pairs=12, budget=budget, redundancy=2)
    people = _annotators(api, 24)
    barrier = threading.Barrier(len(people))
    clip_of = {p["id"]: p["clip_a"] for p in pairs}

    def answer(i):
        who = people[i]
        pair_id = pairs[i % len(pairs)]["id"]
        barrier.wait()
        sub = queue.Submission(f"s{i}", pair_id, "left", clip_of[pair_id], 1000)
        try:
            with db.write(api.engine) as conn:
                queue.submit_label(conn, who, sub, undo_window=0, lease_seconds=60)
            return "ok"
        except queue.ConflictError as exc:
            return str(exc)

    with ThreadPoolExecutor(len(people)) as pool:
        results = list(pool.map(answer, range(len(people))))
    accepted = results.count("ok")
    with api.engine.connect() as conn:
        rows = conn.execute(text("SELECT count(*) FROM labels")).scalar_one()
        spent = conn.execute(
            text("SELECT labels_count FROM experiments WHERE id=:i"), {"i": exp["id"]}
        ).scalar_one()
        per_pair = conn.execute(
            text("SELECT max(labels_count) FROM pairs WHERE experiment_id=:i"), {"i": exp["id"]}
        ).scalar_one()
    assert accepted == rows == spent == budget
    assert per_pair <= 2
    assert all(r == "ok" or "budget" in r or "another annotator" in r for r in results)


def test_one_submission_sent_concurrently_is_one_label(api):
    _, pairs = seed_experiment(api.agent_client(), pairs=1)
    barrier = threading.Barrier(THREADS)
    who = api.ids["annotator"]
    sub = queue.Submission("same", pairs[0]["id"], "right", pairs[0]["clip_b"], 900)

    def send(_):
        barrier.wait()
        for attempt in range(3):  # the route retries once on a unique-constraint race
            try:
                with db.write(api.engine) as conn:
                    row, _duplicate = queue.submit_label(
                        conn, who, sub, undo_window=0, lease_seconds=60
                    )
                return row.id
            except Exception:
                if attempt == 2:
                    raise
        return None

    with ThreadPoolExecutor(THREADS) as pool:
        ids = set(pool.map(send, range(THREADS)))
    assert len(ids) == 1
    with api.engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM labels")).scalar_one() == 1
