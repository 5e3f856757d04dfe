import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from agent.cli import main
from agent.errors import ConfigError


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


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env-steps", "0"], "env steps must be >= 1, got 0"),
        (["--threads", "0"], "threads must be >= 1, got 0"),
        (["--seed", "-1"], "seed must be from 0 to 2147483647, got -1"),
        (["--action-repeat", "0"], "action repeat must be >= 1, got 0"),
        (["--queries-per-round", "0"], "queries per round must be >= 1, got 0"),
        (["--round-every-env-steps", "0"], "round interval (env steps) must be >= 1, got 0"),
    ],
)
def test_bad_run_settings_are_one_line_errors_before_anything_is_written(
    args, message, tmp_path, capsys
):
    out = tmp_path / "run"
    assert main(["train", "--task", "toy-reach", *args, "--out", str(out), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"ubp2: error: {message}"]
    assert not out.exists()


def test_missing_codec_exits_2(monkeypatch, capsys, tmp_path):
    from agent import render

    monkeypatch.setitem(render.VIDEO_CODECS, "h264", ("libnot-a-codec", "mp4", ".mp4"))
    assert main(["render-pair", "--task", "toy-reach", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "libnot-a-codec" in err[0] and "vp9" in err[0]


def test_render_pair_renders_two_playable_mp4_clips(tmp_path):
    from agent.render import decode_clip

    done = _ubp2("render-pair", "--out", str(tmp_path / "clips"), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    clips = sorted((tmp_path / "clips").glob("*.mp4"))
    assert [c.name for c in clips] == [
        "door-close-v3-seed0-expert.mp4",
        "door-close-v3-seed0-random.mp4",
    ]
    for clip in clips:
        assert str(clip.resolve()) in done.stdout
        assert decode_clip(clip).shape == (50, 224, 224, 3)


def test_train_runs_on_a_metaworld_task_and_writes_its_files(tmp_path):
    import csv
    import json

    out = tmp_path / "run"
    done = _ubp2(
        "train", "--task", "door-close", "--size", "tiny", "--env-steps", "600",
        "--seed-env-steps", "300", "--first-round-env-step", "300", "--round-every-env-steps",
        "200", "--budget", "15", "--queries-per-round", "10", "--eval-every-env-steps", "600",
        "--threads", "1", "--no-compile", "--no-progress", "--out", str(out),
        cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["queries_asked"] == 15 and summary["env_steps"] == 600
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [int(r["env_step"]) for r in rows] == [500, 600]
    assert rows[-1]["eval_success"] != "" and 0 <= float(rows[-1]["reward_accuracy"]) <= 1
    config = json.loads((out / "config.json").read_text())
    assert config["run"]["task"] == "door-close-v3" and config["run"]["action_repeat"] == 2


def test_sigterm_stops_train_at_the_episode_end_with_a_checkpoint_there(tmp_path):
    import json
    import signal
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "train", "--task", "toy-reach", "--size", "tiny",
         "--env-steps", "100000", "--threads", "1", "--no-compile", "--no-progress",
         "--out", str(out)],
        cwd=tmp_path, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    metrics = out / "metrics.csv"

    def last_row() -> int:
        lines = metrics.read_text().splitlines() if metrics.exists() else []
        return int(lines[-1].split(",")[0]) if len(lines) > 1 else 0

    # toy-reach: 100 env steps an episode, a scheduled checkpoint every 1,000; signal a few
    # episodes before the next one, so that the checkpoint found can only be the stop's
    while time.monotonic() < deadline and proc.poll() is None:
        if 100 <= last_row() % 1000 <= 500:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "stopping after this episode" in err and "Traceback" not in err
    state = json.loads((out / "checkpoint" / "trainer.json").read_text())["state"]
    assert state["env_step"] == last_row() and last_row() % 1000 != 0


def test_train_rejects_an_unknown_method_in_one_line(tmp_path):
    done = _ubp2("train", "--task", "toy-reach", "--method", "magic", cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "ubp2, ubp2-plain, mbp" in done.stderr


def test_explicit_flags_survive_a_methods_schedule():
    from agent.cli import _train_config, build_parser

    def config(*flags):
        return _train_config(
            build_parser().parse_args(["train", "--task", "door-close-v3", *flags])
        )

    # PEBBLE's schedule sets action repeat 1 and 50-step segments...
    pebble = config("--method", "pebble")
    assert (pebble.run.action_repeat, pebble.query.segment_length) == (1, 50)
    # ...but not over values given on the command line, even when they equal UBP2's defaults
    given = config("--method", "pebble", "--action-repeat", "2", "--segment-length", "25")
    assert (given.run.action_repeat, given.query.segment_length) == (2, 25)
    # half-budget halves the budget it is given
    assert config("--method", "half-budget", "--budget", "400").query.budget == 200


def test_ablation_switches_reach_the_bonus_config():
    from agent.cli import _train_config, build_parser

    def bonus(*flags):
        args = build_parser().parse_args(["train", "--task", "door-close-v3", *flags])
        return _train_config(args).bonus

    assert bonus().anneal_with_budget and bonus().use_dynamics_bonus
    assert not bonus("--no-budget-anneal").anneal_with_budget
    assert not bonus("--no-dynamics-bonus").use_dynamics_bonus
    assert bonus("--bonus-strength", "0.2").strength_v == 0.2
    args = build_parser().parse_args(["train", "--value-targets", "per_member"])
    assert _train_config(args).optim.value_targets == "per_member"
    assert _train_config(build_parser().parse_args(["train"])).optim.value_targets == "shared"
    assert _train_config(build_parser().parse_args(["train"])).optim.reward_logit_penalty == 0.1
    args = build_parser().parse_args(["train", "--reward-logit-penalty", "0"])
    assert _train_config(args).optim.reward_logit_penalty == 0.0
    with pytest.raises(ConfigError, match="logit penalty"):
        _train_config(build_parser().parse_args(["train", "--reward-logit-penalty", "-1"]))
    args = ["train", "--reward-label-noise", "0.1"]
    assert _train_config(build_parser().parse_args(args)).optim.reward_label_noise == 0.1
    assert _train_config(build_parser().parse_args(["train"])).optim.reward_label_noise == 0.0
    with pytest.raises(ConfigError, match="label noise"):
        _train_config(build_parser().parse_args(["train", "--reward-label-noise", "0.6"]))
    args = ["train", "--refit-every-rounds", "5"]
    assert _train_config(build_parser().parse_args(args)).optim.refit_every_rounds == 5
    assert _train_config(build_parser().parse_args(["train"])).optim.refit_every_rounds == 1
    args = ["train", "--reward-fit-from", "fresh"]
    assert _train_config(build_parser().parse_args(args)).optim.reward_fit_from == "fresh"
    args = ["train", "--reward-fit-from", "rolling"]
    assert _train_config(build_parser().parse_args(args)).optim.reward_fit_from == "rolling"
    assert _train_config(build_parser().parse_args(["train"])).optim.reward_fit_from == "grown"
    args = ["train", "--reward-fit-at-switch", "fresh"]
    assert _train_config(build_parser().parse_args(args)).optim.reward_fit_at_switch == "fresh"
    default = _train_config(build_parser().parse_args(["train"])).optim
    assert default.reward_fit_at_switch == "rounds"
    args = ["train", "--reward-learner", "distilled", "--distil-steps", "50"]
    optim = _train_config(build_parser().parse_args(args)).optim
    assert (optim.reward_learner, optim.distil_steps) == ("distilled", 50)
    assert _train_config(build_parser().parse_args(["train"])).optim.reward_learner == "latent"
    args = ["train", "--reward-between-rounds", "fixed"]
    assert _train_config(build_parser().parse_args(args)).optim.reward_between_rounds == "fixed"
    assert (
        _train_config(build_parser().parse_args(["train"])).optim.reward_between_rounds == "joint"
    )
    with pytest.raises(ConfigError, match="with follow nothing is re-fitted"):
        args = ["train", "--method", "ubp2-plain", "--refit-every-rounds", "5"]
        _train_config(build_parser().parse_args(args))


def test_reward_epochs_reach_every_method():
    from agent.cli import _train_config, build_parser

    def config(*flags):
        return _train_config(build_parser().parse_args(["train", "--task", "toy-reach", *flags]))

    assert config().optim.reward_epochs == 10
    assert config("--method", "ubp2-plain").optim.reward_epochs == 100
    assert config("--method", "mbp").optim.reward_epochs == 10
    assert config("--method", "pebble").baseline.reward_epochs == 10
    assert config("--reward-epochs", "7").optim.reward_epochs == 7
    assert config("--method", "rune", "--reward-epochs", "3").baseline.reward_epochs == 3
    assert config("--method", "ubp2-top").optim.reward_epochs == 100
    # a flag wins over the preset
    assert config("--method", "ubp2-plain", "--reward-epochs", "4").optim.reward_epochs == 4
    with pytest.raises(ConfigError, match="reward epochs"):
        config("--reward-epochs", "0")


def test_labels_after_the_switch_keep_the_live_heads_unless_told_otherwise():
    """Labels asked after the switch train the live reward heads, so with them the value
    follows those heads instead of UBP2's default re-fitted minimum; naming another reward
    after the switch with them stays an error that says why."""
    from agent.cli import _train_config, build_parser

    def optim(*flags):
        return _train_config(build_parser().parse_args(["train", *flags])).optim

    assert optim().reward_after_switch == "refit_min"
    assert optim("--labels-after-switch", "50").reward_after_switch == "follow"
    with pytest.raises(ConfigError, match="labels after the switch train the live reward heads"):
        optim("--labels-after-switch", "50", "--reward-after-switch", "refit_min")


def test_top_pairs_come_from_the_preset_or_the_flags_and_are_checked():
    from agent.cli import _train_config, build_parser

    def query(*flags):
        return _train_config(build_parser().parse_args(["train", *flags])).query

    assert query().top_pairs == 0.5 and query().top_quantile == 0.1
    for method in ("mbp", "ubp2-plain", "pebble"):
        assert query("--method", method).top_pairs == 0.0
    # a flag wins over the preset
    assert query("--method", "mbp", "--top-pairs", "0.2").top_pairs == 0.2
    assert query("--top-pairs", "1", "--top-quantile", "0.05").top_quantile == 0.05
    with pytest.raises(ConfigError, match=r"top pairs must be a share from 0 to 1, got 1\.5"):
        query("--top-pairs", "1.5")
    with pytest.raises(ConfigError, match=r"top quantile must be in \(0, 1\], got 0\.0"):
        query("--top-quantile", "0")


def test_bf16_is_the_default_only_where_the_cpu_multiplies_it_natively(monkeypatch, tmp_path):
    """Without AMX or AVX512-BF16, PyTorch emulates bf16 matmuls (10x slower planning steps
    than fp32 on an AVX2 EPYC, docs/benchmarks.md): such a CPU runs fp32 unless told."""
    import torch

    from agent.cli import _train_config, build_parser
    from agent.core.config import native_bf16

    def model(*flags):
        args = build_parser().parse_args(["train", "--task", "door-close-v3", *flags])
        return _train_config(args).model

    for amx, avx512_bf16, expected in [
        (True, False, True),
        (False, True, True),
        (False, False, False),
    ]:
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx: v)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v)
        native_bf16.cache_clear()
        assert model().bf16 is expected
        assert model("--bf16").bf16 and not model("--no-bf16").bf16
    # A run started in bf16 (on an AMX host) and resumed here goes on in bf16 unless told.
    from agent.cli import _keep_precision

    def resumed(folder, *flags):
        args = build_parser().parse_args(["train", "--resume", "--out", str(folder), *flags])
        config = _train_config(args)
        return _keep_precision(config, args, folder / "config.json").model.bf16

    (tmp_path / "config.json").write_text(json.dumps({"model": {"bf16": True}}))
    assert resumed(tmp_path) and not resumed(tmp_path, "--no-bf16")
    assert not resumed(tmp_path / "new")  # nothing recorded: this CPU's default
    monkeypatch.undo()
    native_bf16.cache_clear()  # what this CPU has, for the tests after this one
    assert not model("--size", "tiny").bf16 and model("--size", "tiny", "--bf16").bf16


def test_the_agent_worker_sets_when_peoples_labels_are_fitted():
    from agent.cli import _train_config, build_parser

    args = build_parser().parse_args(["agent", "--refit-labels", "5", "--refit-after-s", "30"])
    query = _train_config(args).query
    assert (query.refit_labels, query.refit_after_s) == (5, 30.0)
    query = _train_config(build_parser().parse_args(["agent"])).query
    assert (query.refit_labels, query.refit_after_s) == (0, 60.0)  # a round's worth, or 60 s
    with pytest.raises(ConfigError, match="refit"):
        _train_config(build_parser().parse_args(["agent", "--refit-after-s", "-1"]))


def test_train_branches_from_a_kept_checkpoint_and_refuses_one_that_does_not_fit(tmp_path, capsys):
    import json

    common = ["--task", "toy-reach", "--env-steps", "600", "--threads", "1", "--no-progress"]
    source = tmp_path / "source"
    args = ["train", *common, "--size", "tiny", "--keep-checkpoints", "--out", str(source)]
    assert main(args) == 0
    kept = source / "checkpoints" / "env0000600"
    assert (kept / "agent.pt").exists()

    misfit = tmp_path / "misfit"
    capsys.readouterr()
    wrong = ["--size", "tdmpc2", "--branch-from", str(kept), "--out", str(misfit)]
    assert main(["train", *common, *wrong]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not fit these settings" in err[0], err
    assert list(misfit.iterdir()) == []  # nothing half-made left behind: the user can retry

    # a branch cut short (its checkpoint copy unfinished) is not taken for a run to resume,
    # which would start it afresh and drop --branch-from without a word
    cut = tmp_path / "cut"
    (cut / "checkpoint").mkdir(parents=True)
    shutil.copy2(kept / "agent.pt", cut / "checkpoint" / "agent.pt")
    shutil.copy2(kept / "metrics.csv", cut / "metrics.csv")
    again = ["--size", "tiny", "--resume", "--branch-from", str(kept), "--out", str(cut)]
    assert main(["train", *common, *again]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert not (cut / "summary.json").exists()

    # The branch keeps the precision its source ran in (as a resume does), not this CPU's
    # default: here the source says the other one.
    settings = json.loads((source / "config.json").read_text())
    settings["model"]["bf16"] = flipped = not settings["model"]["bf16"]
    (source / "config.json").write_text(json.dumps(settings))
    out = tmp_path / "mbp"
    # on 1 thread and without the progress bar, as the runs above
    more = [*common[:2], *common[4:], "--size", "tiny", "--method", "mbp", "--env-steps", "800"]
    assert main(["train", *more, "--branch-from", str(kept), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] == 800
    branched = json.loads((out / "config.json").read_text())
    assert branched["method"] == "mbp" and branched["model"]["bf16"] is flipped
