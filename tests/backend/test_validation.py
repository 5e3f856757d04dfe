"""Bad input gets a 4xx with a sentence a person can read, never a 500."""

from __future__ import annotations

import pytest

from tests.service_helpers import seed_experiment

pytestmark = pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)


def test_malformed_json_is_422_with_a_message(api):
    r = api.client.post(
        "/api/annotator/labels",
        headers={**api.as_("annotator"), "content-type": "application/json"},
        content=b'{"submission_id": ',
    )
    assert r.status_code == 422 and r.json()["detail"] == "the body is not valid JSON"


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"submission_id": "x", "pair_id": 1, "choice": "up", "left_clip_id": 1}, "choice"),
        ({"submission_id": "has space", "pair_id": 1, "choice": "left", "left_clip_id": 1}, "sub"),
        ({"submission_id": "x", "pair_id": "one", "choice": "left", "left_clip_id": 1}, "pair_id"),
        ({"submission_id": "x", "pair_id": 1, "choice": "left"}, "left_clip_id"),
        ({"submission_id": "x", "pair_id": 1, "choice": "left", "left_clip_id": 1, "x": 1}, "x"),
        ({"submission_id": "x", "pair_id": 1, "choice": "left", "left_clip_id": 1,
          "answer_ms": -5}, "answer_ms"),
    ],
)  # fmt: skip
def test_invalid_label_fields_are_named(api, body, field):
    r = api.post("/api/annotator/labels", "annotator", json=body)
    assert r.status_code == 422
    assert field in r.json()["detail"]


def test_oversized_json_body_is_413(api):
    r = api.client.post(
        "/api/agent/experiments",
        headers={**api.as_("agent"), "content-type": "application/json"},
        content=b'{"name": "' + b"x" * (2 << 20) + b'"}',
    )
    assert r.status_code == 413 and "larger than" in r.json()["detail"]


def test_unknown_pair_and_foreign_clip_are_clear(api):
    _, pairs = seed_experiment(api.agent_client(), pairs=2)
    body = dict(submission_id="s", pair_id=999, choice="left", left_clip_id=1)
    r = api.post("/api/annotator/labels", "annotator", json=body)
    assert r.status_code == 404 and "no pair 999" in r.json()["detail"]
    body = dict(submission_id="s", pair_id=pairs[0]["id"], choice="left", left_clip_id=999)
    r = api.post("/api/annotator/labels", "annotator", json=body)
    assert r.status_code == 409 and "not one of pair" in r.json()["detail"]


def test_bad_experiment_settings_are_422(api):
    for bad in (
        dict(name="e", task="t", method="m", budget=0),
        dict(name="has space", task="t", method="m", budget=5),
        dict(name="e", task="t", method="m", budget=5, redundancy=0),
    ):
        assert api.post("/api/agent/experiments", "agent", json=bad).status_code == 422


def test_unknown_route_and_method_are_readable(api):
    r = api.get("/api/nothing-here", "agent")
    assert r.status_code == 404 and "nothing at this address" in r.json()["detail"]
    r = api.client.delete("/api/health")
    assert r.status_code == 405 and "method" in r.json()["detail"]


def test_long_poll_wait_is_bounded(api):
    exp, _ = seed_experiment(api.agent_client(), pairs=1)
    r = api.get(f"/api/agent/experiments/{exp['id']}/labels", "agent", params={"wait": 9999})
    assert r.status_code == 422 and "wait" in r.json()["detail"]


def test_what_a_database_cannot_store_is_refused_before_it_is_tried(api):
    """Ids beyond the integer columns, NUL in text (PostgreSQL), NaN and Infinity."""
    exp, _ = seed_experiment(api.agent_client(), pairs=1)
    base = f"/api/agent/experiments/{exp['id']}"
    huge = 2**31
    for url in (f"/api/agent/experiments/{huge}", f"{base}/labels?after={huge}"):
        r = api.get(url, "agent")
        assert r.status_code == 422, (url, r.text)
    r = api.get(f"/api/agent/experiments/{2**70}", "agent")
    assert r.status_code == 422
    body = dict(submission_id="s", pair_id=huge, choice="left", left_clip_id=1)
    r = api.post("/api/annotator/labels", "annotator", json=body)
    assert r.status_code == 422 and "pair_id" in r.json()["detail"]
    r = api.post("/api/annotator/next", "annotator", json={"exclude": [2**63]})
    assert r.status_code == 422 and "exclude" in r.json()["detail"]
    pair = dict(key="k", clip_a=huge, clip_b=1)
    r = api.post(f"{base}/pairs", "agent", json={"pairs": [pair]})
    assert r.status_code == 422 and "clip_a" in r.json()["detail"]
    r = api.post(f"{base}/metrics", "agent", json={"records": [{"env_step": huge}]})
    assert r.status_code == 422 and "env_step" in r.json()["detail"]

    good = dict(name="e2", task="door-close-v3", method="ubp2", budget=5)
    for field, bad in (("task", "door\x00"), ("description", "a\x00b")):
        r = api.post("/api/agent/experiments", "agent", json={**good, field: bad})
        assert r.status_code == 422, r.text
        assert r.json()["detail"] == f"{field}: text must not contain the NUL character"
    headers = {**api.as_("agent"), "content-type": "application/json"}
    for config in (b'{"x": NaN}', b'{"x": [1, {"y": Infinity}]}'):
        content = b'{"name": "e3", "task": "t", "method": "m", "budget": 5, "config": ' + config
        r = api.client.post("/api/agent/experiments", headers=headers, content=content + b"}")
        assert r.status_code == 422 and "finite" in r.json()["detail"], r.text
    content = b'{"records": [{"env_step": 1, "loss": NaN}]}'
    r = api.client.post(f"{base}/metrics", headers=headers, content=content)
    assert r.status_code == 422 and "finite" in r.json()["detail"]
    names = [e["name"] for e in api.get("/api/researcher/experiments", "researcher").json()]
    assert names == [exp["name"]]  # nothing half-stored
    assert api.post("/api/agent/experiments", "agent", json=good).status_code == 201


def test_a_clip_link_with_a_mangled_signature_is_refused(api):
    seed_experiment(api.agent_client(), pairs=1)
    r = api.client.get("/clips/1", params={"expires": 2**40, "sig": "é" * 24})
    assert r.status_code == 403 and "not valid" in r.json()["detail"]
