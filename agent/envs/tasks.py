"""The tasks of the UBP2 paper and the camera that shows each one best."""

from __future__ import annotations

from agent.errors import unknown_choice

PAPER_TASKS: tuple[str, ...] = (
    "door-close-v3",
    "window-close-v3",
    "handle-press-v3",
    "coffee-button-v3",
    "faucet-open-v3",
    "door-open-v3",
    "door-unlock-v3",
    "sweep-into-v3",
    "drawer-open-v3",
    "hammer-v3",
)

TOY_TASK = "toy-reach"
"""Pure-NumPy point-mass task with the same interface, for fast unit tests."""

ALL_TASKS: tuple[str, ...] = (*PAPER_TASKS, TOY_TASK)

# Chosen by looking at rendered frames of a scripted expert solving each task
# (docs/cameras.md has the pictures' description and the reasons).
DEFAULT_CAMERA: dict[str, str] = {
    "door-close-v3": "corner",
    "window-close-v3": "corner",
    "handle-press-v3": "corner",
    "coffee-button-v3": "corner",
    "faucet-open-v3": "faucet-closeup",
    "door-open-v3": "corner",
    "door-unlock-v3": "corner",
    "sweep-into-v3": "sweep-closeup",
    "drawer-open-v3": "corner",
    "hammer-v3": "corner4",
    TOY_TASK: "top",
}


def canonical_task(name: str) -> str:
    """Accept 'door-close' or 'door-close-v3'; return the canonical name or raise ConfigError."""
    candidate = name if name.endswith("-v3") or name == TOY_TASK else f"{name}-v3"
    if candidate not in ALL_TASKS:
        raise unknown_choice("task", name, ALL_TASKS)
    return candidate
