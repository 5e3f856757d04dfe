"""The researcher's numbers on a small study whose answers are set by hand, and the export."""

from __future__ import annotations

import io
import json

import pyarrow.parquet as pq
import pytest

from backend.stats import _binomial_two_sided
from tests.service_helpers import seed_experiment

SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


def _answer_all(api, who, choose, answer_ms):
    """Answer every pair `who` is given; `choose(pair)` -> 'a' | 'b' | 'equal' | 'skip'."""
    held = []
    while True:
        r = api.post("/api/annotator/next", who, json={}).json()
        if r["state"] != "pair":
            return held
        pair = r["pair"]
        want = choose(pair)
        left_is_a = pair["left"]["clip_id"] < pair["right"]["clip_id"]  # clip a uploaded first
        choice = want if want in ("equal", "skip") else (
            "left" if (want == "a") == left_is_a else "right"
        )  # fmt: skip
        body = dict(
            submission_id=f"{who}-{pair['pair_id']}",
            pair_id=pair["pair_id"],
            choice=choice,
            left_clip_id=pair["left"]["clip_id"],
            answer_ms=answer_ms,
        )
        assert api.post("/api/annotator/labels", who, json=body).status_code == 201
        held.append((pair, choice))


@SQLITE
def test_stats_on_a_hand_made_study(api):
    exp, pairs = seed_experiment(api.agent_client(), pairs=4, redundancy=3)
    api.add_account("bob", "annotator")
    first = pairs[0]["id"]
    # the teacher says a everywhere; annotator agrees; bob says b on the first pair, skips the rest
    _answer_all(api, "teacher", lambda p: "a", 500)
    _answer_all(api, "annotator", lambda p: "a", 1500)
    _answer_all(api, "bob", lambda p: "b" if p["pair_id"] == first else "skip", 2500)
    s = api.get(f"/api/researcher/experiments/{exp['id']}/stats", "researcher").json()
    assert s["labels_total"] == 12 and s["budget_spent"] == 12
    assert s["pairs_by_status"]["labelled"] == 4 and s["queue_depth"] == 0
    assert s["skip_rate"] == pytest.approx(3 / 12) and s["equal_rate"] == 0
    assert s["median_answer_ms"] == 1500
    assert s["answer_ms_histogram"]["0-1000"] == 4 and s["answer_ms_histogram"]["2000-3000"] == 4
    # humans: only the first pair has two decisive human answers, and they disagree
    assert (s["annotator_agreement"], s["annotator_agreement_pairs"]) == (0.0, 1)
    # against the teacher: annotator 4 of 4, bob 0 of 1
    assert s["teacher_agreement"] == pytest.approx(4 / 5) and s["teacher_agreement_pairs"] == 4
    assert s["annotators"] == 3


def test_position_bias_test_statistic():
    assert _binomial_two_sided(5, 10) == pytest.approx(1.0)
    assert _binomial_two_sided(10, 10) == pytest.approx(2 / 1024)
    assert _binomial_two_sided(0, 10) == pytest.approx(2 / 1024)
    assert _binomial_two_sided(8, 10) == pytest.approx(2 * (45 + 10 + 1) / 1024)


@SQLITE
def test_export_has_every_label_with_provenance(api):
    exp, _ = seed_experiment(api.agent_client(), pairs=3)
    answered = _answer_all(api, "annotator", lambda p: "a", 1200)
    api.post("/api/annotator/labels/undo", "annotator", json={})
    url = f"/api/researcher/experiments/{exp['id']}"
    lines = api.get(url + "/labels.jsonl", "researcher").text.splitlines()
    rows = [json.loads(line) for line in lines]
    assert len(rows) == 3
    assert [r["choice"] for r in rows] == [c for _, c in answered]
    assert rows[-1]["undone_at"] is not None and rows[0]["undone_at"] is None
    first = rows[0]
    assert first["annotator"] == "annotator-1" and first["task"] == "door-close-v3"
    assert first["clip_a_env_steps"] == "0-80" and len(first["clip_a_sha256"]) == 64
    assert first["left_clip_id"] in (first["clip_a_id"], first["clip_b_id"])
    r = api.get(url + "/labels.parquet", "researcher")
    assert r.headers["content-type"] == "application/vnd.apache.parquet"
    table = pq.read_table(io.BytesIO(r.content))
    assert table.num_rows == 3 and table.column("label_id").to_pylist() == [
        x["label_id"] for x in rows
    ]
    assert table.column("answer_ms").to_pylist() == [1200, 1200, 1200]
