"""`ubp2 clips prune`: old clips that no pair uses go, with stray files; nothing used goes."""

from __future__ import annotations

import os
import time

from sqlalchemy import func, select, update

from backend import db
from backend.__main__ import main
from backend.models import Clip, ClipOracle
from backend.security import sign_clip
from tests.service_helpers import make_mp4, run_backend, seed_experiment, upload_clip


def _prune(api, *flags: str) -> str:
    settings = api.settings
    return run_backend(
        "clips", "prune", "--data-dir", str(settings.data_dir),
        "--database-url", settings.database_url, *flags,
    )  # fmt: skip


def test_prune_removes_only_old_clips_no_pair_uses(api, capsys):
    agent = api.agent_client()
    exp, pairs = seed_experiment(agent, pairs=2)
    used = {c for p in pairs for c in (p["clip_a"], p["clip_b"])}
    old_orphans = [upload_clip(agent, exp["id"], make_mp4(hue=20 + i), true_return=1.0)["id"]
                   for i in range(2)]  # fmt: skip
    # The file of a used clip, also stored (and orphaned) in a second experiment.
    other = api.post(
        "/api/agent/experiments",
        "agent",
        json=dict(name="other", task="door-close-v3", method="ubp2", budget=10),
    ).json()["id"]
    with db.read(api.engine) as conn:
        shared_path = conn.execute(select(Clip.path).where(Clip.id == min(used))).scalar_one()
    shared = upload_clip(agent, other, (api.settings.clip_dir / shared_path).read_bytes())["id"]
    clip_dir = api.settings.clip_dir
    shard = clip_dir / "ab"
    shard.mkdir(exist_ok=True)
    (shard / (".ab" + "0" * 62 + ".1234abcd.part")).write_bytes(b"partial upload")
    (shard / ("ab" + "1" * 62 + ".mp4")).write_bytes(b"checked, but its row never written")
    day_ago = time.time() - 25 * 3600
    with db.write(api.engine) as conn:
        conn.execute(update(Clip).values(created_at=day_ago))
    for path in clip_dir.glob("*/*"):
        os.utime(path, (day_ago, day_ago))
    fresh = upload_clip(agent, exp["id"], make_mp4(hue=40))["id"]  # its pair may be on the way
    being_stored = shard / ("ab" + "2" * 62 + ".mp4")  # an upload whose row is not written yet
    being_stored.write_bytes(b"just checked")
    files_before = sorted(p for p in clip_dir.glob("*/*"))

    dry = _prune(api, "--dry-run")
    assert dry.startswith("would remove 3 clips that no pair uses and 4 files"), dry
    assert sorted(clip_dir.glob("*/*")) == files_before

    out = _prune(api)
    assert out.startswith("removed 3 clips that no pair uses and 4 files"), out
    with db.read(api.engine) as conn:
        left = set(conn.execute(select(Clip.id)).scalars())
        oracles = conn.execute(select(func.count()).select_from(ClipOracle)).scalar_one()
    assert left == used | {fresh}
    assert not {*old_orphans, shared} & left
    assert oracles == len(used)  # the orphans' true returns went with them
    assert (clip_dir / shared_path).is_file()  # still the file of a used clip
    assert list(shard.iterdir()) == [being_stored]
    # every used clip still plays
    key, expires = api.client.app.state.signing_key, int(time.time()) + 60
    for clip in used | {fresh}:
        url = f"/clips/{clip}?expires={expires}&sig={sign_clip(key, clip, expires)}"
        assert api.client.get(url).status_code == 200, clip
    again = _prune(api)
    assert again.startswith("removed 0 clips that no pair uses and 0 files"), again
    assert main(["clips", "prune", "--older-than", "-1"]) == 2
    assert "--older-than must be 0 hours or more" in capsys.readouterr().err
