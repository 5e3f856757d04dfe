"""Leases, labels, idempotency, conflicts, undo, budget and the agent's feed, through the API
(the app in process, on a real SQLite file and on a real PostgreSQL server)."""

from __future__ import annotations

import time

from sqlalchemy import text

from tests.service_helpers import seed_experiment


def _next(api, who, exclude=()):
    r = api.post("/api/annotator/next", who, json={"exclude": list(exclude)})
    assert r.status_code == 200, r.text
    return r.json()


def _answer(api, who, pair, choice="left", sid=None, answer_ms=1500):
    return api.post(
        "/api/annotator/labels",
        who,
        json=dict(
            submission_id=sid or f"{who}-{pair['pair_id']}-{choice}",
            pair_id=pair["pair_id"],
            choice=choice,
            left_clip_id=pair["left"]["clip_id"],
            answer_ms=answer_ms,
        ),
    )


def _rows(api, sql, **params):
    with api.engine.connect() as conn:
        return conn.execute(text(sql), params).all()


def test_pairs_go_out_highest_score_first_and_never_to_two_annotators(api):
    _, pairs = seed_experiment(api.agent_client(), pairs=4)
    api.add_account("bob", "annotator")
    seen = []
    for who in ("annotator", "bob", "annotator", "bob"):
        got = _next(api, who, exclude=[p for p, w in seen if w == who])
        assert got["state"] == "pair"
        seen.append((got["pair"]["pair_id"], who))
    # seed_experiment scores pair i with 4 - i: the queue hands them out in that order
    assert [p for p, _ in seen] == [p["id"] for p in pairs]
    assert len({p for p, _ in seen}) == 4
    assert _next(api, "teacher")["state"] == "waiting"


def test_asking_again_returns_the_pair_already_held(api):
    seed_experiment(api.agent_client(), pairs=3)
    first = _next(api, "annotator")["pair"]
    again = _next(api, "annotator")["pair"]
    assert again["pair_id"] == first["pair_id"]
    assert (again["left"]["clip_id"], again["right"]["clip_id"]) == (
        first["left"]["clip_id"],
        first["right"]["clip_id"],
    )
    prefetch = _next(api, "annotator", exclude=[first["pair_id"]])["pair"]
    assert prefetch["pair_id"] != first["pair_id"]


def test_an_expired_lease_frees_the_pair(make):
    api = make(lease_seconds=0.3)
    seed_experiment(api.agent_client(), pairs=1)
    held = _next(api, "annotator")["pair"]
    assert _next(api, "teacher")["state"] == "waiting"
    time.sleep(0.4)
    taken = _next(api, "teacher")
    assert taken["state"] == "pair" and taken["pair"]["pair_id"] == held["pair_id"]
    # the first annotator's late answer is refused, not silently added
    late = _answer(api, "annotator", held)
    assert late.status_code == 409 and "another annotator" in late.json()["detail"]


def test_a_late_answer_still_counts_when_nobody_took_the_pair(make):
    api = make(lease_seconds=0.2)
    seed_experiment(api.agent_client(), pairs=1)
    held = _next(api, "annotator")["pair"]
    time.sleep(0.3)
    assert _answer(api, "annotator", held).status_code == 201


def test_resubmission_is_one_label_and_a_different_answer_is_409(api):
    seed_experiment(api.agent_client(), pairs=2)
    pair = _next(api, "annotator")["pair"]
    first = _answer(api, "annotator", pair, "left", sid="s-1")
    again = _answer(api, "annotator", pair, "left", sid="s-1")
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json()["id"] == first.json()["id"] and again.json()["duplicate"] is True
    other = _answer(api, "annotator", pair, "right", sid="s-2")
    assert other.status_code == 409 and "already answered" in other.json()["detail"]
    reused = _answer(api, "annotator", pair, "right", sid="s-1")
    assert reused.status_code == 409 and "different answer" in reused.json()["detail"]
    rows = _rows(api, "SELECT choice FROM labels")
    assert [r.choice for r in rows] == ["left"]


def test_sides_are_recorded_and_turned_into_the_pairs_terms(api):
    _, pairs = seed_experiment(api.agent_client(), pairs=1)
    pair = _next(api, "annotator")["pair"]
    left_is_a = pair["left"]["clip_id"] == pairs[0]["clip_a"]
    label = _answer(api, "annotator", pair, "left", answer_ms=2345).json()
    assert label["preference"] == ("a" if left_is_a else "b")
    row = _rows(api, "SELECT left_clip_id, right_clip_id, answer_ms, preference FROM labels")[0]
    assert (row.left_clip_id, row.right_clip_id) == (
        pair["left"]["clip_id"],
        pair["right"]["clip_id"],
    )
    assert row.answer_ms == 2345


