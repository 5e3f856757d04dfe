"""The training loop on the toy task: budget, switch, metrics, checkpoints and resume."""

import csv
import fcntl
import json
import logging
import os
import shutil
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from agent import stopping
from agent.core.budget import BudgetExceededError, PreferenceBudget
from agent.core.config import task_defaults
from agent.envs import make_env
from agent.errors import ConfigError
from agent.feedback import TeacherFeedback
from agent.machine import cpu_name
from agent.preferences import Answer, Choice
from agent.runfolder import has_checkpoint
from agent.runlock import (
    LOCK_NAME,
    RunFolderGoneError,
    RunFolderInUseError,
    in_use,
    lock_run_folder,
)
from agent.stopping import Stopped
from agent.teachers import make_teacher
from agent.train import METRIC_FIELDS, LoopState, Trainer, branch, build_agent, evaluate


def _short_config(env_steps=800, budget=30, **query):
    config = task_defaults("toy-reach")
    return replace(
        config,
        run=replace(
            config.run,
            env_steps=env_steps,
            seed_env_steps=200,
            eval_every_env_steps=400,
            eval_episodes=1,
            checkpoint_every_env_steps=400,
            threads=1,
        ),
        query=replace(
            config.query,
            budget=budget,
            queries_per_round=20,
            first_round_env_step=200,
            round_every_env_steps=200,
            **query,
        ),
    )


def _rows(out: Path) -> list[dict]:
    return list(csv.DictReader((out / "metrics.csv").open()))


def _resumed(out: Path, env_steps: int) -> Trainer:
    oracle = TeacherFeedback(make_teacher("oracle", 0))
    return Trainer(_short_config(env_steps=env_steps), out, oracle, resume=True)


class _Recording:
    """A real agent, with the calls that evaluation episodes make of it recorded."""

    def __init__(self, agent) -> None:
        self.agent, self.calls = agent, set()

    def start_episode(self) -> None:
        self.agent.start_episode()

    def eval_action(self, obs, planning: bool):
        self.calls.add(("eval_action", planning))
        return self.agent.policy_action(obs, explore=False)  # π's mean: no planner to compile

    def policy_action(self, obs, explore: bool = True):
        self.calls.add(("policy_action", explore))
        return self.agent.policy_action(obs, explore)


def test_evaluation_acts_with_pis_samples_only_when_asked_and_draws_them_from_the_goal_seed():
    config = _short_config()
    env = make_env("toy-reach", 0, config.run.action_repeat)
    agent = _Recording(build_agent(env.spec.obs_dim, env.spec.action_dim, config))
    env.close()
    planning = LoopState(env_step=1000, planning=True)
    exploit = evaluate(agent, config, planning, 7, 2)
    assert agent.calls == {("eval_action", True)}
    agent.calls.clear()
    sampled = evaluate(agent, config, planning, 7, 2, sample=True)
    assert agent.calls == {("policy_action", True)}  # π's noisy actions, never the planner
    assert sampled != exploit
    assert evaluate(agent, config, planning, 7, 2, sample=True) == sampled


def test_budget_rules():
    budget = PreferenceBudget(total=5)
    assert budget.grant(10) == 5
    budget.record_asked(5)
    with pytest.raises(BudgetExceededError):
        budget.record_asked(1)
    for i in range(4):
        budget.record_answer(Answer(i, Choice.FIRST))
    assert not budget.spent
    budget.record_answer(Answer(4, Choice.SKIP))
    assert budget.spent and budget.labelled == 4 and budget.answered == 5
    with pytest.raises(BudgetExceededError):
        budget.record_answer(Answer(5, Choice.FIRST))


