"""The annotator page in headless Chromium against a real service: keys, undo, the labels in
the database, frame lock, the waiting / budget / lost-connection / expired-token states,
answer-to-playing latency with prefetch, and page weight."""

from __future__ import annotations

import json
import statistics

from tests.frontend.conftest import ARTIFACTS, screenshot, start_site
from tests.service_helpers import make_mp4, seed_experiment, upload_clip

KEYS = {"left": "ArrowLeft", "right": "ArrowRight", "equal": "ArrowDown", "skip": "s"}


def open_annotator(page, site, token: str, experiment_id: int) -> None:
    page.goto(f"{site.url}/annotate?experiment={experiment_id}")
    page.fill("#token", token)
    page.press("#token", "Enter")


def wait_pair(page, previous: int | None = None, *, next_ready: bool = False) -> dict:
    """Wait until a pair other than `previous` is on screen and playable; its page state."""
    try:
        page.wait_for_function(
            """([previous, nextReady]) => {
                const s = window.ubp2.now();
                return s.state === "pair" && s.playable && s.pairId !== previous
                    && (!nextReady || s.nextReady);
            }""",
            arg=[previous, next_ready],
            timeout=15_000,
        )
    except Exception as exc:
        state = page.evaluate("window.ubp2 && window.ubp2.now()")
        raise AssertionError(f"no new pair on screen; the page says {state}") from exc
    return page.evaluate("window.ubp2.now()")


def wait_sent(page) -> None:
    page.wait_for_function("window.ubp2.now().pending === 0", timeout=15_000)


def experiment(site, name: str, pairs: int, **kw) -> tuple[dict, str]:
    _, agent = site.account(f"agent-{name}", "agent")
    with site.client(agent) as c:
        exp, _ = seed_experiment(c, name=name, pairs=pairs, **kw)
    return exp, agent


def test_label_ten_pairs_with_keys_then_undo(site, page):
    exp, _ = experiment(site, "keys", pairs=11)
    account_id, token = site.account("ann-keys", "annotator")
    open_annotator(page, site, token, exp["id"])
    expect_text = page.locator("#task")
    choices = ["left", "right", "equal", "skip", "left", "right", "equal", "left", "right", "left"]
    shown, waits, previous = [], {}, None
    for i, choice in enumerate(choices):
        state = wait_pair(page, previous)
        assert expect_text.inner_text() == "Better: the robot closes the door."
        if i == 3:
            screenshot(page, "annotate.png")
        waits[state["pairId"]] = 150 + 40 * i  # a (very) quick person, slower each time
        page.wait_for_timeout(waits[state["pairId"]])
        key = "=" if (choice == "equal" and i == 6) else KEYS[choice]
        page.keyboard.press(key)
        shown.append((state["pairId"], state["leftClipId"], choice))
        previous = state["pairId"]
    wait_sent(page)

    # Undo the tenth answer (already stored): its pair comes back; answer it anew.
    page.keyboard.press("u")
    page.wait_for_function(f"window.ubp2.now().pairId === {shown[-1][0]}", timeout=10_000)
    state = page.evaluate("window.ubp2.now()")
    assert state["pairId"] == shown[-1][0]
    page.wait_for_function("window.ubp2.now().playable")
    page.wait_for_timeout(150)
    page.keyboard.press("ArrowRight")
    wait_sent(page)
    redo = (state["pairId"], state["leftClipId"], "right")

    rows = site.labels(annotator_id=account_id)
    assert len(rows) == 11
    undone = [r for r in rows if r["undone_at"] is not None]
    live = [r for r in rows if r["undone_at"] is None]
    assert [(r["pair_id"], r["left_clip_id"], r["choice"]) for r in undone] == [shown[-1]]
    assert [(r["pair_id"], r["left_clip_id"], r["choice"]) for r in live] == [*shown[:-1], redo]
    assert len({r["submission_id"] for r in rows}) == 11
    for r in rows:
        # From the pair being playable to the key: the test's wait, plus the test's overhead.
        wait = waits[r["pair_id"]] if r["undone_at"] or r["pair_id"] != redo[0] else 150
        assert wait <= r["answer_ms"] < wait + 2000, (r, wait)
        assert r["right_clip_id"] != r["left_clip_id"]
        # The preference is stated in the pair's own order: a sanity check of the sides.
        if r["choice"] in ("left", "right"):
            assert r["preference"] in ("a", "b")
        else:
            assert r["preference"] == r["choice"]