def test_left_right_order_is_drawn_per_lease(make):
    api = make()
    seed_experiment(api.agent_client(), pairs=40)
    swapped = 0
    exclude = []
    for _ in range(40):
        pair = _next(api, "annotator", exclude=exclude)["pair"]
        assert _answer(api, "annotator", pair).status_code == 201
        swapped += pair["left"]["clip_id"] > pair["right"]["clip_id"]
    assert 8 <= swapped <= 32  # both orders occur (p of failing by chance < 1e-4)


def test_undo_within_the_window_gives_the_pair_back_and_refunds_the_budget(make):
    api = make(undo_window_seconds=5)
    exp, _ = seed_experiment(api.agent_client(), pairs=2, budget=2)
    pair = _next(api, "annotator")["pair"]
    label = _answer(api, "annotator", pair, "left").json()
    r = api.post("/api/annotator/labels/undo", "annotator", json={})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["label"]["id"] == label["id"] and body["label"]["undone_at"] is not None
    assert body["pair"]["pair_id"] == pair["pair_id"]
    assert _next(api, "annotator")["pair"]["pair_id"] == pair["pair_id"]
    assert _answer(api, "annotator", pair, "right", sid="again").status_code == 201
    rows = _rows(api, "SELECT choice, undone_at FROM labels ORDER BY id")
    assert [(r.choice, r.undone_at is None) for r in rows] == [("left", False), ("right", True)]
    spent = _rows(api, "SELECT labels_count FROM experiments WHERE id = :i", i=exp["id"])
    assert spent[0].labels_count == 1


def test_undo_after_the_window_is_refused(make):
    api = make(undo_window_seconds=0.6)
    seed_experiment(api.agent_client(), pairs=1)
    pair = _next(api, "annotator")["pair"]
    _answer(api, "annotator", pair)
    time.sleep(0.2)  # inside the window but within the 0.5 s safety margin
    r = api.post("/api/annotator/labels/undo", "annotator", json={})
    assert r.status_code == 409 and "undo window" in r.json()["detail"]
    assert _rows(api, "SELECT count(*) AS n FROM labels WHERE undone_at IS NULL")[0].n == 1


def test_budget_stops_leases_and_labels(api):
    exp, _ = seed_experiment(api.agent_client(), pairs=3, budget=2)
    api.add_account("bob", "annotator")
    a = _next(api, "annotator")["pair"]
    b = _next(api, "bob")["pair"]
    # two leases out for a budget of two: nobody else is given a pair to answer in vain
    assert _next(api, "teacher")["state"] == "waiting"
    assert _answer(api, "annotator", a).status_code == 201
    assert _answer(api, "bob", b).status_code == 201
    assert _next(api, "teacher")["state"] == "budget_reached"
    stats = api.get(f"/api/researcher/experiments/{exp['id']}/stats", "researcher").json()
    assert (stats["budget_spent"], stats["budget_remaining"]) == (2, 0)


def test_redundant_pairs_go_to_several_annotators_once_each(api):
    seed_experiment(api.agent_client(), pairs=1, redundancy=2)
    api.add_account("bob", "annotator")
    a = _next(api, "annotator")["pair"]
    b = _next(api, "bob")["pair"]
    assert a["pair_id"] == b["pair_id"]
    assert _next(api, "teacher")["state"] == "waiting"
    assert _answer(api, "annotator", a).status_code == 201
    assert _next(api, "annotator", exclude=[])["state"] == "waiting"  # not the same pair again
    assert _answer(api, "bob", b).status_code == 201
    assert _rows(api, "SELECT status FROM pairs")[0].status == "labelled"


def test_retired_pairs_are_not_handed_out_and_late_answers_are_refused(api):
    exp, _ = seed_experiment(api.agent_client(), pairs=2)
    held = _next(api, "annotator")["pair"]
    r = api.post(
        f"/api/agent/experiments/{exp['id']}/pairs/retire", "agent", json={"keys": ["p0", "p1"]}
    )
    assert r.json() == {"retired": ["p0", "p1"], "not_retired": []}
    assert _next(api, "annotator")["state"] == "waiting"
    late = _answer(api, "annotator", held)
    assert late.status_code == 409 and "retired" in late.json()["detail"]


def test_feed_serves_final_labels_in_order_and_skips_undone_ones(make):
    api = make(undo_window_seconds=1.0)
    exp, _ = seed_experiment(api.agent_client(), pairs=3)
    feed = f"/api/agent/experiments/{exp['id']}/labels"
    p1 = _next(api, "annotator")["pair"]
    _answer(api, "annotator", p1, "left")
    api.post("/api/annotator/labels/undo", "annotator", json={})
    _answer(api, "annotator", p1, "right", sid="redo")
    p2 = _next(api, "teacher")["pair"]
    _answer(api, "teacher", p2, "equal")  # the teacher cannot undo: final at once
    early = api.get(feed, "agent", params={"after": 0}).json()
    # the human's label is inside its undo window; the teacher's comes after it, so it waits
    assert early["labels"] == [] and early["waiting_final"] == 2
    t0 = time.monotonic()
    late = api.get(feed, "agent", params={"after": 0, "wait": 5}).json()
    assert 0.3 < time.monotonic() - t0 < 3
    assert [lab["preference"] for lab in late["labels"]] == [
        "a" if p1["left"]["clip_id"] > p1["right"]["clip_id"] else "b",
        "equal",
    ]
    assert late["labels"][0]["pair_key"] == "p0"
    rest = api.get(feed, "agent", params={"after": late["cursor"]}).json()
    assert rest["labels"] == [] and rest["cursor"] == late["cursor"]


