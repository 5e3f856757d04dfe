"""The researcher dashboard in headless Chromium against a real service: a study with labels
from two annotators and the teacher, and the agent's metrics; figures, plots, live refresh and
the exports."""

from __future__ import annotations

import random

from backend.routes.pages import NODE_MODULES
from tests.frontend.conftest import screenshot
from tests.service_helpers import seed_experiment


def answer(site, token: str, experiment_id: int, choices: list[str]) -> None:
    """Label the next pairs through the API, as the annotator page would."""
    rng = random.Random(token)
    with site.client(token) as c:
        for i, choice in enumerate(choices):
            r = c.post("/api/annotator/next", json={"experiment_id": experiment_id})
            pair = r.json()["pair"]
            assert pair is not None, r.json()
            r = c.post(
                "/api/annotator/labels",
                json=dict(
                    submission_id=f"{token[-8:]}-{i}",
                    pair_id=pair["pair_id"],
                    choice=choice,
                    left_clip_id=pair["left"]["clip_id"],
                    answer_ms=rng.randint(800, 9000),
                ),
            )
            assert r.status_code == 201, r.text


def test_dashboard_shows_a_study(site, page, tmp_path):
    assert (NODE_MODULES / "uplot").is_dir(), "the charting library is missing: npm ci in frontend/"
    _, agent = site.account("agent-study", "agent")
    with site.client(agent) as c:
        exp, _ = seed_experiment(c, name="door-close-study", pairs=8, budget=40, redundancy=3)
        records = [
            dict(
                env_step=2000 * i,
                success=min(1.0, 0.1 * i),
                reward_accuracy=0.5 + 0.04 * i,
                beta_r=1.0 / (1 + i),
                beta_d=0.5 / (1 + 0.5 * i),
                beta_v=0.2,
                labels_used=3 * i,
            )
            for i in range(12)
        ]
        c.post(f"/api/agent/experiments/{exp['id']}/metrics", json={"records": records})
    for name, role, choices in (
        ("ann-a", "annotator", ["left", "right", "left", "equal", "skip", "right"]),
        ("ann-b", "annotator", ["left", "left", "right", "right"]),
        ("teacher", "teacher", ["left", "right", "right", "left"]),
    ):
        _, token = site.account(f"{name}-study", role)
        answer(site, token, exp["id"], choices)

    page.goto(f"{site.url}/dashboard?refresh=1#experiment={exp['id']}")
    page.fill("#token", site.researcher)
    page.press("#token", "Enter")
    page.wait_for_selector("body[data-state=ready]")
    page.wait_for_function("document.querySelectorAll('.chart canvas').length >= 4")
    assert page.inner_text("#exp-title") == "door-close-study"
    assert page.inner_text("#budget-text") == "14 of 40 spent · 26 left"
    tiles = page.inner_text("#tiles")
    for term in ("Queue depth", "Skip rate", "Equal rate", "Left chosen", "Annotator agreement"):
        assert term in tiles
    listed = page.locator(f"#experiments button[data-experiment-id='{exp['id']}']")
    assert "running" in listed.inner_text()
    page.wait_for_timeout(300)  # let the plots settle for the picture
    screenshot(page, "dashboard.png")

    # Live: a new label shows up without a reload.
    _, token = site.account("ann-c-study", "annotator")
    answer(site, token, exp["id"], ["right"])
    page.wait_for_function(
        "document.getElementById('budget-text').textContent.startsWith('15 of 40')",
        timeout=10_000,
    )

    with page.expect_download() as got:
        page.click("button.export[data-format=jsonl]")
    path = tmp_path / "labels.jsonl"
    got.value.save_as(path)
    assert got.value.suggested_filename == "door-close-study-labels.jsonl"
    assert len(path.read_text().splitlines()) == 15
    with page.expect_download() as got:
        page.click("button.export[data-format=parquet]")
    path = tmp_path / "labels.parquet"
    got.value.save_as(path)
    assert path.read_bytes()[:4] == b"PAR1"


def test_dashboard_without_the_charting_library(site, page):
    """Without `npm ci` the figures still show, with a note where the plots would be."""
    _, agent = site.account("agent-bare", "agent")
    with site.client(agent) as c:
        exp, _ = seed_experiment(c, name="bare", pairs=1)
    page.route("**/vendor/**", lambda route: route.fulfill(status=404, body="{}"))
    page.goto(f"{site.url}/dashboard#experiment={exp['id']}")
    page.fill("#token", site.researcher)
    page.press("#token", "Enter")
    page.wait_for_selector("body[data-refreshed]")
    assert "npm ci" in page.inner_text("#chart-learning")
