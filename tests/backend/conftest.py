"""Fixtures for the service tests: a migrated database (SQLite file, and a real PostgreSQL
server when one is installed), the app in process, and accounts of every role."""

from __future__ import annotations

import contextlib
import os
import pwd
import shutil
import subprocess
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from backend import db
from backend.accounts import create_account
from backend.app import create_app
from backend.settings import ServiceSettings
from tests.service_helpers import free_port

ROLES = ("agent", "annotator", "teacher", "researcher")


# --- PostgreSQL: a private server on 127.0.0.1 for the test session --------------------------


def _pg_bindir() -> Path | None:
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"))
    return found[-1].parent if found else None


@dataclass
class PgServer:
    port: int
    proc: subprocess.Popen
    root: Path

    def url(self, database: str) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def admin(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(
            f"host=127.0.0.1 port={self.port} user=postgres dbname=postgres", autocommit=True
        ) as conn:
            conn.execute(sql)


def _as_postgres_user(cmd: list[str]) -> list[str]:
    # initdb and postgres refuse to run as root; the Debian package creates a `postgres` user.
    if os.geteuid() == 0:
        return ["runuser", "-u", "postgres", "--", *cmd]
    return cmd


@pytest.fixture(scope="session")
def pg_server():
    bindir = _pg_bindir()
    if bindir is None:
        if os.environ.get("UBP2_REQUIRE_POSTGRES") == "1":
            pytest.fail("PostgreSQL is not installed (scripts/setup.sh --test installs it)")
        pytest.skip("PostgreSQL is not installed")
    root = Path(tempfile.mkdtemp(prefix="ubp2-pg-"))
    data, sockets = root / "data", root / "sock"
    sockets.mkdir()
    if os.geteuid() == 0:
        user = pwd.getpwnam("postgres")
        for path in (root, sockets):
            os.chown(path, user.pw_uid, user.pw_gid)
    subprocess.run(
        _as_postgres_user(
            [
                str(bindir / "initdb"),
                "-D",
                str(data),
                "-U",
                "postgres",
                "--auth=trust",
                "-E",
                "UTF8",
            ]
        ),
        check=True,
        capture_output=True,
    )
    port = free_port()
    proc = subprocess.Popen(
        _as_postgres_user(
            [
                str(bindir / "postgres"),
                "-D", str(data),
                "-p", str(port),
                "-k", str(sockets),
                "-c", "listen_addresses=127.0.0.1",
                "-c", "fsync=off",
                "-c", "synchronous_commit=off",
                "-c", "full_page_writes=off",
                "-c", "max_connections=200",
            ]
        ),
        stdout=subprocess.DEVNULL,
        stderr=(root / "server.log").open("wb"),
    )  # fmt: skip
    server = PgServer(port, proc, root)
    deadline = time.monotonic() + 30
    while True:
        try:
            server.admin("SELECT 1")
            break
        except Exception:
            if time.monotonic() > deadline or proc.poll() is not None:
                pytest.fail(f"PostgreSQL did not start: {(root / 'server.log').read_text()}")
            time.sleep(0.2)
    # Migrate once into a template; each test gets a fresh copy of it.
    server.admin("CREATE DATABASE ubp2_template")
    db.upgrade(server.url("ubp2_template"))
    yield server
    proc.terminate()
    proc.wait(timeout=30)
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("template") / "ubp2.sqlite3"
    db.upgrade(f"sqlite:///{path}")
    return path


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path, sqlite_template) -> str:
    """A freshly migrated, empty database of each kind."""
    if request.param == "sqlite":
        target = tmp_path / "data" / "ubp2.sqlite3"
        target.parent.mkdir(parents=True)
        shutil.copy(sqlite_template, target)
        yield f"sqlite:///{target}"
        return
    server = request.getfixturevalue("pg_server")
    name = f"t_{uuid.uuid4().hex[:12]}"
    server.admin(f"CREATE DATABASE {name} TEMPLATE ubp2_template")
    yield server.url(name)
    with contextlib.suppress(Exception):
        server.admin(f"DROP DATABASE {name} WITH (FORCE)")


# --- the app in process ---------------------------------------------------------------------


@dataclass
class Api:
    """The app in process with one client per role (and their account ids)."""

    client: TestClient
    settings: ServiceSettings
    tokens: dict[str, str]
    ids: dict[str, int]

    def as_(self, role_or_token: str) -> dict:
        token = self.tokens.get(role_or_token, role_or_token)
        return {"Authorization": f"Bearer {token}"}

    def get(self, url, role, **kw):
        return self.client.get(url, headers=self.as_(role), **kw)

    def post(self, url, role, **kw):
        return self.client.post(url, headers=self.as_(role), **kw)

    def agent_client(self) -> httpx.Client:
        """A client carrying the agent's token, for tests.service_helpers.seed_experiment."""
        self.client.headers["Authorization"] = f"Bearer {self.tokens['agent']}"
        return self.client

    @property
    def engine(self):
        return self.client.app.state.engine

    def add_account(self, name: str, role: str) -> str:
        with db.write(self.engine) as conn:
            token = create_account(conn, name, role)
        self.tokens[name] = token
        return token


def make_api(tmp_path: Path, database_url: str, **settings) -> Api:
    config = ServiceSettings(
        data_dir=tmp_path / "data", database_url=database_url, migrate_on_start=False, **settings
    )
    client = TestClient(create_app(config))
    client.__enter__()
    tokens, ids = {}, {}
    with db.write(client.app.state.engine) as conn:
        for role in ROLES:
            tokens[role] = create_account(conn, f"{role}-1", role)
    with db.read(client.app.state.engine) as conn:
        from sqlalchemy import text

        for role in ROLES:
            ids[role] = conn.execute(
                text("SELECT id FROM annotators WHERE name = :n"), {"n": f"{role}-1"}
            ).scalar_one()
    return Api(client, config, tokens, ids)


@pytest.fixture
def api(tmp_path, database_url):
    api = make_api(tmp_path, database_url)
    yield api
    api.client.__exit__(None, None, None)


@pytest.fixture
def make(tmp_path, database_url):
    """`make(**settings)`: an Api with non-default settings (short leases, undo windows...)."""
    made = []

    def factory(**settings) -> Api:
        api = make_api(tmp_path, database_url, **settings)
        made.append(api)
        return api

    yield factory
    for api in made:
        api.client.__exit__(None, None, None)
