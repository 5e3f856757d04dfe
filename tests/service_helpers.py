"""Helpers for tests that need a real labeling service: a uvicorn process on 127.0.0.1 with
its own data directory, accounts, real H.264 clips and pairs."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


FIGURE = "frontend figure"
"""The user_properties key of a figure a test measured (tests/frontend's `report_figure`),
printed in pytest's closing summary by tests/conftest.py."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_mp4(frames: int = 40, size: int = 64, fps: int = 20, hue: int = 0) -> bytes:
    """A real H.264 MP4 whose frame i shows a bar at a position given by i (so a test can read
    the frame number off a decoded or displayed frame), in a colour set by `hue`."""
    import av

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "clip.mp4"
        _encode(av, path, frames, size, fps, hue)
        return path.read_bytes()


def _encode(av, path: Path, frames: int, size: int, fps: int, hue: int) -> None:
    with av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"}) as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width = stream.height = size
        stream.pix_fmt = "yuv420p"
        stream.options = {"preset": "ultrafast", "crf": "18", "g": "1"}
        for i in range(frames):
            img = np.zeros((size, size, 3), np.uint8)
            img[:, :] = ((hue * 70) % 256, (hue * 130 + 60) % 256, 90)
            x = int(i * (size - 4) / max(1, frames - 1))
            img[:, x : x + 4] = 255
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def run_backend(*args: str, env: dict | None = None) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "backend", *args],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=60,
    )
    if done.returncode:
        raise RuntimeError(f"python -m backend {' '.join(args)}: {done.stderr.strip()}")
    return done.stdout.strip()


@dataclass
class Service:
    """`python -m backend serve` as a child process."""

    data_dir: Path
    database_url: str | None = None
    port: int = field(default_factory=free_port)
    env: dict = field(default_factory=dict)
    proc: subprocess.Popen | None = None
    log: Path | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _env(self) -> dict:
        env = {"UBP2_DATA_DIR": str(self.data_dir), **self.env}
        if self.database_url:
            env["UBP2_DATABASE_URL"] = self.database_url
        return env

    def token(self, name: str, role: str) -> str:
        return run_backend("token", "create", "--name", name, "--role", role, env=self._env())

    def start(self, timeout: float = 30.0) -> Service:
        self.log = self.data_dir / f"service-{self.port}.log"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "backend", "serve", "--port", str(self.port)],
            cwd=ROOT,
            env={**os.environ, **self._env()},
            stdout=self.log.open("ab"),
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited: {self.log.read_text()[-2000:]}")
            try:
                if httpx.get(self.url + "/api/health", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("service did not come up")

    def stop(self, *, kill: bool = False) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
        self.proc.wait(timeout=20)


def clip_meta(data: bytes, **meta) -> dict:
    """The `meta` form field of a clip upload for the clips `make_mp4` makes by default."""
    fields = dict(
        sha256=hashlib.sha256(data).hexdigest(),
        duration_s=2.0,
        frame_count=40,
        fps=20,
        width=64,
        height=64,
        codec="h264",
        task="door-close-v3",
        seed=0,
        env_step_start=0,
        env_step_end=80,
        camera="corner",
    )
    fields.update(meta)
    return fields


def upload_clip(client: httpx.Client, experiment_id: int, data: bytes, **meta) -> dict:
    r = client.post(
        f"/api/agent/experiments/{experiment_id}/clips",
        data={"meta": json.dumps(clip_meta(data, **meta))},
        files={"file": ("clip.mp4", data, "video/mp4")},
    )
    r.raise_for_status()
    return r.json()


def seed_experiment(
    client: httpx.Client,
    *,
    name: str = "exp",
    pairs: int = 4,
    budget: int = 100,
    redundancy: int = 1,
    description: str = "Better: the robot closes the door.",
    frames: int = 40,
    size: int = 64,
) -> tuple[dict, list[dict]]:
    """An experiment with `pairs` pairs of distinct real clips (true returns: clip index).
    `client` carries an agent token."""
    r = client.post(
        "/api/agent/experiments",
        json=dict(
            name=name,
            task="door-close-v3",
            method="ubp2",
            budget=budget,
            redundancy=redundancy,
            description=description,
        ),
    )
    r.raise_for_status()
    exp = r.json()
    clips = [
        upload_clip(
            client,
            exp["id"],
            make_mp4(frames=frames, size=size, hue=i),
            frame_count=frames,
            width=size,
            height=size,
            duration_s=frames / 20,
            env_step_start=100 * i,
            env_step_end=100 * i + 2 * frames,
            true_return=float(i),
        )
        for i in range(2 * pairs)
    ]
    r = client.post(
        f"/api/agent/experiments/{exp['id']}/pairs",
        json={
            "pairs": [
                dict(
                    key=f"p{i}",
                    clip_a=clips[2 * i]["id"],
                    clip_b=clips[2 * i + 1]["id"],
                    score=float(pairs - i),
                )
                for i in range(pairs)
            ]
        },
    )
    r.raise_for_status()
    return exp, r.json()["pairs"]
