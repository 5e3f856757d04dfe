"""Fixtures for the page tests: Debian's chromium driven headless by Playwright, against a real
`python -m backend serve` with a real SQLite file (tests/service_helpers.py)."""

from __future__ import annotations

import logging
import os
import shutil
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.service_helpers import FIGURE, Service

log = logging.getLogger("ubp2.tests.frontend")
CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
VIEWPORT = {"width": 1366, "height": 768}
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--autoplay-policy=no-user-gesture-required",
]


@pytest.fixture(scope="session")
def browser():
    if not CHROMIUM.exists() or shutil.which(str(CHROMIUM)) is None:
        message = f"{CHROMIUM} is missing: `scripts/setup.sh --test` installs it"
        if os.environ.get("UBP2_REQUIRE_CHROMIUM") == "1":
            pytest.fail(message)
        pytest.skip(message)
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True
        )
        yield browser
        browser.close()


@dataclass
class Site:
    """A running service with a researcher account, and helpers to make more accounts."""

    service: Service
    researcher: str

    @property
    def url(self) -> str:
        return self.service.url

    def client(self, token: str) -> httpx.Client:
        return httpx.Client(
            base_url=self.url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )

    def account(self, name: str, role: str) -> tuple[int, str]:
        """(account id, token) of a new account."""
        with self.client(self.researcher) as c:
            r = c.post("/api/researcher/annotators", json={"name": name, "role": role})
            r.raise_for_status()
            return r.json()["id"], r.json()["token"]

    def set_active(self, account_id: int, active: bool) -> None:
        with self.client(self.researcher) as c:
            c.patch(f"/api/researcher/annotators/{account_id}", json={"active": active})

    def labels(self, **where) -> list[dict]:
        """Rows of the `labels` table, read straight from the SQLite file (read-only)."""
        path = self.service.data_dir / "ubp2.sqlite3"
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            db.row_factory = sqlite3.Row
            clause = " AND ".join(f"{k} = ?" for k in where) or "1"
            rows = db.execute(
                f"SELECT * FROM labels WHERE {clause} ORDER BY id", tuple(where.values())
            ).fetchall()
        return [dict(r) for r in rows]


def start_site(data_dir: Path, **env: str) -> Site:
    service = Service(data_dir, env=env)
    researcher = service.token("researcher", "researcher")
    service.start()
    return Site(service, researcher)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Iterator[Site]:
    site = start_site(tmp_path_factory.mktemp("service"), UBP2_UNDO_WINDOW_SECONDS="30")
    yield site
    site.service.stop()


@pytest.fixture
def context(browser):
    context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
    yield context
    context.close()


@pytest.fixture
def page(context):
    """A page at 1366×768; the test fails if the page's JavaScript throws."""
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    yield page
    assert not errors, f"JavaScript errors on the page: {errors}"


@pytest.fixture
def report_figure(request):
    """`report_figure(name, text)`: a measured figure, shown in pytest's closing summary (by
    tests/conftest.py, which gathers them from every worker)."""

    def report(name: str, text: str) -> None:
        request.node.user_properties.append((FIGURE, f"{name}: {text}"))
        log.info("%s: %s", name, text)

    return report


def screenshot(page, name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path))
    return path
