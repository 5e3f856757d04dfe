"""Contact sheet of every paper task through its default camera: docs/img/cameras.jpg.

    .venv/bin/python scripts/camera_sheet.py

Each row is one task solved by Meta-World's scripted expert, frames at agent steps 0, 30, 60,
100 and 150, rendered from snapshots with the default RenderConfig.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from PIL import Image, ImageDraw

from agent.envs import PAPER_TASKS, make_env
from agent.envs.experts import expert_policy
from agent.envs.rollout import run_episode
from agent.render import RenderConfig, make_renderer

STEPS = [0, 30, 60, 100, 150]
OUT = Path(__file__).resolve().parents[1] / "docs" / "img" / "cameras.jpg"


def main() -> None:
    config = RenderConfig(width=160, height=160)
    rows = []
    for task in PAPER_TASKS:
        env = make_env(task, seed=1)
        record = run_episode(env, expert_policy(task), max_agent_steps=max(STEPS))
        env.close()
        renderer = make_renderer(task, config)
        frames = renderer.render(record.context, record.snapshots[STEPS])
        renderer.close()
        row = Image.fromarray(np.concatenate(list(frames), axis=1))
        ImageDraw.Draw(row).text((4, 4), f"{task} / {config.camera_for(task)}", fill=(255, 255, 0))
        rows.append(np.asarray(row))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(OUT, quality=85)
    print(OUT)


if __name__ == "__main__":
    main()
