"""The annotator page in headless Chromium against a real service: keys, undo, the labels in
the database, frame lock, the waiting / budget / lost-connection / expired-token states,
answer-to-playing latency with prefetch, and page weight."""

from __future__ import annotations

import json
import statistics

import pytest

from tests.frontend.conftest import ARTIFACTS, screenshot, start_site
from tests.service_helpers import make_mp4, seed_experiment, upload_clip

KEYS = {"left": "ArrowLeft", "right": "ArrowRight", "equal": "ArrowDown", "skip": "s"}


def open_annotator(page, site, token: str, experiment_id: int) -> None:
    page.goto(f"{site.url}/annotate?experiment={experiment_id}")
    page.fill("#token", token)
    page.press("#token", "Enter")


def wait_pair(page, previous: int | None = None, *, next_ready: bool = False) -> dict:
    """Wait until a pair other than `previous` is on screen and playable; its page state."""
    page.wait_for_function(
        """([previous, nextReady]) => {
            const s = window.ubp2.now();
            return s.state === "pair" && s.playable && s.pairId !== previous
                && (!nextReady || s.nextReady);
        }""",
        arg=[previous, next_ready],
        timeout=15_000,
    )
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
    shown, previous = [], None
    for i, choice in enumerate(choices):
        state = wait_pair(page, previous)
        assert expect_text.inner_text() == "Better: the robot closes the door."
        if i == 3:
            screenshot(page, "annotate.png")
        page.wait_for_timeout(120)  # a (very) quick person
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
    page.wait_for_timeout(120)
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
        assert 100 <= r["answer_ms"] < 15_000, r
        assert r["right_clip_id"] != r["left_clip_id"]
        # The preference is stated in the pair's own order: a sanity check of the sides.
        if r["choice"] in ("left", "right"):
            assert r["preference"] in ("a", "b")
        else:
            assert r["preference"] == r["choice"]