def test_run_respects_the_budget_switches_to_the_policy_and_logs_everything(tmp_path):
    config = _short_config()
    trainer = Trainer(config, tmp_path, TeacherFeedback(make_teacher("oracle", seed=0)))
    summary = trainer.run()
    rows = _rows(tmp_path)
    assert list(rows[0]) == METRIC_FIELDS
    assert summary["queries_asked"] == 30 and summary["labels_used"] == 30
    assert max(int(r["queries_asked"]) for r in rows) == 30  # 20 + 10, never more
    switch = summary["budget_switch_env_step"]
    assert switch is not None and 400 <= switch <= 500  # second round at env step 400
    phases = [(int(r["env_step"]), r["phase"]) for r in rows]
    assert all(phase == "policy" for step, phase in phases if step > switch + 100)
    assert any(phase == "plan" for _, phase in phases)
    evals = [r for r in rows if r["eval_success"]]
    assert len(evals) == 2 and all(0.0 <= float(r["reward_accuracy"]) <= 1.0 for r in evals)
    # where the time outside acting went: each part where it happened, and only there
    spent = {p: [float(r[f"{p}_s"]) for r in rows] for p in ("select", "reward_fit", "eval")}
    assert sum(x > 0 for x in spent["select"]) == 2  # the two query rounds
    assert sum(x > 0 for x in spent["reward_fit"]) >= 2
    assert [x > 0 for x in spent["eval"]] == [bool(r["eval_success"]) for r in rows]
    assert any(float(r["checkpoint_s"]) > 0 for r in rows)
    after = summary["after_last_row_s"]  # the last checkpoint is saved after the last row
    assert after["checkpoint"] > 0 and after["eval"] == after["select"] == 0
    assert summary["finished_wall_s"] >= summary["wall_s"] + after["checkpoint"] - 0.1
    assert json.loads((tmp_path / "config.json").read_text())["query"]["budget"] == 30
    assert (tmp_path / "checkpoint" / "agent.pt").exists()
    assert len(trainer.agent.labels) == 30
    assert trainer.agent.tuner.budget_left == 0.0  # every query asked: optimism has faded out


def test_labels_kept_for_after_the_switch_are_asked_while_the_policy_acts(tmp_path):
    config = _short_config(env_steps=1000, budget=40, labels_after_switch=20)
    # those labels train the live heads (`apply_method` makes the same change of the default)
    config = replace(config, optim=replace(config.optim, reward_after_switch="follow"))
    trainer = Trainer(config, tmp_path, TeacherFeedback(make_teacher("oracle", seed=0)))
    summary = trainer.run()
    rows = _rows(tmp_path)
    switch = summary["budget_switch_env_step"]
    # the first round (20 queries, at env step 200) is the planning phase's share
    assert switch is not None and 200 <= switch <= 300
    assert all(int(r["labels_used"]) <= 20 for r in rows if r["phase"] == "plan")
    assert summary["queries_asked"] == 40 and summary["labels_used"] == 40
    # the other 20 come one round after the switch, from the buffer π has been adding to
    after = [int(r["env_step"]) for r in rows if int(r["labels_used"]) > 20]
    assert after and min(after) >= switch + 200
    assert all(r["phase"] == "policy" for r in rows if int(r["labels_used"]) > 20)
    # and their pairs are drawn from π's own transitions, those after the switch
    labels, since = trainer.agent.labels, trainer.state.switch_buffer_size
    assert since == switch // config.run.action_repeat
    late = [i for i, query in enumerate(labels.query_ids) if query >= 20]
    assert len(late) == 20
    assert all(min(labels.first[i], labels.second[i]) >= since for i in late)
    assert any(min(labels.first[i], labels.second[i]) < since for i in range(len(labels)))
    # a checkpoint from before the field gets it back from the switch's env step
    marker = tmp_path / "checkpoint" / "trainer.json"
    saved = json.loads(marker.read_text())
    del saved["state"]["switch_buffer_size"]
    marker.write_text(json.dumps(saved))
    resumed = Trainer(config, tmp_path, TeacherFeedback(make_teacher("oracle", seed=0)), True)
    assert resumed.state.switch_buffer_size == since
    resumed.close()
    assert trainer.agent.tuner.budget_left == 0.0  # optimism faded out at the switch
    for bad, message in (
        ({"query": replace(config.query, labels_after_switch=41)}, "from 0 to the budget"),
        (
            {"optim": replace(config.optim, reward_after_switch="frozen")},
            "--reward-after-switch follow",
        ),
    ):
        with pytest.raises(ConfigError, match=message):
            replace(config, **bad).validate()


