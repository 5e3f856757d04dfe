"""Tokens, roles and signed clip URLs.

Every route states the roles it admits with `requires(...)`; `tests/backend/test_roles.py` walks
the app's route list and fails for a route that states none (unless it is listed as public).

Clips are fetched by `<video>` elements, which cannot send an Authorization header, so clip
URLs carry a short-lived HMAC signature instead: `/clips/{id}?expires=T&sig=S`, handed out
only to authenticated callers inside the pair they lease.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
import time
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import select

from backend import db
from backend.models import Annotator

TOKEN_PREFIX = "ubp2_"
_CACHE_SECONDS = 5.0


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass(frozen=True)
class Principal:
    id: int
    name: str
    role: str


class TokenCache:
    """Token hash -> account, kept a few seconds so a request costs no lookup; a deactivated
    account is refused within `_CACHE_SECONDS`."""

    def __init__(self) -> None:
        self._entries: dict[str, tuple[float, Principal | None]] = {}

    def lookup(self, engine, token_hash: str) -> Principal | None:
        now = time.monotonic()
        hit = self._entries.get(token_hash)
        if hit is not None and hit[0] > now:
            return hit[1]
        with db.read(engine) as conn:
            row = conn.execute(
                select(Annotator.id, Annotator.name, Annotator.role, Annotator.active).where(
                    Annotator.token_hash == token_hash
                )
            ).first()
        principal = Principal(row.id, row.name, row.role) if row and row.active else None
        if len(self._entries) > 10_000:
            self._entries.clear()
        self._entries[token_hash] = (now + _CACHE_SECONDS, principal)
        return principal

    def clear(self) -> None:
        self._entries.clear()


_bearer = HTTPBearer(auto_error=False, description="a token from `ubp2 token create`")


def _authenticate(request: Request, credentials: HTTPAuthorizationCredentials | None):
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "Sign in: send your token as 'Authorization: Bearer <token>'.",
            headers={"WWW-Authenticate": "Bearer"},
        )
    state = request.app.state
    principal = state.tokens.lookup(state.engine, hash_token(credentials.credentials))
    if principal is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "This token is not valid (unknown, mistyped or deactivated).",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return principal


def requires(*roles: str):
    """A dependency admitting only accounts with one of `roles`; returns the `Principal`.
    (One dependency level, not a chain: each level costs FastAPI time on every request.)"""

    async def check(
        request: Request,
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    ) -> Principal:
        principal = _authenticate(request, credentials)
        if principal.role not in roles:
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"This needs the role {' or '.join(roles)}; "
                f"your account's role is {principal.role}.",
            )
        return principal

    check.roles = roles  # read by the route-table test
    return check


def sign_clip(key: bytes, clip_id: int, expires: int) -> str:
    mac = hmac.new(key, f"clip:{clip_id}:{expires}".encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(mac[:18]).decode()


def clip_url(key: bytes, clip_id: int, ttl_seconds: float) -> str:
    expires = int(time.time() + ttl_seconds)
    return f"/clips/{clip_id}?expires={expires}&sig={sign_clip(key, clip_id, expires)}"


def check_clip_signature(key: bytes, clip_id: int, expires: int, sig: str) -> None:
    if not hmac.compare_digest(sign_clip(key, clip_id, expires).encode(), sig.encode()):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "This clip link is not valid.")
    if expires < time.time():
        raise HTTPException(
            status.HTTP_403_FORBIDDEN, "This clip link has expired; fetch the pair again."
        )
