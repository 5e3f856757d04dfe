"""What makes a run folder resumable, for the trainer and for code that must not import torch
(the grid, `bench status`, the CLI before it builds a trainer).

A trainer writes its checkpoint into `checkpoint.tmp/` and renames it to `checkpoint/` whole,
with `trainer.json` written last, so a `checkpoint/trainer.json` marks a complete checkpoint;
a `checkpoint/` without it is the remains of something interrupted (a branch's copy, a hand
edit) and is not resumed from.
"""

from __future__ import annotations

from pathlib import Path

CHECKPOINT = "checkpoint"
CHECKPOINT_FILES = ("agent.pt", "buffer.npz", "trainer.json")
MARKER = "trainer.json"


def has_checkpoint(run_folder: Path) -> bool:
    """Whether `run_folder` holds a complete checkpoint that a resume continues from."""
    return (Path(run_folder) / CHECKPOINT / MARKER).exists()
