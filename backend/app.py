"""The FastAPI application: `create_app(settings)`.

Endpoints are `async def` and talk to the database synchronously: each request's work is a
few short statements, and FastAPI's thread pool (for plain `def` endpoints) costs more in
hand-offs and lock waits than the statements themselves (docs/benchmarks.md).
"""

from __future__ import annotations

import contextlib
import gc
import logging
from pathlib import Path

from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import IntegrityError
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend import db
from backend.errors import describe
from backend.security import TokenCache
from backend.settings import ServiceSettings

log = logging.getLogger("ubp2.service")
GC_THRESHOLDS = (50_000, 50, 100)
FRONTEND_DIR = Path(__file__).resolve().parent.parent / "frontend"


class SchemaOutOfDateError(RuntimeError):
    pass


class BodyLimit:
    """Refuse request bodies over a size limit with 413, before and while they stream in.
    Clip uploads get their own, larger limit."""

    def __init__(self, app, *, limit: int, upload_limit: int) -> None:
        self.app = app
        self.limit = limit
        self.upload_limit = upload_limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.upload_limit if scope["path"].endswith("/clips") else self.limit
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    too_big = int(value) > limit
                except ValueError:
                    too_big = False
                if too_big:
                    return await _too_large(send, limit)
        received = 0
        started = False

        async def limited_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise _TooLargeError()
            return message

        async def tracking_send(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _TooLargeError:
            if not started:
                await _too_large(send, limit)


class _TooLargeError(Exception):
    pass


async def _too_large(send, limit: int) -> None:
    body = f'{{"detail":"The request body is larger than the limit of {limit} bytes."}}'.encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [(b"content-type", b"application/json"), (b"connection", b"close")],
        }
    )
    await send({"type": "http.response.body", "body": body})


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    settings = settings or ServiceSettings()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        settings.clip_dir.mkdir(parents=True, exist_ok=True)
        if settings.migrate_on_start:
            db.upgrade(settings.url)
        engine = db.make_engine(settings.url)
        current, head = db.current_revision(engine), db.head_revision(settings.url)
        if current != head:
            engine.dispose()
            raise SchemaOutOfDateError(
                f"the database schema is at {current}, this service needs {head}: "
                "run `ubp2 db upgrade`"
            )
        app.state.engine = engine
        app.state.tokens = TokenCache()
        app.state.signing_key = settings.signing_key()
        checkpointer = db.Checkpointer(engine).start()
        # The cyclic collector's full scans paused the event loop for 50-100 ms now and then
        # (the p99 of every database route; docs/benchmarks.md). Startup objects live for the
        # whole process, so they leave the scans; and collections run less often.
        gc.collect()
        gc.freeze()
        gc.set_threshold(*GC_THRESHOLDS)
        log.info("serving with database %s", engine.url.render_as_string(hide_password=True))
        yield
        checkpointer.stop()
        engine.dispose()

    app = FastAPI(
        title="UBP2 labeling service",
        version="1",
        summary="Pairs of robot clips for people to compare, and their answers for the agent.",
        lifespan=lifespan,
    )
    app.state.settings = settings

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError):
        return JSONResponse(
            {"detail": describe(exc.errors()), "errors": _plain(exc.errors())},
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        )

    @app.exception_handler(IntegrityError)
    async def _integrity(_request: Request, exc: IntegrityError):
        log.warning("integrity error: %s", exc.orig)
        return JSONResponse(
            {"detail": "This conflicts with data already stored (a duplicate or a bad reference)."},
            status_code=status.HTTP_409_CONFLICT,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(_request: Request, exc: StarletteHTTPException):
        detail = exc.detail
        if exc.status_code == 404 and detail == "Not Found":
            detail = "There is nothing at this address."
        elif exc.status_code == 405:
            detail = "This address does not accept that method."
        return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=exc.headers)

    from backend.routes import agent, annotator, clips, pages, public, researcher

    for router in (
        public.router,
        agent.router,
        annotator.router,
        annotator.teacher_router,
        researcher.router,
        clips.router,
        pages.router,
    ):
        app.include_router(router)
    if (FRONTEND_DIR / "static").is_dir():
        app.mount("/static", StaticFiles(directory=FRONTEND_DIR / "static"), name="static")
    app.add_middleware(
        BodyLimit, limit=settings.max_body_bytes, upload_limit=settings.max_clip_bytes + 65536
    )
    return app


def _plain(errors) -> list[dict]:
    """Validation errors without the raw input or exception objects (JSON-safe, no echo)."""
    return [
        {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
        for e in errors
    ]