FRAME_STATE = """() => [...document.querySelectorAll("#work video.on-stage")].map((v) => {
    const c = document.createElement("canvas");
    c.width = v.videoWidth;
    c.height = v.videoHeight;
    const g = c.getContext("2d");
    g.drawImage(v, 0, 0);
    const row = g.getImageData(0, c.height >> 1, c.width, 1).data;
    let bar = -1;  // the first white column: the test clips draw frame i's bar at x(i)
    for (let x = 0; x < c.width; x++) {
        if (row[4 * x] > 200 && row[4 * x + 1] > 200 && row[4 * x + 2] > 200) { bar = x; break; }
    }
    return { t: v.currentTime, bar, seeking: v.seeking, ready: v.readyState };
})"""
SETTLED = """() => [...document.querySelectorAll("#work video.on-stage")]
    .every((v) => !v.seeking && v.readyState >= 2)"""


def bar_x(frame: int, frames: int = 40, size: int = 64) -> int:
    return int(frame * (size - 4) / (frames - 1))


def test_frame_lock(site, page):
    exp, _ = experiment(site, "lock", pairs=2)
    _, token = site.account("ann-lock", "annotator")
    open_annotator(page, site, token, exp["id"])
    wait_pair(page)
    fps = 20
    for _ in range(8):  # while playing: the right clip follows the left within a frame or so
        page.wait_for_timeout(100)
        left, right = page.evaluate(FRAME_STATE)
        if not (left["seeking"] or right["seeking"]):
            assert abs(left["t"] - right["t"]) <= 1.5 / fps

    page.keyboard.press(" ")  # pause both
    page.wait_for_function(SETTLED)
    start = page.evaluate("window.ubp2.now()")
    for target in (25, 7, 39, 0):
        page.evaluate(
            """(frame) => { const s = document.getElementById("scrub");
            s.value = frame; s.dispatchEvent(new Event("input")); }""",
            target,
        )
        page.wait_for_function(SETTLED)
        page.wait_for_timeout(50)
        left, right = page.evaluate(FRAME_STATE)
        assert abs(left["t"] - right["t"]) < 1 / fps
        assert int(left["t"] * fps) == target
        assert left["bar"] == right["bar"] == bar_x(target), (left, right, target)
        assert page.inner_text("#frame") == f"frame {target + 1} / 40"
    for _ in range(3):
        page.keyboard.press(".")
    page.keyboard.press(",")
    page.wait_for_function(SETTLED)
    page.wait_for_timeout(50)
    left, right = page.evaluate(FRAME_STATE)
    assert int(left["t"] * fps) == int(right["t"] * fps) == 2
    assert left["bar"] == right["bar"] == bar_x(2)
    # Speed applies to both clips; the pair did not change meanwhile.
    page.select_option("#speed", "0.25")
    rates = page.evaluate(
        "[...document.querySelectorAll('#work video.on-stage')].map((v) => v.playbackRate)"
    )
    assert rates == [0.25, 0.25]
    assert page.evaluate("window.ubp2.now()")["pairId"] == start["pairId"]


def test_waiting_then_budget_reached(site, page):
    _, agent = site.account("agent-empty", "agent")
    with site.client(agent) as c:
        r = c.post(
            "/api/agent/experiments",
            json=dict(name="empty", task="door-close-v3", method="ubp2", budget=1),
        )
        exp = r.json()
        _, token = site.account("ann-empty", "annotator")
        open_annotator(page, site, token, exp["id"])
        page.wait_for_selector("body[data-state=waiting]")
        assert page.inner_text("#status-title") == "The agent is preparing new queries…"

        clips = [upload_clip(c, exp["id"], make_mp4(hue=i)) for i in range(4)]
        c.post(
            f"/api/agent/experiments/{exp['id']}/pairs",
            json={
                "pairs": [
                    dict(
                        key=f"q{i}",
                        clip_a=clips[2 * i]["id"],
                        clip_b=clips[2 * i + 1]["id"],
                        score=1.0,
                    )
                    for i in range(2)
                ]
            },
        ).raise_for_status()
    wait_pair(page)  # found by polling, without a reload
    page.keyboard.press("ArrowLeft")
    page.wait_for_selector("body[data-state=budget_reached]", timeout=10_000)
    assert page.inner_text("#status-title") == "All labels collected"
    assert len(site.labels(experiment_id=exp["id"])) == 1


