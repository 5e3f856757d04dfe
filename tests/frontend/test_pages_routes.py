"""The page routes in process (no browser): pages, and the vendored charting library with a
clear 404 when `npm ci` has not been run."""

from __future__ import annotations

from fastapi.testclient import TestClient

from backend.app import create_app
from backend.routes import pages
from backend.settings import ServiceSettings


def client(tmp_path) -> TestClient:
    # Without `with`, the app's lifespan (the database) does not start: these routes need none.
    return TestClient(create_app(ServiceSettings(data_dir=tmp_path)))


def test_pages_are_served(tmp_path):
    c = client(tmp_path)
    assert c.get("/", follow_redirects=False).headers["location"] == "/annotate"
    for path in ("/annotate", "/dashboard"):
        r = c.get(path)
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/html")
    assert c.get("/static/annotate.js").status_code == 200


def test_vendor_serves_only_its_list(tmp_path):
    c = client(tmp_path)
    r = c.get("/vendor/uplot/../../package.json")
    assert r.status_code == 404
    r = c.get("/vendor/uplot/uPlot.esm.js")
    assert r.status_code == 404
    assert "no vendored file" in r.json()["detail"]
    if (pages.NODE_MODULES / "uplot/dist/uPlot.iife.min.js").is_file():
        r = c.get("/vendor/uplot/uPlot.iife.min.js")
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/javascript")


def test_vendor_without_node_modules_says_what_to_run(tmp_path, monkeypatch):
    monkeypatch.setattr(pages, "NODE_MODULES", tmp_path / "node_modules")
    r = client(tmp_path).get("/vendor/uplot/uPlot.iife.min.js")
    assert r.status_code == 404
    assert "npm ci" in r.json()["detail"]
