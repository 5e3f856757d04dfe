"""Render one clip pair of a task: a scripted expert against random actions, from snapshots."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from agent.envs import make_env
from agent.envs.experts import expert_policy, random_policy
from agent.envs.rollout import EpisodeRecord, run_episode
from agent.render import ClipInfo, RenderConfig, encode_clip, make_renderer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SampleClip:
    clip: ClipInfo
    policy: str
    env_step_range: tuple[int, int]
    true_return: float
    success: bool


def render_sample_pair(
    task: str,
    seed: int,
    out_dir: Path,
    config: RenderConfig,
    segment_start: int = 20,
    segment_length: int = 50,
) -> tuple[SampleClip, SampleClip]:
    """Roll out an expert and a random policy, then re-render one segment of each from snapshots.

    Segment bounds are in agent steps (action repeat 1, so also environment steps).
    """
    renderer = make_renderer(task, config)
    env = make_env(task, seed=seed)
    try:
        stop = segment_start + segment_length
        policies = {
            "expert": expert_policy(env.spec.task),
            "random": random_policy(env.spec.action_dim, seed),
        }
        clips = []
        for name, policy in policies.items():
            episode: EpisodeRecord = run_episode(env, policy, max_agent_steps=stop)
            # Frame t shows the state after action t of the segment.
            snapshots = episode.snapshots[segment_start + 1 : stop + 1]
            frames = renderer.render(episode.context, snapshots)
            path = Path(out_dir) / f"{env.spec.task}-seed{seed}-{name}{config.suffix}"
            clips.append(
                SampleClip(
                    clip=encode_clip(frames, path, config),
                    policy=name,
                    env_step_range=(segment_start, stop),
                    true_return=float(episode.oracle_rewards[segment_start:stop].sum()),
                    success=bool(episode.successes[segment_start:stop].any()),
                )
            )
            log.info("rendered %s", path)
        return clips[0], clips[1]
    finally:
        env.close()
        renderer.close()