def _spy_on_refits(monkeypatch) -> list[int]:
    """The buffer's size (agent steps) at each `refit_frozen_reward`, appended as it runs."""
    from agent.core.agent import UBP2Agent

    refit_at = []
    refit = UBP2Agent.refit_frozen_reward

    def spy(agent, buffer):
        refit_at.append(buffer.size)
        return refit(agent, buffer)

    monkeypatch.setattr(UBP2Agent, "refit_frozen_reward", spy)
    return refit_at


def test_a_refit_reward_is_fitted_at_the_switch_and_every_round_after_and_resumed(
    tmp_path, monkeypatch
):
    refit_at = _spy_on_refits(monkeypatch)
    config = _short_config(env_steps=1000)
    config = replace(
        config,
        run=replace(config.run, keep_checkpoints=True),
        optim=replace(config.optim, reward_after_switch="refit"),
    )
    source = tmp_path / "source"
    summary = Trainer(config, source, TeacherFeedback(make_teacher("oracle", 0))).run()
    repeat, switch = config.run.action_repeat, summary["budget_switch_env_step"]
    steps = [size * repeat for size in refit_at]
    assert steps[0] == switch  # at the switch, then on the rounds' cadence after it
    due = list(range(switch + 200, 1000, 200))
    assert len(steps) == 1 + len(due)
    assert all(d <= step < d + 2 * repeat for d, step in zip(due, steps[1:], strict=True))
    # a resumed (branched) run goes on with the copy and the schedule it saved...
    kept = source / "checkpoints" / "env0000800"
    saved = json.loads((kept / "trainer.json").read_text())["state"]["next_refit_env_step"]
    assert saved is not None and 800 <= saved <= 1000
    refit_at.clear()
    branch(kept, tmp_path / "resumed")
    resumed = Trainer(
        config, tmp_path / "resumed", TeacherFeedback(make_teacher("oracle", 0)), resume=True
    )
    assert refit_at == [] and resumed.state.next_refit_env_step == saved
    assert resumed.agent.frozen_reward is not None
    resumed.close()
    # ...and a checkpoint past the switch without a copy (a 'follow' run's) gets one at once
    weights = torch.load(kept / "agent.pt", weights_only=False)
    weights["frozen_reward"] = None
    torch.save(weights, kept / "agent.pt")
    state = json.loads((kept / "trainer.json").read_text())
    state["state"]["next_refit_env_step"] = None
    (kept / "trainer.json").write_text(json.dumps(state))
    branch(kept, tmp_path / "from_follow")
    follow = Trainer(
        config, tmp_path / "from_follow", TeacherFeedback(make_teacher("oracle", 0)), resume=True
    )
    assert [size * repeat for size in refit_at] == [800]
    assert follow.state.next_refit_env_step == 1000
    follow.close()


@pytest.mark.parametrize("at_switch", ["rounds", "fresh"])
def test_the_live_heads_are_fitted_afresh_once_at_the_switch_only_when_told(
    tmp_path, monkeypatch, at_switch
):
    from agent.core.agent import UBP2Agent

    events = []
    for name in ("train_reward", "refit_live_reward", "refit_frozen_reward"):
        original = getattr(UBP2Agent, name)

        def spy(agent, buffer, *args, _name=name, _original=original, **kwargs):
            events.append((_name, buffer.size))
            return _original(agent, buffer, *args, **kwargs)

        monkeypatch.setattr(UBP2Agent, name, spy)
    config = _short_config(env_steps=800)
    config = replace(
        config,
        optim=replace(config.optim, reward_fit_from="rolling", reward_fit_at_switch=at_switch),
    )
    trainer = Trainer(config, tmp_path, TeacherFeedback(make_teacher("oracle", 0)))
    summary = trainer.run()
    switch = summary["budget_switch_env_step"] // config.run.action_repeat
    names = [name for name, _ in events]
    assert names.count("train_reward") == 2 == trainer.agent.reward_fits  # the two rounds
    if at_switch == "rounds":
        assert "refit_live_reward" not in names
    else:  # after the last round's fit, before the TD target's copy is made from the labels
        at = names.index("refit_live_reward")
        assert names.count("refit_live_reward") == 1 and events[at][1] == switch
        order = ["train_reward", "refit_live_reward", "refit_frozen_reward"]
        assert names[at - 1 : at + 2] == order


