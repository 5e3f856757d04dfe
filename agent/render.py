"""Re-render stored segments from simulator snapshots and encode browser-playable clips.

Rendering every training step costs more than simulating it, so the agent stores snapshots
(`PreferenceEnv.snapshot`) and renders only the segments it asks about. Keep one renderer per
process: several MuJoCo GL contexts in one process can corrupt each other's images.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from agent.envs.tasks import DEFAULT_CAMERA, TOY_TASK, canonical_task
from agent.envs.types import EpisodeContext
from agent.errors import ConfigError, unknown_choice

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FreeView:
    """A free (never rolled, so always upright) camera aimed at a point of the table."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float


FREE_VIEWS: dict[str, FreeView] = {
    # Closer, lower views for tasks whose object is small in every named camera.
    "faucet-closeup": FreeView(
        lookat=(0.0, 0.8, 0.12), distance=1.0, azimuth=200.0, elevation=-30.0
    ),
    "sweep-closeup": FreeView(
        lookat=(0.0, 0.72, 0.05), distance=1.0, azimuth=200.0, elevation=-45.0
    ),
}

METAWORLD_CAMERAS: tuple[str, ...] = (
    "corner",
    "corner2",
    "corner3",
    "corner4",
    "topview",
    "behindGripper",
    "gripperPOV",
    "free",
    *FREE_VIEWS,
)
"""Named Meta-World cameras; 'free' (MuJoCo's default view of the whole table); FREE_VIEWS."""

UPSIDE_DOWN_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})
"""Meta-World's corner cameras render rotated by 180 degrees; we turn their images upright."""

TOY_CAMERAS: tuple[str, ...] = ("top",)

VIDEO_CODECS: dict[str, tuple[str, str, str]] = {
    # name: (FFmpeg encoder, container format, file suffix)
    "h264": ("libx264", "mp4", ".mp4"),
    "vp9": ("libvpx-vp9", "webm", ".webm"),
}

MIN_SIZE, MAX_SIZE = 64, 1024


@dataclass(frozen=True)
class RenderConfig:
    """How clips look. Validated on construction; errors name the valid choices."""

    camera: str | None = None
    """Camera name; None picks the task's default (agent.envs.tasks.DEFAULT_CAMERA)."""
    width: int = 224
    """Frame width in pixels: even, 64 to 1024 (H.264 with yuv420p needs even sizes)."""
    height: int = 224
    """Frame height in pixels: even, 64 to 1024."""
    fps: int = 20
    """Playback rate of the clip: one frame per agent step."""
    quality: Literal["fast", "high"] = "fast"
    """'fast' turns off shadows, reflections and multisampling (about 8x faster on CPU)."""
    codec: str = "h264"
    """'h264' (MP4, yuv420p, faststart; plays everywhere) or 'vp9' (WebM)."""
    crf: int = 23
    """Constant rate factor: lower is better quality and bigger files (0 to 51)."""

    def __post_init__(self) -> None:
        for name, value in (("width", self.width), ("height", self.height)):
            if not (MIN_SIZE <= value <= MAX_SIZE and value % 2 == 0):
                raise ConfigError(
                    f"invalid clip {name} {value}; "
                    f"choose an even number from {MIN_SIZE} to {MAX_SIZE}"
                )
        if not 1 <= self.fps <= 60:
            raise ConfigError(f"invalid fps {self.fps}; choose 1 to 60")
        if self.quality not in ("fast", "high"):
            raise unknown_choice("render quality", self.quality, ("fast", "high"))
        if self.codec not in VIDEO_CODECS:
            raise unknown_choice("video codec", self.codec, VIDEO_CODECS)
        if not 0 <= self.crf <= 51:
            raise ConfigError(f"invalid crf {self.crf}; choose 0 to 51")

    def camera_for(self, task: str) -> str:
        """The camera used for `task`, checked against the cameras that task has."""
        task = canonical_task(task)
        camera = self.camera or DEFAULT_CAMERA[task]
        valid = TOY_CAMERAS if task == TOY_TASK else METAWORLD_CAMERAS
        if camera not in valid:
            raise unknown_choice(f"camera for {task}", camera, valid)
        return camera

    @property
    def suffix(self) -> str:
        return VIDEO_CODECS[self.codec][2]


