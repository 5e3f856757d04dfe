"""Validation errors as one sentence a person can read."""

from __future__ import annotations


def describe(errors) -> str:
    parts = []
    for err in errors:
        if err.get("type") == "json_invalid":
            parts.append("the body is not valid JSON")
            continue
        where = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
        message = err.get("msg", "invalid").removeprefix("Value error, ")  # our own checks
        parts.append(f"{where}: {message}")
    return "; ".join(parts)