def test_a_refit_every_n_rounds_refits_on_that_cadence_and_is_refused_without_a_refit(
    tmp_path, monkeypatch
):
    refit_at = _spy_on_refits(monkeypatch)
    config = _short_config(env_steps=1400)
    config = replace(
        config, optim=replace(config.optim, reward_after_switch="refit_min", refit_every_rounds=2)
    )
    summary = Trainer(config, tmp_path, TeacherFeedback(make_teacher("oracle", 0))).run()
    repeat, switch = config.run.action_repeat, summary["budget_switch_env_step"]
    steps = [size * repeat for size in refit_at]
    due = list(range(switch + 400, 1400, 400))  # every second round's 200 env steps
    assert steps[0] == switch and len(due) >= 2 and len(steps) == 1 + len(due)
    assert all(d <= step < d + 2 * repeat for d, step in zip(due, steps[1:], strict=True))
    for optim, message in (
        (replace(config.optim, refit_every_rounds=0), "whole number of rounds >= 1"),
        (
            replace(config.optim, reward_after_switch="follow", refit_every_rounds=3),
            "with follow nothing is re-fitted",
        ),
    ):
        with pytest.raises(ConfigError, match=message):
            replace(config, optim=optim).validate()


def test_a_run_folder_in_use_by_another_process_is_refused_and_left_as_it_is(
    tmp_path, hold_run_folder
):
    (tmp_path / "metrics.csv").write_text("the other run's rows\n")
    holder = hold_run_folder(tmp_path)
    feedback = TeacherFeedback(make_teacher("oracle", seed=0))
    for resume in (False, True):
        with pytest.raises(
            RunFolderInUseError, match=f"in use by another run \\(pid {holder.pid}\\)"
        ):
            Trainer(_short_config(), tmp_path, feedback, resume=resume)
    assert (tmp_path / "metrics.csv").read_text() == "the other run's rows\n"
    assert not (tmp_path / "config.json").exists()
    holder.kill()  # a run that dies, however it dies, frees its folder
    holder.wait()
    trainer = Trainer(_short_config(env_steps=200), tmp_path, feedback)
    with pytest.raises(RunFolderInUseError):  # and a trainer holds it while it writes
        Trainer(_short_config(), tmp_path, feedback, resume=True)
    trainer.run()
    Trainer(_short_config(env_steps=400), tmp_path, feedback, resume=True).run()  # freed at the end
    assert int(_rows(tmp_path)[-1]["env_step"]) == 400


def test_a_run_whose_folder_is_removed_stops_and_writes_nothing_into_the_new_one(tmp_path):
    # A folder removed under a running trainer takes its lock along; a second run may start
    # there. The first one stops at its next write instead of writing into the second's folder.
    out = tmp_path / "run"
    second: list = []

    def remove_and_start_another(row: dict) -> None:
        if not second:
            shutil.rmtree(out)
            second.append(lock_run_folder(out))  # the second run takes the folder

    feedback = TeacherFeedback(make_teacher("oracle", seed=0))
    trainer = Trainer(_short_config(), out, feedback, progress=remove_and_start_another)
    with pytest.raises(RunFolderGoneError, match="removed or replaced while this run"):
        trainer.run()
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # nothing of the first run's
    assert in_use(out)  # the second run's lock, untouched
    second[0].close()
    assert not in_use(out)  # and the first run's was released when it stopped


def test_a_look_at_a_run_folder_does_not_turn_away_the_run_starting_there(tmp_path):
    # `in_use` (the grid's and `bench status`'s look) takes the lock for a moment; a trainer
    # starting in that moment waits for it instead of refusing the folder
    assert not in_use(tmp_path)
    look = (tmp_path / LOCK_NAME).open("a")
    fcntl.flock(look, fcntl.LOCK_EX | fcntl.LOCK_NB)
    threading.Timer(0.2, look.close).start()
    handle = lock_run_folder(tmp_path)
    assert (tmp_path / LOCK_NAME).read_text() == f"{os.getpid()}\n" and in_use(tmp_path)
    handle.close()
    assert not in_use(tmp_path)


