import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from agent.envs import make_env
from agent.envs.experts import expert_policy, random_policy
from agent.envs.rollout import run_episode
from agent.errors import ConfigError
from agent.render import (
    RenderConfig,
    check_encoder,
    decode_clip,
    encode_clip,
    make_renderer,
)


@pytest.fixture(scope="module")
def door_close_renderer():
    renderer = make_renderer("door-close", RenderConfig(width=128, height=128))
    yield renderer
    renderer.close()


def test_rerendered_segments_equal_frames_rendered_live(door_close_renderer):
    """Two episodes rendered live from the running env, then re-rendered from snapshots alone."""
    renderer = door_close_renderer
    env = make_env("door-close", seed=11)
    live, records = [], []
    for policy in (expert_policy("door-close"), random_policy(4, seed=3)):
        obs = env.reset()
        context, frames, snapshots = env.context, [renderer.render_data(env.data)], [env.snapshot()]
        for _ in range(30):
            result = env.step(policy(obs))
            obs = result.obs
            frames.append(renderer.render_data(env.data))
            snapshots.append(result.snapshot)
        live.append(np.stack(frames))
        records.append((context, np.stack(snapshots)))
    env.close()
    # Re-render the first episode after the second ran: the renderer's own model must be put
    # back to the first episode's placement from the stored context.
    for (context, snapshots), frames in zip(records, live, strict=True):
        rerendered = renderer.render(context, snapshots)
        assert rerendered.shape == frames.shape
        np.testing.assert_array_equal(rerendered, frames)
    assert not np.array_equal(live[0][-1], live[1][-1])


def _upright_reference(renderer, camera_name: str) -> np.ndarray:
    """Render the named camera's viewpoint with a free camera, which MuJoCo never rolls."""
    model, data = renderer.model, renderer.data
    cam = model.camera(camera_name).id
    position = data.cam_xpos[cam]
    forward = -data.cam_xmat[cam].reshape(3, 3)[:, 2]
    free = mujoco.MjvCamera()
    free.type = mujoco.mjtCamera.mjCAMERA_FREE
    free.distance = 1.0
    free.lookat[:] = position + forward * free.distance
    free.azimuth = math.degrees(math.atan2(forward[1], forward[0]))
    free.elevation = math.degrees(math.asin(forward[2]))
    saved_fovy = float(model.vis.global_.fovy)
    model.vis.global_.fovy = float(model.cam_fovy[cam])
    try:
        renderer._renderer.update_scene(data, camera=free)
        return renderer._renderer.render().astype(np.float64)
    finally:
        model.vis.global_.fovy = saved_fovy


@pytest.mark.parametrize(("task", "camera"), [("door-close", "corner"), ("hammer", "corner4")])
def test_clip_frames_are_upright(task, camera, tmp_path):
    config = RenderConfig(camera=camera, width=128, height=128)
    renderer = make_renderer(task, config)
    env = make_env(task, seed=0)
    record = run_episode(env, expert_policy(task), max_agent_steps=10)
    env.close()
    frames = renderer.render(record.context, record.snapshots)
    clip = encode_clip(frames, tmp_path / "clip.mp4", config)
    decoded = decode_clip(clip.path)[-1].astype(np.float64)
    reference = _upright_reference(renderer, camera)  # renderer.data holds the last snapshot
    renderer.close()
    upright_error = np.abs(decoded - reference).mean()
    flipped_error = np.abs(decoded[::-1, ::-1] - reference).mean()
    # corner4 is rolled a few degrees, so the free-camera reference matches it less closely
    assert upright_error < 15.0, upright_error
    assert flipped_error > 3 * upright_error, (upright_error, flipped_error)


def test_toy_frames_are_upright():
    renderer = make_renderer("toy-reach", RenderConfig(width=64, height=64))
    env = make_env("toy-reach", seed=0)
    env.reset()
    snapshot = np.array([0.0, 0.9, 0.0, 0.0])  # the point near the top edge
    frame = renderer.render(env.context, snapshot[None])[0]
    blue_rows = np.nonzero((frame[..., 2] > 200) & (frame[..., 0] < 80))[0]
    assert blue_rows.max() < 12


@pytest.mark.parametrize("codec", ["h264", "vp9"])
def test_clip_is_decodable_at_expected_size_and_frame_count(codec, tmp_path):
    config = RenderConfig(codec=codec)
    renderer = make_renderer("drawer-open", config)
    env = make_env("drawer-open", seed=2)
    record = run_episode(env, expert_policy("drawer-open"), max_agent_steps=50)
    env.close()
    frames = renderer.render(record.context, record.snapshots[1:])
    renderer.close()
    clip = encode_clip(frames, tmp_path / f"clip{config.suffix}", config)
    decoded = decode_clip(clip.path)
    assert decoded.shape == (50, 224, 224, 3)
    assert clip.frame_count == 50 and clip.num_bytes == len(clip.path.read_bytes())
    if codec == "vp9":  # the same frames, the same file (x264's are not: `encode_clip`)
        again = [encode_clip(frames, tmp_path / f"again{i}.webm", config) for i in range(2)]
        assert {c.sha256 for c in again} == {clip.sha256}
    mse = np.mean((decoded.astype(np.float64) - frames) ** 2)
    assert 10 * np.log10(255**2 / mse) > 28  # PSNR: the pictures survived the encoder
    if codec == "h264":
        head = clip.path.read_bytes()
        assert head.index(b"moov") < head.index(b"mdat"), "MP4 must be faststart"
        import av

        with av.open(str(clip.path)) as container:
            stream = container.streams.video[0]
            assert stream.codec_context.name == "h264"
            assert stream.codec_context.pix_fmt == "yuv420p"


def test_no_half_written_clip_is_left_behind(tmp_path):
    config = RenderConfig(width=64, height=64)
    with pytest.raises(ValueError):
        encode_clip(np.zeros((3, 64, 64), np.uint8), tmp_path / "bad.mp4", config)
    assert list(tmp_path.iterdir()) == []
    encode_clip(np.zeros((3, 64, 64, 3), np.uint8), tmp_path / "ok.mp4", config)
    assert [p.name for p in tmp_path.iterdir()] == ["ok.mp4"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"width": 223}, "even number from 64 to 1024"),
        ({"height": 2048}, "even number from 64 to 1024"),
        ({"codec": "av1"}, "h264, vp9"),
        ({"quality": "ultra"}, "fast, high"),
        ({"fps": 0}, "1 to 60"),
    ],
)
def test_bad_render_settings_name_the_valid_choices(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        RenderConfig(**kwargs)


def test_unknown_camera_names_the_cameras():
    with pytest.raises(ConfigError, match="corner, corner2"):
        RenderConfig(camera="fisheye").camera_for("door-close")


def test_missing_encoder_is_a_config_error(monkeypatch):
    from agent import render

    monkeypatch.setitem(render.VIDEO_CODECS, "h264", ("libnot-a-codec", "mp4", ".mp4"))
    with pytest.raises(ConfigError, match=r"libnot-a-codec.*usable here: vp9"):
        check_encoder("h264")


def test_sample_pair_writes_two_clips(tmp_path: Path):
    from agent.sample_pair import render_sample_pair

    left, right = render_sample_pair("toy-reach", 0, tmp_path, RenderConfig(width=64, height=64))
    assert left.true_return > right.true_return  # the expert beats random actions
    for sample in (left, right):
        assert decode_clip(sample.clip.path).shape == (50, 64, 64, 3)