def test_expired_token_keeps_the_answer(site, page):
    exp, _ = experiment(site, "expiry", pairs=3)
    account_id, token = site.account("ann-expiry", "annotator")
    open_annotator(page, site, token, exp["id"])
    first = wait_pair(page)
    site.set_active(account_id, False)
    page.keyboard.press("ArrowRight")
    page.wait_for_selector("body[data-state=signin]")
    assert "expired" in page.inner_text("#signin-reason")
    assert page.evaluate("window.ubp2.now()")["pending"] == 1
    assert site.labels(annotator_id=account_id) == []

    site.set_active(account_id, True)
    page.fill("#token", token)
    page.press("#token", "Enter")
    wait_pair(page, first["pairId"])
    wait_sent(page)
    rows = site.labels(annotator_id=account_id)
    assert [(r["pair_id"], r["choice"]) for r in rows] == [(first["pairId"], "right")]


def test_reload_keeps_the_pair_and_the_unsent_answer(site, page):
    """Also: undo of an answer still queued takes it back without asking the service."""
    exp, _ = experiment(site, "reload", pairs=4)
    account_id, token = site.account("ann-reload", "annotator")
    open_annotator(page, site, token, exp["id"])
    first = wait_pair(page, next_ready=True)
    page.reload()  # signed in still (sessionStorage), and the same pair again
    assert wait_pair(page, next_ready=True)["pairId"] == first["pairId"]

    tries = []

    def refuse(route):
        tries.append(1)
        route.abort("connectionrefused")

    page.route("**/api/annotator/labels", refuse)
    page.wait_for_timeout(150)
    page.keyboard.press("ArrowRight")
    try:
        page.wait_for_function(
            "window.ubp2.now().pending === 1 && !window.ubp2.now().online", timeout=10_000
        )
    except Exception as exc:
        state = page.evaluate("window.ubp2.now()")
        notice = page.inner_text("body")[-300:]
        raise AssertionError(f"{len(tries)} tries; the page says {state}; {notice!r}") from exc
    # After the third failure the page waits 1 s before trying again: undo lands in that wait
    # (an answer on the wire is not taken back; the page says to try again in a moment).
    while len(tries) < 3:
        page.wait_for_timeout(50)
    page.wait_for_function("!window.ubp2.now().sending", timeout=10_000)
    page.keyboard.press("u")  # not sent yet: taken back from the queue
    page.wait_for_function(
        "([first]) => { const s = window.ubp2.now();"
        " return s.pairId === first && s.pending === 0 && s.playable; }",
        arg=[first["pairId"]],
        timeout=15_000,
    )
    assert len(tries) == 3  # taken back before the page tried again
    page.wait_for_timeout(150)
    page.keyboard.press("ArrowLeft")
    page.wait_for_function("window.ubp2.now().pending === 1")
    page.unroute("**/api/annotator/labels")
    page.reload()  # the queued answer comes back from sessionStorage and goes out once
    wait_pair(page, first["pairId"])
    wait_sent(page)
    rows = site.labels(annotator_id=account_id)
    assert [(r["pair_id"], r["choice"]) for r in rows] == [(first["pairId"], "left")]