def test_resuming_a_finished_run_leaves_its_files_as_they_were(tmp_path):
    # (a grid resumes every run it is given; its summary keeps the times of the real finish)
    feedback = TeacherFeedback(make_teacher("oracle", seed=0))
    summary = Trainer(_short_config(env_steps=200), tmp_path, feedback).run()
    files = ("summary.json", "metrics.csv", "config.json", "machines.jsonl")
    before = {name: (tmp_path / name).read_bytes() for name in files}
    again = Trainer(_short_config(env_steps=200), tmp_path, feedback, resume=True).run()
    assert again == summary == json.loads(before["summary.json"])
    assert {name: (tmp_path / name).read_bytes() for name in files} == before


def test_resume_continues_without_repeating_or_losing_labels(tmp_path):
    first = Trainer(
        _short_config(env_steps=400), tmp_path, TeacherFeedback(make_teacher("oracle", 0))
    )
    first.run()
    labels_before = list(first.agent.labels.query_ids)
    resumed = Trainer(
        _short_config(env_steps=800),
        tmp_path,
        TeacherFeedback(make_teacher("oracle", 0)),
        resume=True,
    )
    assert resumed.state.env_step == 400
    assert list(resumed.agent.labels.query_ids) == labels_before
    assert resumed.buffer.size == first.buffer.size
    resumed.run()
    steps = [int(r["env_step"]) for r in _rows(tmp_path)]
    assert steps == sorted(steps) and len(steps) == len(set(steps)) and steps[-1] == 800
    ids = resumed.agent.labels.query_ids
    assert len(ids) == len(set(ids)) == 30
    # the folder says what the rest ran under: the new settings, and what changed where
    assert json.loads((tmp_path / "config.json").read_text())["run"]["env_steps"] == 800
    resumed_with = json.loads((tmp_path / "resumed_with.json").read_text())
    assert resumed_with == [{"env_step": 400, "changes": {"run.env_steps": [400, 800]}}]
    # and what each part ran on, since wall clocks compare only on one kind of machine
    machines = json.loads((tmp_path / "summary.json").read_text())["machines"]
    assert [m["from_env_step"] for m in machines] == [0, 400]
    assert machines[0]["cpu"] == cpu_name() and machines[0]["cores"] == os.cpu_count()
    # a start from scratch in the folder forgets the starts before it
    oracle = TeacherFeedback(make_teacher("oracle", 0))
    Trainer(_short_config(env_steps=200), tmp_path, oracle).run()
    machines = json.loads((tmp_path / "summary.json").read_text())["machines"]
    assert [m["from_env_step"] for m in machines] == [0]


def test_a_distilled_reward_run_learns_from_the_labels_and_resumes_its_raw_ensemble(
    tmp_path, monkeypatch
):
    refit_at = _spy_on_refits(monkeypatch)
    config = _short_config(env_steps=400)
    config = replace(config, optim=replace(config.optim, reward_learner="distilled"))
    oracle = TeacherFeedback(make_teacher("oracle", 0))
    first = Trainer(config, tmp_path, oracle)
    first.run()
    raw = {k: v.clone() for k, v in first.agent.raw_reward.state_dict().items()}
    later = replace(config, run=replace(config.run, env_steps=1000))
    resumed = Trainer(later, tmp_path, TeacherFeedback(make_teacher("oracle", 0)), resume=True)
    assert all(torch.equal(raw[k], v) for k, v in resumed.agent.raw_reward.state_dict().items())
    summary = resumed.run()
    assert summary["labels_used"] == 30 and refit_at  # the switch's re-fit came from it too
    agent, buffer = resumed.agent, resumed.buffer
    first_starts, second_starts, targets, _ = agent.labels.arrays()
    length = agent.labels.length
    returns = agent.raw_reward.buffer_segment_returns(
        buffer, np.concatenate([first_starts, second_starts]), length
    ).mean(0)
    ranked = (returns[30:] > returns[:30]).numpy() == (targets == 1.0)
    assert ranked[targets != 0.5].mean() > 0.75  # 10 passes of one batch each; untrained: ~0.5


