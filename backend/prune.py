"""Removing clips that no pair uses: `ubp2 clips prune`.

The agent uploads a pair's two clips and then creates the pair; when that last call fails (or
the agent stops in between) the clips stay stored without a pair, and people are shown pairs
only, so nobody ever sees them. A crash during an upload can also leave a partial file, or a
checked file whose row was never written. This module finds all three and removes them.

Only what is older than a cut-off is touched, so an upload whose pair is about to be created
is left alone; a clip that a pair or a label names is never removed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import and_, delete, not_, select, union
from sqlalchemy.engine import Engine

from backend import db
from backend.clips import CONTENT_TYPES
from backend.models import Clip, ClipOracle, Label, Pair

_SUFFIXES = {f".{ext}" for _, ext in CONTENT_TYPES.values()} | {".part"}


@dataclass
class PruneReport:
    clips: list[int] = field(default_factory=list)  # ids of the clip rows removed
    files: list[str] = field(default_factory=list)  # paths (relative to the clip dir) removed
    bytes: int = 0


def prune_clips(engine: Engine, clip_dir: Path, *, older_than_s: float, dry_run: bool = False):
    """Remove clip rows that no pair or label names and that were uploaded more than
    `older_than_s` ago, then every file in `clip_dir` that no clip row names and that was last
    written more than `older_than_s` ago. With `dry_run`, report the same and change nothing."""
    cutoff = time.time() - older_than_s
    report = PruneReport()
    used = union(
        select(Pair.clip_a_id),
        select(Pair.clip_b_id),
        select(Label.left_clip_id),
        select(Label.right_clip_id),
    )
    orphan = and_(Clip.created_at < cutoff, Clip.id.not_in(used))
    with db.write(engine) as conn:
        report.clips = list(conn.execute(select(Clip.id).where(orphan)).scalars())
        # One file can back clip rows of several experiments: it stays while any row names it.
        kept = set(conn.execute(select(Clip.path).where(not_(orphan))).scalars())
        if report.clips and not dry_run:
            orphan_ids = select(Clip.id).where(orphan).scalar_subquery()
            conn.execute(delete(ClipOracle).where(ClipOracle.clip_id.in_(orphan_ids)))
            conn.execute(delete(Clip).where(orphan))
    if not clip_dir.is_dir():
        return report
    # Only what the store writes (`ab/<sha256>.mp4`, `ab/.<sha256>.<random>.part`).
    stored = (p for p in clip_dir.glob("*/*") if p.suffix in _SUFFIXES and p.is_file())
    for path in sorted(stored):
        rel = path.relative_to(clip_dir).as_posix()
        if rel in kept:
            continue
        stat = path.stat()
        # A fresh file may belong to an upload whose row is being written right now.
        if stat.st_mtime >= cutoff:
            continue
        report.files.append(rel)
        report.bytes += stat.st_size
        if not dry_run:
            path.unlink(missing_ok=True)
    return report