def check_encoder(codec: str) -> None:
    """Raise ConfigError if the FFmpeg inside PyAV cannot encode `codec`."""
    encoder = VIDEO_CODECS[codec][0]
    if not _has_encoder(encoder):
        usable = [name for name, (enc, _, _) in VIDEO_CODECS.items() if _has_encoder(enc)]
        raise ConfigError(
            f"video codec {codec!r} needs the FFmpeg encoder {encoder}, which this FFmpeg lacks; "
            f"usable here: {', '.join(usable) or 'none'}"
        )


def _has_encoder(encoder: str) -> bool:
    import av

    try:
        av.codec.Codec(encoder, "w")
    except Exception:  # PyAV raises UnknownCodecError; older builds raise ValueError
        return False
    return True


class SegmentRenderer(Protocol):
    """Turns an episode's context and a run of snapshots into frames."""

    task: str
    config: RenderConfig

    def render(self, context: EpisodeContext, snapshots: np.ndarray) -> np.ndarray:
        """`snapshots` (T, snapshot_dim) -> frames (T, height, width, 3) uint8, upright."""
        ...

    def close(self) -> None: ...


class MuJoCoSegmentRenderer:
    """Offscreen MuJoCo renderer for one Meta-World task, with its own model and data.

    It never touches a live environment: it owns a separate copy of the task's model, writes the
    episode's context into it and sets its own `MjData` from each snapshot.
    """

    def __init__(self, task: str, config: RenderConfig) -> None:
        import mujoco

        from agent.envs.metaworld_env import make_metaworld_task

        self.task = canonical_task(task)
        self.config = config
        self.camera = config.camera_for(self.task)
        self._mujoco = mujoco
        self._source = make_metaworld_task(self.task, seed=0)
        self.model = self._source.model
        self.data = mujoco.MjData(self.model)
        vis = self.model.vis
        vis.global_.offwidth = max(int(vis.global_.offwidth), config.width)
        vis.global_.offheight = max(int(vis.global_.offheight), config.height)
        if config.quality == "fast":
            vis.quality.offsamples = 0
            vis.quality.shadowsize = 0
        self._renderer = mujoco.Renderer(self.model, config.height, config.width)
        fast = config.quality == "fast"
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = not fast
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = not fast
        self._camera: str | int | mujoco.MjvCamera = self.camera
        if self.camera == "free":
            self._camera = -1
        elif self.camera in FREE_VIEWS:
            view = FREE_VIEWS[self.camera]
            self._camera = mujoco.MjvCamera()
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            self._camera.lookat[:] = view.lookat
            self._camera.distance = view.distance
            self._camera.azimuth = view.azimuth
            self._camera.elevation = view.elevation
        self._flip = self.camera in UPSIDE_DOWN_CAMERAS

    def render(self, context: EpisodeContext, snapshots: np.ndarray) -> np.ndarray:
        from agent.envs.metaworld_env import apply_context, restore_snapshot

        snapshots = np.asarray(snapshots, dtype=np.float64)
        assert snapshots.ndim == 2, f"snapshots must be (T, snapshot_dim), got {snapshots.shape}"
        apply_context(self.model, context)
        frames = np.empty((len(snapshots), self.config.height, self.config.width, 3), np.uint8)
        for i, snapshot in enumerate(snapshots):
            restore_snapshot(self.model, self.data, snapshot)
            frames[i] = self.render_data(self.data)
        return frames

    def render_data(self, data) -> np.ndarray:
        """Render any `MjData` of this task's model structure as it stands (no recomputation)."""
        self._renderer.update_scene(data, camera=self._camera)
        return self._orient(self._renderer.render())

    def render_geom_heights(self, data) -> np.ndarray:
        """Per pixel, the world height (z) of the geom seen there; NaN for background.

        Oriented like the colour frames, so it tells whether a frame is upright.
        """
        self._renderer.enable_segmentation_rendering()
        try:
            self._renderer.update_scene(data, camera=self._camera)
            seg = self._orient(self._renderer.render())
        finally:
            self._renderer.disable_segmentation_rendering()
        geom_ids, obj_types = seg[..., 0], seg[..., 1]
        heights = np.full(geom_ids.shape, np.nan)
        is_geom = (obj_types == int(self._mujoco.mjtObj.mjOBJ_GEOM)) & (geom_ids >= 0)
        heights[is_geom] = data.geom_xpos[geom_ids[is_geom], 2]
        return heights

    def _orient(self, image: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(image[::-1, ::-1]) if self._flip else image

    def close(self) -> None:
        self._renderer.close()
        self._source.close()


class ToySegmentRenderer:
    """Draws the toy task from above: goal in green, the point in blue; +y is up."""

    def __init__(self, config: RenderConfig) -> None:
        self.task = TOY_TASK
        self.config = config
        config.camera_for(TOY_TASK)
        h, w = config.height, config.width
        ys, xs = np.mgrid[0:h, 0:w]
        self._x = xs / (w - 1) * 2 - 1
        self._y = 1 - ys / (h - 1) * 2

    def render(self, context: EpisodeContext, snapshots: np.ndarray) -> np.ndarray:
        snapshots = np.asarray(snapshots, dtype=np.float64)
        assert snapshots.ndim == 2 and snapshots.shape[1] == 4, snapshots.shape
        goal = context.arrays["goal"]
        base = np.full((*self._x.shape, 3), 235, np.uint8)
        base[(self._x - goal[0]) ** 2 + (self._y - goal[1]) ** 2 < 0.1**2] = (40, 170, 60)
        frames = np.repeat(base[None], len(snapshots), axis=0)
        for frame, (px, py, _, _) in zip(frames, snapshots, strict=True):
            frame[(self._x - px) ** 2 + (self._y - py) ** 2 < 0.06**2] = (40, 80, 220)
        return frames

    def close(self) -> None:
        pass


def make_renderer(task: str, config: RenderConfig) -> SegmentRenderer:
    """The renderer for `task`. Create one per process and reuse it."""
    task = canonical_task(task)
    config.camera_for(task)
    check_encoder(config.codec)
    if task == TOY_TASK:
        return ToySegmentRenderer(config)
    return MuJoCoSegmentRenderer(task, config)


@dataclass(frozen=True)
class ClipInfo:
    """An encoded clip on disk."""

    path: Path
    sha256: str
    num_bytes: int
    frame_count: int
    width: int
    height: int
    fps: int
    codec: str

    @property
    def duration_s(self) -> float:
        return self.frame_count / self.fps


def encode_clip(frames: np.ndarray, path: Path, config: RenderConfig) -> ClipInfo:
    """Encode `frames` (T, H, W, 3) uint8 to `path` with the codec in `config`.

    H.264 goes into MP4 with the index up front (`+faststart`) so browsers start playing before
    the download ends; pixel format yuv420p, the one every browser decodes.

    Muxing is `bitexact`: without it WebM gets a random track id, so the same frames gave a
    different VP9 file each time; with it they give the same file, and a clip re-uploaded after
    a restart is the stored one (the service keys clips by SHA-256). H.264 files can still
    differ: in a process that had stepped a MuJoCo env, the same 224 x 224 frames gave a
    different bitstream from one encode to the next (not at 256 x 256; one encoder thread did
    not help; turning off x264's macroblock tree did, at 38% more bytes for the same CRF, so it
    is left on). Frames, not files, are what to compare.
    """
    import av

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    encoder, container_format, _ = VIDEO_CODECS[config.codec]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    options = {"fflags": "+bitexact"}
    if container_format == "mp4":
        options["movflags"] = "+faststart"
    with av.open(str(tmp), mode="w", format=container_format, options=options) as container:
        stream = container.add_stream(encoder, rate=config.fps)
        stream.width = frames.shape[2]
        stream.height = frames.shape[1]
        stream.pix_fmt = "yuv420p"
        if config.codec == "h264":
            stream.options = {"crf": str(config.crf), "preset": "veryfast"}
        else:
            stream.options = {
                "crf": str(config.crf + 8),
                "b:v": "0",
                "deadline": "realtime",
                "cpu-used": "8",
            }
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode(None))
    tmp.replace(path)  # a reader never sees a half-written clip
    data = path.read_bytes()
    return ClipInfo(
        path=path,
        sha256=hashlib.sha256(data).hexdigest(),
        num_bytes=len(data),
        frame_count=len(frames),
        width=frames.shape[2],
        height=frames.shape[1],
        fps=config.fps,
        codec=config.codec,
    )


def decode_clip(path: Path) -> np.ndarray:
    """Decode a clip back to frames (T, H, W, 3) uint8 with FFmpeg (via PyAV)."""
    import av

    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