def test_resume_without_a_checkpoint_says_it_starts_again_from_step_0(tmp_path, caplog):
    """Committed metrics in a fresh checkout have no checkpoint (git-ignored): resuming starts
    over, and says so instead of seeming to go on."""
    oracle = TeacherFeedback(make_teacher("oracle", 0))
    Trainer(_short_config(env_steps=200), tmp_path, oracle).run()
    shutil.rmtree(tmp_path / "checkpoint")
    with caplog.at_level(logging.WARNING, logger="agent.train"):
        again = _resumed(tmp_path, env_steps=200)
    assert again.state.env_step == 0 and _rows(tmp_path) == []
    assert "no checkpoint" in caplog.text and "starting again from env step 0" in caplog.text


def test_a_save_cut_off_between_its_renames_is_resumed_from_not_lost(tmp_path, caplog):
    """A save moves the old checkpoint aside, then renames the new one into place. A kill
    between the two leaves no checkpoint/; the new one, whole in checkpoint.tmp/, is resumed
    from, where taking the folder for one without a checkpoint would start the run again at
    0 and replace its metrics."""
    oracle = TeacherFeedback(make_teacher("oracle", 0))
    Trainer(_short_config(env_steps=400), tmp_path, oracle).run()
    before = _rows(tmp_path)
    shutil.copytree(tmp_path / "checkpoint", tmp_path / "checkpoint.old")  # the one before
    (tmp_path / "checkpoint").rename(tmp_path / "checkpoint.tmp")  # the new one, not in place
    assert has_checkpoint(tmp_path)  # so bench status and the CLI count it too
    with caplog.at_level(logging.WARNING, logger="agent.train"):
        again = _resumed(tmp_path, env_steps=600)
    assert again.state.env_step == 400 and _rows(tmp_path) == before
    assert "cut off before it was renamed" in caplog.text
    again.run()
    assert [int(r["env_step"]) for r in _rows(tmp_path)][-1] == 600
    assert not (tmp_path / "checkpoint.tmp").exists()
    assert not (tmp_path / "checkpoint.old").exists()
    # a start from scratch leaves nothing of the run before it for a later resume to pick up
    (tmp_path / "checkpoint").rename(tmp_path / "checkpoint.tmp")
    Trainer(_short_config(env_steps=200), tmp_path, oracle).close()
    assert not has_checkpoint(tmp_path)


def test_a_stop_asked_for_mid_run_saves_at_that_episode_and_the_resumed_run_matches(tmp_path):
    """Ctrl-C or SIGTERM in training (`agent.stopping`): the run stops after the episode it is
    in, with a checkpoint there, between scheduled checkpoints (400 and 800), and resuming
    ends exactly where a run that never stopped does."""

    def trainer(out: str, resume: bool = False, progress=None) -> Trainer:
        feedback = TeacherFeedback(make_teacher("oracle", 0))
        return Trainer(_short_config(), tmp_path / out, feedback, resume=resume, progress=progress)

    straight = trainer("straight")
    straight.run()

    def ask_to_stop(row):
        if int(row["env_step"]) > 500:
            stopping.request()

    stopped = trainer("stopped", progress=ask_to_stop)
    with pytest.raises(Stopped):
        stopped.run()
    steps = [int(r["env_step"]) for r in _rows(tmp_path / "stopped")]
    assert 500 < steps[-1] < 800 and steps[-2] <= 500  # the episode it was asked in ends
    trainer_json = json.loads((tmp_path / "stopped/checkpoint/trainer.json").read_text())
    assert trainer_json["state"]["env_step"] == steps[-1]
    assert not stopping.stop_requested()  # the request ends with the loop
    resumed = trainer("stopped", resume=True)
    assert resumed.state.env_step == steps[-1]
    resumed.run()
    a, b = straight.agent.state_dict(), resumed.agent.state_dict()
    assert a.keys() == b.keys()
    for key, value in a.items():
        if isinstance(value, dict):
            for name, tensor in value.items():
                if isinstance(tensor, torch.Tensor):
                    assert torch.equal(b[key][name], tensor), (key, name)
    assert b["labels"]["query_ids"] == a["labels"]["query_ids"]
    untimed = [f for f in METRIC_FIELDS if not f.endswith(("_s", "_ms"))]
    assert "value_loss" in untimed and "episode_return" in untimed

    def rows(out):
        return [[r[f] for f in untimed] for r in _rows(tmp_path / out)]

    assert rows("stopped") == rows("straight")


