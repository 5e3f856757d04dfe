import subprocess
import sys
from pathlib import Path

import pytest

from agent.cli import main


def _ubp2(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agent.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--task", "door-slam"], "door-close-v3, window-close-v3"),
        (["--camera", "fisheye"], "corner, corner2"),
        (["--size", "100x99"], "even number from 64 to 1024"),
        (["--size", "big"], "WIDTHxHEIGHT"),
        (["--codec", "av1"], "h264, vp9"),
    ],
)
def test_bad_settings_give_one_line_exit_2_and_no_traceback(args, names, tmp_path):
    done = _ubp2("render-pair", *args, "--out", str(tmp_path), cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert names in lines[0] and "Traceback" not in done.stderr
    assert list(tmp_path.iterdir()) == []


def test_missing_codec_exits_2(monkeypatch, capsys, tmp_path):
    from agent import render

    monkeypatch.setitem(render.VIDEO_CODECS, "h264", ("libnot-a-codec", "mp4", ".mp4"))
    assert main(["render-pair", "--task", "toy-reach", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "libnot-a-codec" in err[0] and "vp9" in err[0]


def test_demo_renders_two_playable_mp4_clips(tmp_path):
    from agent.render import decode_clip

    done = _ubp2("demo", "--out", str(tmp_path / "clips"), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    clips = sorted((tmp_path / "clips").glob("*.mp4"))
    assert [c.name for c in clips] == [
        "door-close-v3-seed0-expert.mp4",
        "door-close-v3-seed0-random.mp4",
    ]
    for clip in clips:
        assert str(clip.resolve()) in done.stdout
        assert decode_clip(clip).shape == (50, 224, 224, 3)
