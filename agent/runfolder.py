"""What makes a run folder resumable, for the trainer and for code that must not import torch
(the grid, `bench status`, the CLI before it builds a trainer).

A trainer writes a checkpoint into `checkpoint.tmp/`, `trainer.json` last, then moves the old
`checkpoint/` aside to `checkpoint.old/` and renames the new one into place. So a
`trainer.json` marks a complete checkpoint, and a save cut off between those two renames (a
kill or a power cut there) leaves the new checkpoint whole in `checkpoint.tmp/`, which is
resumed from rather than lost. A `checkpoint/` without `trainer.json` is the remains of
something else interrupted (a hand edit) and is not resumed from.
"""

from __future__ import annotations

from pathlib import Path

CHECKPOINT = "checkpoint"
STAGED = "checkpoint.tmp"
"""Where the trainer writes a checkpoint before renaming it to `CHECKPOINT`."""
ASIDE = "checkpoint.old"
"""Where the trainer moves the checkpoint it replaces, for the moment between the renames."""
BRANCHING = "checkpoint.branch"
"""Where a branch copies its source checkpoint before renaming it to `CHECKPOINT`."""
MARKER = "trainer.json"
"""Written last: a checkpoint folder holding it is complete."""
CHECKPOINT_FILES = ("agent.pt", "buffer.npz", MARKER)


def checkpoint_folder(run_folder: Path) -> Path | None:
    """The complete checkpoint a resume of `run_folder` continues from: `checkpoint/`, or the
    one a save cut off before renaming it left in `checkpoint.tmp/`; None when there is none."""
    for name in (CHECKPOINT, STAGED):
        if (folder := Path(run_folder) / name).joinpath(MARKER).exists():
            return folder
    return None


def has_checkpoint(run_folder: Path) -> bool:
    """Whether a resume of `run_folder` continues from a checkpoint (else it starts at 0)."""
    return checkpoint_folder(run_folder) is not None
