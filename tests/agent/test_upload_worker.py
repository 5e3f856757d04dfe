"""The render-and-upload worker of `agent.service`, in-process: real toy-reach rendering and
real H.264 encoding; the service client is a recorder (the HTTP path itself is covered by
tests/test_live_loop.py)."""

import queue
from dataclasses import asdict

import numpy as np

from agent import service
from agent.envs import make_env
from agent.envs.experts import random_policy
from agent.render import RenderConfig
from agent.service import PairJob, SegmentJob


class RecordingClient:
    def __init__(self, server, token):
        self.calls = []
        RecordingClient.last = self

    def call(self, method, path, **kwargs):
        self.calls.append((method, path.rsplit("/", 1)[-1]))
        return {"id": len(self.calls)}

    def close(self):
        pass


def _segments(count: int, length: int = 12) -> list[SegmentJob]:
    env = make_env("toy-reach", seed=3)
    policy = random_policy(2, seed=4)
    obs, snapshots = env.reset(), [env.snapshot()]
    for _ in range(count * length - 1):
        obs = env.step(policy(obs)).obs
        snapshots.append(env.snapshot())
    snapshots = np.stack(snapshots)
    return [
        SegmentJob(
            snapshots=snapshots[i * length : (i + 1) * length],
            context=env.context,
            env_step_start=i * length,
            env_step_end=(i + 1) * length,
            rewards=np.zeros(length),
            success=False,
        )
        for i in range(count)
    ]


def test_a_pair_whose_clips_show_the_same_frames_is_never_uploaded(monkeypatch):
    monkeypatch.setattr(service, "ServiceClient", RecordingClient)
    first, second = _segments(2)
    jobs, results = queue.Queue(), queue.Queue()
    for key, a, b in (("q0", first, first), ("q1", first, second)):
        jobs.put(PairJob(key, 0.0, 0.0, 1, a, b, created=0.0))
    jobs.put(None)
    render = asdict(RenderConfig(width=64, height=64))
    service._render_worker("http://unused", "t", 1, "toy-reach", 0, render, jobs, results)
    outcome = {key: error for key, error, _ in (results.get_nowait() for _ in range(2))}
    assert outcome["q0"].startswith("IdenticalClipsError"), outcome
    assert outcome["q1"] is None, outcome
    # nothing of q0 reached the service: q1's two clips and its pair only
    assert RecordingClient.last.calls == [("POST", "clips"), ("POST", "clips"), ("POST", "pairs")]