def test_skipping_teacher_spends_budget_without_labels(tmp_path):
    config = _short_config(env_steps=600)
    trainer = Trainer(config, tmp_path, TeacherFeedback(make_teacher("skip", 0, skip_fraction=1e9)))
    summary = trainer.run()
    assert summary["queries_asked"] == 30 and summary["labels_used"] == 0


def test_kept_checkpoints_let_a_new_run_branch_with_other_settings(tmp_path):
    config = _short_config()
    source = tmp_path / "source"
    config = replace(config, run=replace(config.run, keep_checkpoints=True))
    Trainer(config, source, TeacherFeedback(make_teacher("oracle", 0))).run()
    kept = sorted((source / "checkpoints").iterdir())
    assert [k.name for k in kept] == ["env0000400", "env0000800"]
    for folder in kept:  # each holds the metrics up to its own step, no further
        steps = [int(r["env_step"]) for r in _rows(folder)]
        assert steps[-1] == int(folder.name[3:])
    source_rows = _rows(source)

    out = tmp_path / "branch"
    assert branch(kept[0], out) == 400
    fixed = replace(config.bonus, mode="fixed", beta_r=0.0, beta_d=0.0, beta_v=0.0)
    other = replace(config, bonus=fixed)
    branched = Trainer(other, out, TeacherFeedback(make_teacher("oracle", 0)), resume=True)
    assert branched.state.env_step == 400
    assert len(branched.agent.labels) == 30  # both rounds (env steps 200 and 400) were answered
    assert json.loads((out / "config.json").read_text())["bonus"]["mode"] == "fixed"
    assert json.loads((out / "branched_from.json").read_text())["env_step"] == 400
    branched.run()
    rows, before = _rows(out), _rows(kept[0])
    assert rows[: len(before)] == before  # the history up to the branch, as it was
    assert int(rows[-1]["env_step"]) == 800
    assert all(r["beta_r"] == r["beta_d"] == "0" for r in rows[len(before) :])
    assert _rows(source) == source_rows  # the source run is left as it was
    # the branch keeps its own checkpoints on the same schedule, none off it at the resume
    assert [k.name for k in sorted((out / "checkpoints").iterdir())] == ["env0000800"]

    # with another --budget the branch goes on under it, the 30 the checkpoint asked counted:
    # past its switch (at 400), 20 more kept for π are asked in the round at 600
    more = tmp_path / "more"
    branch(kept[0], more)
    bigger = replace(
        config,
        query=replace(config.query, budget=50, labels_after_switch=20),
        optim=replace(config.optim, reward_after_switch="follow"),  # those labels need it
    )
    summary = Trainer(bigger, more, TeacherFeedback(make_teacher("oracle", 0)), resume=True).run()
    assert summary["queries_asked"] == summary["labels_used"] == 50
    switched = json.loads((source / "summary.json").read_text())["budget_switch_env_step"]
    assert summary["budget_switch_env_step"] == switched  # the branch did not plan again
    # and a budget below what the checkpoint has asked is refused
    less = tmp_path / "less"
    branch(kept[0], less)
    smaller = replace(config, query=replace(config.query, budget=20))
    with pytest.raises(ConfigError, match="has asked 30 queries; a budget of 20 is below"):
        Trainer(smaller, less, TeacherFeedback(make_teacher("oracle", 0)), resume=True)


