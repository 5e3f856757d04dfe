"""Creating accounts: the CLI, the researcher API and the tests all go through here."""

from __future__ import annotations

import time

from sqlalchemy import Connection, insert, select, update

from backend.models import ROLES, Annotator
from backend.security import hash_token, new_token


class AccountError(ValueError):
    pass


def create_account(conn: Connection, name: str, role: str, *, rotate: bool = False) -> str:
    """Create an account (or, with `rotate`, give an existing one a new token and role).
    Returns the token, which is stored only as its hash."""
    if role not in ROLES:
        raise AccountError(f"unknown role {role!r}; choose one of {', '.join(ROLES)}")
    token = new_token()
    row = conn.execute(select(Annotator.id).where(Annotator.name == name)).first()
    if row is None:
        conn.execute(
            insert(Annotator).values(
                name=name,
                role=role,
                token_hash=hash_token(token),
                active=True,
                created_at=time.time(),
            )
        )
    elif rotate:
        conn.execute(
            update(Annotator)
            .where(Annotator.id == row.id)
            .values(token_hash=hash_token(token), role=role, active=True)
        )
    else:
        raise AccountError(f"an account named {name!r} exists; rotate its token instead")
    return token
