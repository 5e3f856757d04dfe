"""Clip uploads (checked), clip serving (signed URLs, Range), and hidden oracle data."""

from __future__ import annotations

import hashlib
import json
import time

import pytest

from backend.security import sign_clip
from tests.service_helpers import clip_meta, make_mp4, seed_experiment, upload_clip

pytestmark = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


def _experiment(api):
    r = api.post(
        "/api/agent/experiments",
        "agent",
        json=dict(name="clips", task="door-close-v3", method="ubp2", budget=10),
    )
    return r.json()["id"]


def _upload(api, exp, data, **meta):
    return api.post(
        f"/api/agent/experiments/{exp}/clips",
        "agent",
        data={"meta": json.dumps(clip_meta(data, **meta))},
        files={"file": ("c.mp4", data, "video/mp4")},
    )


def test_upload_is_checked_and_idempotent(api):
    exp = _experiment(api)
    data = make_mp4()
    first = _upload(api, exp, data)
    assert first.status_code == 201
    again = _upload(api, exp, data)
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    stored = list((api.settings.clip_dir).rglob("*.mp4"))
    assert len(stored) == 1 and stored[0].read_bytes() == data
    assert stored[0].name == f"{hashlib.sha256(data).hexdigest()}.mp4"


def test_bad_uploads_get_clear_4xx_and_store_nothing(api):
    exp = _experiment(api)
    data = make_mp4()
    wrong_sum = _upload(api, exp, data, sha256="0" * 64)
    assert wrong_sum.status_code == 400 and "SHA-256" in wrong_sum.json()["detail"]
    text = b"<html>not a video</html>"
    not_video = _upload(api, exp, text)
    assert not_video.status_code == 415
    webm_claimed = _upload(api, exp, data, codec="vp9")
    assert webm_claimed.status_code == 415
    bad_meta = _upload(api, exp, data, frame_count=-1)
    assert bad_meta.status_code == 422 and "frame_count" in bad_meta.json()["detail"]
    not_json = api.post(
        f"/api/agent/experiments/{exp}/clips",
        "agent",
        data={"meta": "{"},
        files={"file": ("c.mp4", data, "video/mp4")},
    )
    assert not_json.status_code == 422
    missing_file = api.post(f"/api/agent/experiments/{exp}/clips", "agent", data={"meta": "{}"})
    assert missing_file.status_code == 422
    assert not [p for p in api.settings.clip_dir.rglob("*") if p.is_file()]


def test_oversized_clip_is_413(make):
    api = make(max_clip_bytes=10_000)
    exp = _experiment(api)
    big = make_mp4(frames=60, size=128)
    assert len(big) > 10_000
    r = _upload(api, exp, big)
    assert r.status_code == 413
    assert not [p for p in api.settings.clip_dir.rglob("*") if p.is_file()]


def test_clip_urls_serve_ranges(api):
    seed_experiment(api.agent_client(), pairs=1)
    pair = api.post("/api/annotator/next", "annotator", json={}).json()["pair"]
    url = pair["left"]["url"]
    whole = api.client.get(url, headers={})
    assert whole.status_code == 200 and whole.headers["content-type"] == "video/mp4"
    assert whole.headers["accept-ranges"] == "bytes"
    part = api.client.get(url, headers={"Range": "bytes=100-199"})
    assert part.status_code == 206
    assert part.headers["content-range"] == f"bytes 100-199/{len(whole.content)}"
    assert part.content == whole.content[100:200]
    tail = api.client.get(url, headers={"Range": "bytes=-10"})
    assert tail.status_code == 206 and tail.content == whole.content[-10:]
    bad = api.client.get(url, headers={"Range": f"bytes={len(whole.content) + 5}-"})
    assert bad.status_code == 416


def test_clip_urls_need_a_valid_unexpired_signature(api):
    seed_experiment(api.agent_client(), pairs=1)
    key = api.client.app.state.signing_key
    future = int(time.time()) + 60
    good = api.client.get(f"/clips/1?expires={future}&sig={sign_clip(key, 1, future)}")
    assert good.status_code == 200
    other_clip = api.client.get(f"/clips/2?expires={future}&sig={sign_clip(key, 1, future)}")
    assert other_clip.status_code == 403
    past = int(time.time()) - 1
    expired = api.client.get(f"/clips/1?expires={past}&sig={sign_clip(key, 1, past)}")
    assert expired.status_code == 403 and "expired" in expired.json()["detail"]
    unsigned = api.client.get("/clips/1")
    assert unsigned.status_code == 422


def test_no_path_traversal(api):
    seed_experiment(api.agent_client(), pairs=1)
    (api.settings.data_dir / "secret.key").exists()
    for path in ("/clips/../secret.key", "/clips/..%2Fsecret.key", "/clips/%2e%2e/ubp2.sqlite3"):
        r = api.client.get(path)
        assert r.status_code in (404, 422), path
        assert b"ubp2_" not in r.content and b"SQLite" not in r.content


def test_oracle_returns_are_for_the_teacher_only(api):
    exp, pairs = seed_experiment(api.agent_client(), pairs=1)
    oracle = f"/api/teacher/pairs/{pairs[0]['id']}/oracle"
    assert api.get(oracle, "annotator").status_code == 403
    r = api.get(oracle, "teacher")
    assert r.status_code == 200
    assert (r.json()["a"]["true_return"], r.json()["b"]["true_return"]) == (0.0, 1.0)
    # nothing an annotator can read carries the true returns
    view = api.post("/api/annotator/next", "annotator", json={}).text
    me = api.get("/api/annotator/me", "annotator").text
    clip = upload_clip(api.agent_client(), exp["id"], make_mp4(hue=9), true_return=5.0)
    for body in (view, me, json.dumps(clip)):
        assert "true_return" not in body and "success" not in body