def test_lost_connection_answer_arrives_once(browser, tmp_path):
    site = start_site(tmp_path / "service")
    context = browser.new_context(viewport={"width": 1366, "height": 768})
    try:
        exp, _ = experiment(site, "offline", pairs=5)
        account_id, token = site.account("ann-offline", "annotator")
        page = context.new_page()
        open_annotator(page, site, token, exp["id"])
        first = wait_pair(page, next_ready=True)

        site.service.stop()
        page.keyboard.press("ArrowLeft")  # answered while the service is down
        second = wait_pair(page, first["pairId"])  # the prefetched pair shows all the same
        page.wait_for_function("!window.ubp2.now().online", timeout=10_000)
        assert "Connection lost" in page.inner_text("#connection")
        page.wait_for_timeout(150)
        page.keyboard.press("ArrowRight")
        page.wait_for_selector("body[data-state=offline]")
        assert page.evaluate("window.ubp2.now()")["pending"] == 2
        screenshot(page, "annotate-offline.png")

        site.service.start()  # same port, same data directory
        wait_pair(page, second["pairId"])
        wait_sent(page)
        rows = site.labels(annotator_id=account_id)
        assert [(r["pair_id"], r["choice"]) for r in rows] == [
            (first["pairId"], "left"),
            (second["pairId"], "right"),
        ]

        # The answer reaches the service but its response is lost: the retry, with the same
        # submission id, gets the stored label back (200) and no second label is made.
        lost = {"done": False}
        statuses: list[int] = []

        def lose_first_response(route):
            if lost["done"]:
                route.continue_()
                return
            lost["done"] = True
            statuses.append(route.fetch().status)
            route.abort("connectionreset")

        page.route("**/api/annotator/labels", lose_first_response)
        page.on(
            "response",
            lambda r: statuses.append(r.status) if r.url.endswith("/labels") else None,
        )
        third = page.evaluate("window.ubp2.now()")
        page.wait_for_timeout(150)
        page.keyboard.press("s")
        wait_sent(page)
        assert statuses == [201, 200]
        rows = site.labels(annotator_id=account_id, pair_id=third["pairId"])
        assert [r["choice"] for r in rows] == ["skip"]
    finally:
        context.close()
        site.service.stop()


def test_latency_from_answer_to_next_pair_playing(site, page, report_figure):
    answers = 20
    exp, _ = experiment(site, "latency", pairs=answers + 2)
    _, token = site.account("ann-latency", "annotator")
    open_annotator(page, site, token, exp["id"])
    previous = None
    for i in range(answers):
        previous = wait_pair(page, previous, next_ready=True)["pairId"]
        page.wait_for_timeout(100)
        page.keyboard.press(KEYS[["left", "right", "equal", "skip"][i % 4]])
    wait_pair(page, previous)
    page.wait_for_function(
        f"window.ubp2.answers.filter((a) => a.playingAt).length >= {answers}", timeout=10_000
    )
    entries = page.evaluate("window.ubp2.answers")
    assert len(entries) == answers
    assert all(e["prefetched"] for e in entries), "every next pair should have been preloaded"
    playing = [e["playingAt"] - e["keyAt"] for e in entries]
    frames = [e["bothFramesAt"] - e["keyAt"] for e in entries if e.get("bothFramesAt")]
    result = {
        "answers": answers,
        "median_ms_to_playing": statistics.median(playing),
        "max_ms_to_playing": max(playing),
        "median_ms_to_first_new_frame": statistics.median(frames) if frames else float("nan"),
    }
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "latency.json").write_text(json.dumps(result, indent=2))
    report_figure(
        "answer key → next pair playing (median of 20, prefetched)",
        f"{result['median_ms_to_playing']:.1f} ms (max {result['max_ms_to_playing']:.1f} ms; "
        f"first new frame of both clips: {result['median_ms_to_first_new_frame']:.1f} ms)",
    )
    assert result["median_ms_to_playing"] > 0


def test_page_weight_without_clips(site, page, report_figure):
    exp, _ = experiment(site, "weight", pairs=2)
    _, token = site.account("ann-weight", "annotator")
    open_annotator(page, site, token, exp["id"])
    wait_pair(page, next_ready=True)
    sizes = page.evaluate(
        """() => [...performance.getEntriesByType("navigation"),
                  ...performance.getEntriesByType("resource")]
            .filter((e) => !new URL(e.name).pathname.startsWith("/clips/"))
            .map((e) => [new URL(e.name).pathname, e.transferSize])"""
    )
    total_kb = sum(size for _, size in sizes) / 1000
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "page_weight.json").write_text(
        json.dumps({"total_kB": total_kb, "files": sizes}, indent=2)
    )
    report_figure(
        "annotator page weight without clips", f"{total_kb:.1f} kB in {len(sizes)} requests"
    )
    assert all(size > 0 for _, size in sizes), sizes  # measured, not blocked by CORS timing rules
    assert total_kb <= 300
