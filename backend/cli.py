"""`ubp2 serve`, `ubp2 db upgrade|current`, `ubp2 token create|list|deactivate`,
`ubp2 clips prune`.

Added to the `ubp2` command by `agent/cli.py`; this module imports nothing from `agent`.
Flags override `UBP2_*` environment variables, which override the defaults.
"""

from __future__ import annotations

import argparse

from pydantic import ValidationError

# No per-request access log (errors are still logged), no proxy-header rewriting: the service
# listens on loopback by default; put a reverse proxy in front for anything else.
UVICORN_OPTIONS = dict(log_level="warning", access_log=False, proxy_headers=False)


class ServiceCommandError(Exception):
    """A bad setting or state: printed as one line, exit status 2."""


def _settings(args: argparse.Namespace):
    from backend.settings import ServiceSettings

    overrides = {
        name: getattr(args, name)
        for name in ("host", "port", "data_dir", "database_url", "lease_seconds")
        if getattr(args, name, None) is not None
    }
    try:
        return ServiceSettings(**overrides)
    except ValidationError as exc:
        from backend.errors import describe

        raise ServiceCommandError(f"invalid setting: {describe(exc.errors())}") from None


def add_service_options(parser: argparse.ArgumentParser, *, serve: bool = False) -> None:
    from pathlib import Path

    parser.add_argument("--data-dir", type=Path, help="clips, SQLite file, key (UBP2_DATA_DIR)")
    parser.add_argument("--database-url", help="SQLAlchemy URL (UBP2_DATABASE_URL)")
    if serve:
        parser.add_argument("--host", help="address to listen on (UBP2_HOST, 127.0.0.1)")
        parser.add_argument("--port", type=int, help="port (UBP2_PORT, 8000)")
        parser.add_argument("--lease-seconds", type=float, help="UBP2_LEASE_SECONDS (120)")
        parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    settings = _settings(args)
    _check_schema(settings)
    print(
        f"labeling service on http://{settings.host}:{settings.port}  (data: {settings.data_dir})"
    )
    if args.workers > 1:
        # Workers import the app themselves and read the same UBP2_* settings.
        import os

        for key, value in settings.model_dump(exclude_none=True).items():
            if key != "secret_key":
                os.environ[f"UBP2_{key.upper()}"] = str(value)
        settings.signing_key()  # one key file before the workers start
        uvicorn.run(
            "backend.app:create_app",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=args.workers,
            **UVICORN_OPTIONS,
        )
        return 0
    from backend.app import create_app

    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, **UVICORN_OPTIONS)
    return 0


def _check_schema(settings) -> None:
    from sqlalchemy.exc import SQLAlchemyError

    from backend import db

    try:
        db.upgrade(settings.url)
    except SQLAlchemyError as exc:
        raise ServiceCommandError(
            f"cannot reach the database: {exc.__class__.__name__}: "
            f"{exc.orig if hasattr(exc, 'orig') else exc!s}"
        ) from None


def cmd_db(args: argparse.Namespace) -> int:
    from backend import db

    settings = _settings(args)
    if args.action == "upgrade":
        _check_schema(settings)
    engine = db.make_engine(settings.url)
    try:
        current, head = db.current_revision(engine), db.head_revision(settings.url)
        print(f"schema revision: {current} (latest: {head})")
    finally:
        engine.dispose()
    return 0


def cmd_token(args: argparse.Namespace) -> int:
    from sqlalchemy import select, update

    from backend import db
    from backend.accounts import AccountError, create_account
    from backend.models import Annotator

    settings = _settings(args)
    _check_schema(settings)
    engine = db.make_engine(settings.url)
    try:
        if args.action == "list":
            with db.read(engine) as conn:
                for row in conn.execute(select(Annotator).order_by(Annotator.id)).all():
                    state = "active" if row.active else "inactive"
                    print(f"{row.id:5d}  {row.name:24s} {row.role:11s} {state}")
            return 0
        if not args.name:
            raise ServiceCommandError("give the account's name with --name")
        with db.write(engine) as conn:
            row = conn.execute(select(Annotator).where(Annotator.name == args.name)).first()
            if args.action == "deactivate":
                if row is None:
                    raise ServiceCommandError(f"there is no account named {args.name!r}")
                conn.execute(update(Annotator).where(Annotator.id == row.id).values(active=False))
                print(f"deactivated {args.name}")
                return 0
            try:
                token = create_account(conn, args.name, args.role, rotate=args.rotate)
            except AccountError as exc:
                raise ServiceCommandError(str(exc)) from None
        print(token)
        return 0
    finally:
        engine.dispose()


def cmd_clips(args: argparse.Namespace) -> int:
    from backend import db
    from backend.prune import prune_clips

    if args.older_than < 0:
        raise ServiceCommandError("--older-than must be 0 hours or more")
    settings = _settings(args)
    _check_schema(settings)
    engine = db.make_engine(settings.url)
    try:
        report = prune_clips(
            engine, settings.clip_dir, older_than_s=args.older_than * 3600, dry_run=args.dry_run
        )
    finally:
        engine.dispose()
    verb = "would remove" if args.dry_run else "removed"
    print(
        f"{verb} {len(report.clips)} clips that no pair uses and {len(report.files)} files "
        f"({report.bytes / 1e6:.1f} MB), all older than {args.older_than:g} h"
    )
    return 0


def add_commands(sub) -> None:
    serve = sub.add_parser("serve", help="run the labeling service (uvicorn)")
    add_service_options(serve, serve=True)
    serve.set_defaults(run=cmd_serve)

    dbp = sub.add_parser("db", help="database schema: upgrade to the latest, or show the current")
    dbp.add_argument("action", choices=("upgrade", "current"))
    add_service_options(dbp)
    dbp.set_defaults(run=cmd_db)

    token = sub.add_parser("token", help="accounts: create (prints the token), list, deactivate")
    token.add_argument("action", choices=("create", "list", "deactivate"))
    token.add_argument("--name")
    token.add_argument("--role", default="annotator", help="agent, annotator, teacher, researcher")
    token.add_argument("--rotate", action="store_true", help="replace an existing account's token")
    add_service_options(token)
    token.set_defaults(run=cmd_token)

    clips = sub.add_parser("clips", help="stored clips: prune those that no pair uses")
    clips.add_argument("action", choices=("prune",))
    clips.add_argument(
        "--older-than",
        type=float,
        default=24.0,
        metavar="HOURS",
        help="only clips uploaded (and files written) this long ago (default 24)",
    )
    clips.add_argument("--dry-run", action="store_true", help="report, remove nothing")
    add_service_options(clips)
    clips.set_defaults(run=cmd_clips)
