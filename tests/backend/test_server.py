"""The service as it runs: a real uvicorn process on 127.0.0.1 with a real SQLite file."""

from __future__ import annotations

import sqlite3
import threading
import time

import httpx
import pytest

from tests.service_helpers import Service, seed_experiment


@pytest.fixture
def service(tmp_path):
    svc = Service(tmp_path / "data")
    svc.tokens = {role: svc.token(f"{role}-1", role) for role in ("agent", "annotator")}
    svc.start()
    yield svc
    svc.stop()


def _client(svc, role):
    return httpx.Client(
        base_url=svc.url, headers={"Authorization": f"Bearer {svc.tokens[role]}"}, timeout=10
    )


def test_a_real_server_serves_pairs_clips_and_labels(service):
    with _client(service, "agent") as agent, _client(service, "annotator") as ann:
        seed_experiment(agent, pairs=2)
        pair = ann.post("/api/annotator/next", json={}).json()["pair"]
        clip = httpx.get(service.url + pair["left"]["url"], headers={"Range": "bytes=0-15"})
        assert clip.status_code == 206 and clip.content[4:8] == b"ftyp"
        body = dict(
            submission_id="one",
            pair_id=pair["pair_id"],
            choice="right",
            left_clip_id=pair["left"]["clip_id"],
            answer_ms=800,
        )
        assert ann.post("/api/annotator/labels", json=body).status_code == 201
        assert ann.post("/api/annotator/labels", json=body).status_code == 200
    with sqlite3.connect(service.data_dir / "ubp2.sqlite3") as conn:
        assert conn.execute("SELECT choice, answer_ms FROM labels").fetchall() == [("right", 800)]


def test_kill_9_mid_stream_loses_no_accepted_label(service):
    with _client(service, "agent") as agent:
        seed_experiment(agent, pairs=150, budget=1000, frames=4, size=16)
    accepted: dict[str, int] = {}
    sent: list[dict] = []
    stop = threading.Event()

    def stream():
        with _client(service, "annotator") as ann:
            i = 0
            while not stop.is_set():
                try:
                    r = ann.post("/api/annotator/next", json={})
                    if r.status_code != 200 or r.json()["state"] != "pair":
                        continue
                    pair = r.json()["pair"]
                    body = dict(
                        submission_id=f"s{i}",
                        pair_id=pair["pair_id"],
                        choice="left",
                        left_clip_id=pair["left"]["clip_id"],
                        answer_ms=i,
                    )
                    sent.append(body)
                    r = ann.post("/api/annotator/labels", json=body)
                    if r.status_code in (200, 201):
                        accepted[body["submission_id"]] = r.json()["id"]
                    i += 1
                except httpx.HTTPError:
                    time.sleep(0.05)

    worker = threading.Thread(target=stream)
    worker.start()
    deadline = time.monotonic() + 30
    while len(accepted) < 40 and time.monotonic() < deadline:
        time.sleep(0.02)
    service.stop(kill=True)  # SIGKILL while submissions are in flight
    stop.set()
    worker.join(timeout=30)
    assert len(accepted) >= 40

    service.start()
    with sqlite3.connect(service.data_dir / "ubp2.sqlite3") as conn:
        stored = dict(conn.execute("SELECT submission_id, id FROM labels").fetchall())
    # every label that got a 2xx is in the database, under the id the client was told
    assert {s: stored.get(s) for s in accepted} == accepted
    # and the one in flight at the kill, sent again, is stored exactly once
    with _client(service, "annotator") as ann:
        last = sent[-1]
        again = ann.post("/api/annotator/labels", json=last)
        assert again.status_code in (200, 201), again.text
    with sqlite3.connect(service.data_dir / "ubp2.sqlite3") as conn:
        n = conn.execute(
            "SELECT count(*) FROM labels WHERE submission_id = ?", (last["submission_id"],)
        ).fetchone()[0]
        total = conn.execute("SELECT count(*) FROM labels").fetchone()[0]
        spent = conn.execute("SELECT labels_count FROM experiments").fetchone()[0]
    assert n == 1
    assert total == spent