def test_feed_long_poll_returns_when_a_label_arrives(api):
    exp, _ = seed_experiment(api.agent_client(), pairs=1)
    t0 = time.monotonic()
    r = api.get(f"/api/agent/experiments/{exp['id']}/labels", "agent", params={"wait": 0.6})
    assert r.json()["labels"] == [] and time.monotonic() - t0 >= 0.5


def test_pair_creation_is_idempotent_by_key_and_checks_clips(api):
    exp, pairs = seed_experiment(api.agent_client(), pairs=1)
    url = f"/api/agent/experiments/{exp['id']}/pairs"
    same = dict(key="p0", clip_a=pairs[0]["clip_a"], clip_b=pairs[0]["clip_b"], score=9.0)
    r = api.post(url, "agent", json={"pairs": [same]})
    assert r.status_code == 200 and r.json()["created"] == 0
    assert r.json()["pairs"][0]["id"] == pairs[0]["id"]
    clash = {**same, "clip_b": pairs[0]["clip_a"] + 1000}
    assert api.post(url, "agent", json={"pairs": [clash]}).status_code == 422
    swapped = {**same, "clip_a": pairs[0]["clip_b"], "clip_b": pairs[0]["clip_a"]}
    assert api.post(url, "agent", json={"pairs": [swapped]}).status_code == 409
    itself = {**same, "key": "new", "clip_b": pairs[0]["clip_a"]}
    r = api.post(url, "agent", json={"pairs": [itself]})
    assert r.status_code == 422 and "itself" in r.json()["detail"]
    assert _rows(api, "SELECT count(*) AS n FROM pairs")[0].n == 1


def test_an_agent_sees_only_its_own_experiments(api):
    exp, _ = seed_experiment(api.agent_client(), pairs=1)
    other = api.add_account("agent-2", "agent")
    r = api.get(f"/api/agent/experiments/{exp['id']}", other)
    assert r.status_code == 404
    r = api.post(
        "/api/agent/experiments",
        other,
        json=dict(name=exp["name"], task="door-close-v3", method="ubp2", budget=100),
    )
    assert r.status_code == 409


def test_gold_pairs_keep_a_slot_for_the_teacher_and_score_people(api):
    r = api.post(
        "/api/agent/experiments",
        "agent",
        json=dict(name="gold", task="t", method="m", budget=10, gold_fraction=1.0),
    )
    exp = r.json()
    assert exp["gold_fraction"] == 1.0
    from tests.service_helpers import make_mp4, upload_clip

    client = api.agent_client()
    a = upload_clip(client, exp["id"], make_mp4(hue=1), true_return=1.0)
    b = upload_clip(client, exp["id"], make_mp4(hue=2), true_return=2.0)
    pairs = api.post(
        f"/api/agent/experiments/{exp['id']}/pairs",
        "agent",
        json={"pairs": [dict(key="g", clip_a=a["id"], clip_b=b["id"], score=1.0)]},
    ).json()["pairs"]
    assert pairs[0]["gold"] is True and pairs[0]["labels_needed"] == 2
    api.add_account("bob", "annotator")
    human = _next(api, "annotator")["pair"]
    assert _next(api, "bob")["state"] == "waiting"  # the other slot is the teacher's
    teacher = api.post("/api/annotator/next", "teacher", json={"gold_only": True}).json()
    assert teacher["state"] == "pair" and teacher["pair"]["pair_id"] == human["pair_id"]
    # the person says a, the teacher says b
    a_side = "left" if human["left"]["clip_id"] == a["id"] else "right"
    assert _answer(api, "annotator", human, a_side).status_code == 201
    t_pair = teacher["pair"]
    b_side = "left" if t_pair["left"]["clip_id"] == b["id"] else "right"
    assert _answer(api, "teacher", t_pair, b_side).status_code == 201
    stats = api.get(f"/api/researcher/experiments/{exp['id']}/stats", "researcher").json()
    assert (stats["teacher_agreement"], stats["teacher_agreement_pairs"]) == (0.0, 1)
    # the teacher with gold_only gets nothing from ordinary pairs
    seed_experiment(api.agent_client(), name="plain", pairs=1)
    none = api.post("/api/annotator/next", "teacher", json={"gold_only": True}).json()
    assert none["state"] in ("waiting", "budget_reached")