def test_branch_refuses_what_is_not_a_checkpoint_or_an_occupied_folder(tmp_path):
    with pytest.raises(ConfigError, match="not a checkpoint folder"):
        branch(tmp_path, tmp_path / "new")
    config = _short_config(env_steps=400)
    Trainer(config, tmp_path / "a", TeacherFeedback(make_teacher("oracle", 0))).run()
    with pytest.raises(ConfigError, match="already holds a run"):
        branch(tmp_path / "a" / "checkpoint", tmp_path / "a")
    assert branch(tmp_path / "a" / "checkpoint", tmp_path / "b") == 400  # metrics beside it


class _LosingUploads(TeacherFeedback):
    """A remote source that could not store the first round's first five pairs: it never
    answers them and says so in `not_stored`, as `HttpFeedback` does."""

    remote = True

    def __init__(self, teacher):
        super().__init__(teacher)
        self.not_stored: set[int] = set()
        self.retired: list[list[int]] = []

    def submit(self, pairs, buffer):
        lost = [p for p in pairs if p.query_id < 5]
        self.not_stored.update(p.query_id for p in lost)
        super().submit([p for p in pairs if p not in lost], buffer)

    def retire(self, query_ids):
        self.retired.append(list(query_ids))
        return list(query_ids)


def _count_fits(trainer: Trainer) -> list[int]:
    """The number of labels at each reward fit the trainer makes from now on."""
    fitted = []
    fit = trainer.agent.train_reward

    def counting(buffer, **kw):
        fitted.append(len(trainer.agent.labels))
        return fit(buffer, **kw)

    trainer.agent.train_reward = counting
    return fitted


class _Trickling(TeacherFeedback):
    """A remote source whose answers come one per poll, as people's do."""

    remote = True

    def poll(self):
        answers, self._answers = self._answers[:1], self._answers[1:]
        return answers


@pytest.mark.parametrize("refit_after_s, fits", [(1e9, 2), (0.0, 30)])
def test_labels_from_people_are_fitted_a_round_at_a_time(tmp_path, refit_after_s, fits):
    config = _short_config(refit_after_s=refit_after_s)  # rounds of 20, then 10: budget 30
    trainer = Trainer(config, tmp_path, _Trickling(make_teacher("oracle", seed=0)))
    fitted = _count_fits(trainer)
    summary = trainer.run()
    assert summary["labels_used"] == 30 and len(trainer.agent.labels) == 30
    # a round's worth (20) fitted together, the last 10 at the switch; with no time allowed,
    # every label as it comes (what a fit per poll did before)
    assert fitted == ([20, 30] if fits == 2 else list(range(1, 31)))
    assert trainer.state.unfitted_labels == 0


class _AnswersTheLastRoundAtTheEnd(_Trickling):
    """As `_Trickling`, but the second round's answers come only with `finish` (people who
    answered them while the run was ending)."""

    def poll(self):
        if self._answers and self._answers[0].query_id >= 20:
            return []
        return super().poll()

    def finish(self):
        answers, self._answers = self._answers, []
        return answers


def test_labels_that_come_at_the_end_are_fitted_before_the_run_ends(tmp_path):
    config = _short_config(refit_after_s=1e9)
    trainer = Trainer(config, tmp_path, _AnswersTheLastRoundAtTheEnd(make_teacher("oracle", 0)))
    fitted = _count_fits(trainer)
    summary = trainer.run()
    assert summary["labels_used"] == 30 and fitted == [20, 30]
    assert trainer.state.unfitted_labels == 0
    assert summary["after_last_row_s"]["reward_fit"] > 0  # the last fit, after the last row


def test_pairs_the_source_could_not_store_are_withdrawn_at_the_next_round(tmp_path):
    feedback = _LosingUploads(make_teacher("oracle", seed=0))
    config = _short_config(stale_rounds=10, uninformative_fraction=0.0)  # neither rule fires
    trainer = Trainer(config, tmp_path, feedback)
    summary = trainer.run()
    assert feedback.retired[0] == [0, 1, 2, 3, 4]  # at the second round
    # their budget was asked anew and answered: the whole budget labelled, from 35 queries
    assert summary["labels_used"] == 30 and trainer.state.next_query_id == 35
