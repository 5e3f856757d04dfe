"""The route table: every operation with the roles it admits (for docs/api.md and tests)."""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import FastAPI
from fastapi.routing import APIRoute


@dataclass(frozen=True)
class Operation:
    method: str
    path: str
    roles: tuple[str, ...] | None  # None: no role check (public, or signed URL)
    summary: str
    route: APIRoute


def _walk(routes):
    for route in routes:
        if isinstance(route, APIRoute):
            yield route
        elif hasattr(route, "original_router"):  # FastAPI's included routers
            yield from _walk(route.original_router.routes)


def roles_of(route: APIRoute) -> tuple[str, ...] | None:
    found: set[str] | None = None
    stack = list(route.dependant.dependencies)
    while stack:
        dep = stack.pop()
        if getattr(dep.call, "roles", None) is not None:
            found = (found or set()) | set(dep.call.roles)
        stack.extend(dep.dependencies)
    return tuple(sorted(found)) if found is not None else None


def operations(app: FastAPI) -> list[Operation]:
    out = []
    for route in _walk(app.routes):
        for method in sorted(route.methods):
            summary = route.summary or (route.description or "").strip().split("\n")[0]
            out.append(Operation(method, route.path, roles_of(route), summary, route))
    return out
