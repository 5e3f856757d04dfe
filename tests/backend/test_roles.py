"""Every route states who may call it; each role is refused everywhere else.

The table is the app's own route list: a new route without a role check fails here."""

from __future__ import annotations

import re

import pytest

from backend.app import create_app
from backend.routes_table import operations
from backend.settings import ServiceSettings
from tests.backend.conftest import ROLES

# Routes open to anyone, and why.
PUBLIC = {
    "/api/health": "liveness probe",
    "/clips/{clip_id}": "authorised by its signed URL (tested in test_clips.py)",
    "/": "page shell; the page then signs in with a token",
    "/annotate": "page shell",
    "/dashboard": "page shell",
    "/vendor/{name:path}": "the pages' JavaScript libraries",
}


_APP = create_app(ServiceSettings(data_dir="/tmp/ubp2-route-table"))
_OPS = operations(_APP)


def _openapi_operations():
    """(method, path) of every operation in the OpenAPI document."""
    return {
        (method.upper(), path) for path, item in _APP.openapi()["paths"].items() for method in item
    }


def test_every_route_checks_a_role_or_is_listed_public():
    unchecked = [
        f"{op.method} {op.path}" for op in _OPS if op.roles is None and op.path not in PUBLIC
    ]
    assert unchecked == []
    # the walk saw every operation the OpenAPI document lists, and the public list is not stale
    assert _openapi_operations() <= {(op.method, op.path) for op in _OPS}
    assert set(PUBLIC) <= {op.path for op in _OPS}


CASES = [
    (op.method, op.path, role, role in (op.roles or ()))
    for op in _OPS
    if op.path not in PUBLIC
    for role in (*ROLES, None)
]


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_role_table(api):
    refused, admitted = [], []
    for method, path, role, allowed in CASES:
        url = re.sub(r"\{[^}]+\}", "1", path)
        headers = api.as_(role) if role else {}
        r = api.client.request(method, url, headers=headers)
        if role is None:
            if r.status_code != 401:
                refused.append((method, path, "anonymous", r.status_code))
        elif allowed and r.status_code in (401, 403):
            admitted.append((method, path, role, r.status_code))
        elif not allowed and r.status_code != 403:
            refused.append((method, path, role, r.status_code))
    assert refused == [], "these should have been refused"
    assert admitted == [], "these should have been admitted"
    assert len(CASES) > 60


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_deactivated_account_is_refused(api):
    bob = api.add_account("bob", "annotator")
    assert api.get("/api/annotator/me", bob).status_code == 200
    me = api.get("/api/annotator/me", bob).json()["annotator"]["id"]
    r = api.client.patch(
        f"/api/researcher/annotators/{me}", headers=api.as_("researcher"), json={"active": False}
    )
    assert r.status_code == 200
    r = api.get("/api/annotator/me", bob)
    assert r.status_code == 401 and "not valid" in r.json()["detail"]


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_researcher_cannot_lock_themselves_out(api):
    me = api.ids["researcher"]
    url = f"/api/researcher/annotators/{me}"
    r = api.client.patch(url, headers=api.as_("researcher"), json={"active": False})
    assert r.status_code == 409 and "your own account" in r.json()["detail"]
    assert api.get("/api/researcher/annotators", "researcher").status_code == 200  # still in
    r = api.client.patch(url, headers=api.as_("researcher"), json={"active": True})
    assert r.status_code == 200 and r.json()["active"] is True


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_made_up_token_is_refused_with_a_readable_message(api):
    r = api.get("/api/annotator/me", "ubp2_not-a-token")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert "not valid" in r.json()["detail"]
