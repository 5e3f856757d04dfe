"""Clip files: content-addressed under the data directory, written atomically.

`clips/<first two hex digits>/<sha256>.<mp4|webm>`. A file is moved into place only after its
size, type and SHA-256 are checked, so a clip row always points at a complete file.
"""

from __future__ import annotations

import hashlib
import os
import secrets
from pathlib import Path

CONTENT_TYPES = {"h264": ("video/mp4", "mp4"), "vp9": ("video/webm", "webm")}
_CHUNK = 1 << 16


class ClipRejectedError(ValueError):
    """The upload is not the clip it claims to be (HTTP 400/413/415)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def sniff_container(head: bytes) -> str | None:
    """'mp4' for an ISO-BMFF file (an `ftyp` box first), 'webm' for Matroska/WebM (EBML
    magic), else None."""
    if len(head) >= 12 and head[4:8] == b"ftyp":
        return "mp4"
    if head[:4] == b"\x1a\x45\xdf\xa3":
        return "webm"
    return None


def relative_path(sha256: str, codec: str) -> str:
    return f"{sha256[:2]}/{sha256}.{CONTENT_TYPES[codec][1]}"


def store(src, clip_dir: Path, *, sha256: str, codec: str, max_bytes: int) -> tuple[str, int]:
    """Copy the readable binary file `src` into the store after checking it. Returns the
    relative path and the size. An identical file already stored is kept as it is."""
    content_type, ext = CONTENT_TYPES[codec]
    rel = relative_path(sha256, codec)
    final = clip_dir / rel
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{sha256}.{secrets.token_hex(4)}.part")
    digest = hashlib.sha256()
    size = 0
    head = b""
    try:
        with tmp.open("wb") as out:
            while chunk := src.read(_CHUNK):
                size += len(chunk)
                if size > max_bytes:
                    raise ClipRejectedError(
                        413, f"The clip is larger than the limit of {max_bytes} bytes."
                    )
                if len(head) < 16:
                    head += chunk[:16]
                digest.update(chunk)
                out.write(chunk)
            out.flush()
            os.fsync(out.fileno())
        if size == 0:
            raise ClipRejectedError(400, "The clip file is empty.")
        if sniff_container(head) != ext:
            raise ClipRejectedError(
                415, f"The file is not a {content_type} file (codec {codec!r} was declared)."
            )
        if digest.hexdigest() != sha256:
            raise ClipRejectedError(
                400,
                "The file's SHA-256 does not match the one declared; it was damaged in transit.",
            )
        tmp.replace(final)
    finally:
        tmp.unlink(missing_ok=True)
    return rel, size


def resolve(clip_dir: Path, rel: str) -> Path:
    """The absolute path of a stored clip; refuses anything that leaves the clip directory."""
    root = clip_dir.resolve()
    path = (root / rel).resolve()
    if root not in path.parents:
        raise ValueError(f"clip path {rel!r} leaves the clip directory")
    return path
