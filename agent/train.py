"""The training loop: act, store, update, ask, learn from answers, evaluate, checkpoint.

Writes into `out_dir`: `config.json` (resolved settings; a run resumed with other settings, e.g.
a larger `env_steps`, rewrites it and lists each change and the env step it took effect at in
`resumed_with.json`), `metrics.csv` (one row per training
episode; evaluation columns filled when an evaluation ran), `machines.jsonl` (the CPU each start
and resume ran on, from which env step), `summary.json`, and `checkpoint/`
(written at episode ends, atomically; `resume=True` continues from it). With
`run.keep_checkpoints`, every scheduled checkpoint is also kept as `checkpoints/env<step>/`;
`branch()` starts a new run folder from one of them.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from agent.core.agent import UBP2Agent
from agent.core.budget import PreferenceBudget
from agent.core.buffer import ReplayBuffer
from agent.core.config import REFIT_AFTER_SWITCH, AgentConfig, RunConfig
from agent.envs import make_env
from agent.envs.types import PreferenceEnv
from agent.errors import ConfigError
from agent.feedback import FeedbackSource
from agent.machine import describe as describe_machine
from agent.preferences import QueryPair
from agent.runfolder import (
    ASIDE,
    BRANCHING,
    CHECKPOINT,
    CHECKPOINT_FILES,
    MARKER,
    STAGED,
    checkpoint_folder,
)
from agent.runlock import LOCK_NAME, check_held, lock_run_folder
from agent.stopping import Stopped, deferred_stop, stop_requested

log = logging.getLogger(__name__)

METRIC_FIELDS = [
    "env_step",
    "agent_step",
    "episode",
    "phase",
    "episode_return",
    "episode_success",
    "eval_success",
    "eval_return",
    "labels_used",
    "queries_asked",
    "beta_r",
    "beta_d",
    "beta_v",
    "plan_ms",
    "update_ms",
    "reward_accuracy",
    "consistency_loss",
    "value_loss",
    "reward_loss",
    "pi_entropy",
    "wall_s",
]
TIMED_PARTS = ("select", "reward_fit", "eval", "checkpoint")
# Columns PART_s: seconds since the previous row spent outside acting and updating (a row's
# episode, then what follows it: a remote source's round and the checkpoint land in the next row).
METRIC_FIELDS += [f"{part}_s" for part in TIMED_PARTS]
MACHINES = "machines.jsonl"
"""One line per start or resume of the run: its env step and `agent.machine.describe()`."""


@dataclass
class LoopState:
    env_step: int = 0
    agent_step: int = 0
    episode: int = 0
    next_query_id: int = 0
    next_round_env_step: int = 0
    next_eval_env_step: int = 0
    next_checkpoint_env_step: int = 0
    evals: int = 0
    pretrained: bool = False
    planning: bool = True
    switch_env_step: int | None = None
    switch_buffer_size: int | None = None
    """Transitions in the replay buffer at the switch: π's own start from there."""
    wall_s: float = 0.0
    round_first_query: list[int] = field(default_factory=list)
    """The first query id of each round asked (to retire pairs left unanswered too long)."""
    unfitted_labels: int = 0
    """Labels from a remote source added since the reward was last fitted (`_learn_from`)."""
    next_refit_env_step: int | None = None
    """With `reward_after_switch='refit'`: when the TD target's reward is next fitted anew."""


ProgressCallback = Callable[[dict], None]


def build_agent(obs_dim: int, action_dim: int, config: AgentConfig):
    """The learner a method names: UBP2 and its variants, or a model-free baseline."""
    from agent.baselines import BASELINE_METHODS, build_baseline

    if config.method in BASELINE_METHODS:
        return build_baseline(obs_dim, action_dim, config)
    return UBP2Agent(obs_dim, action_dim, config)


def evaluation_plans(state: LoopState, run: RunConfig) -> bool:
    """Whether evaluation episodes plan (UBP2/MBP in the planning phase, past the random seed
    steps) rather than act with π."""
    return state.planning and state.env_step > run.seed_env_steps


def evaluate(
    agent,
    config: AgentConfig,
    state: LoopState,
    goal_seed: int,
    episodes: int,
    sample: bool = False,
) -> tuple[list[bool], list[float]]:
    """Evaluation episodes (success: any step succeeded; the true return) on the goals that
    `goal_seed` draws. They exploit: no optimism bonus, no action noise; UBP2 and MBP plan
    while `state` is in the planning phase (past the random seed steps), then act with π.

    `sample` (a diagnostic) acts with π's sampled actions instead, as training episodes do
    once the budget is spent (the baselines': always), with π's noise drawn from `goal_seed`.
    """
    r = config.run
    planning = evaluation_plans(state, r) and not sample
    if sample:
        torch.manual_seed(goal_seed)
    env = make_env(r.task, goal_seed, r.action_repeat)
    successes, returns = [], []
    try:
        for _ in range(episodes):
            obs = env.reset()
            agent.start_episode()
            success, total = False, 0.0
            while True:
                action = agent.policy_action(obs) if sample else agent.eval_action(obs, planning)
                result = env.step(action)
                success = success or result.oracle.success
                total += result.oracle.true_reward
                obs = result.obs
                if result.truncated:
                    break
            successes.append(success)
            returns.append(total)
    finally:
        env.close()
    return successes, returns


class Trainer:
    def __init__(
        self,
        config: AgentConfig,
        out_dir: Path,
        feedback: FeedbackSource,
        resume: bool = False,
        progress: ProgressCallback | None = None,
    ) -> None:
        self.config = config.validate()
        self.out = Path(out_dir)
        self._lock = lock_run_folder(self.out)  # held while this trainer writes the folder
        try:
            self._setup(feedback, resume, progress)
        except BaseException:
            self.close()
            raise

    def _setup(
        self, feedback: FeedbackSource, resume: bool, progress: ProgressCallback | None
    ) -> None:
        config = self.config
        self.feedback = feedback
        # A remote source (people) is asked at episode ends, with a checkpoint right after,
        # so a resumed run knows every pair it ever put in front of them.
        self._remote = bool(getattr(feedback, "remote", False))
        self.progress = progress
        r = config.run
        torch.set_num_threads(r.threads)
        self.env: PreferenceEnv = make_env(r.task, r.seed, r.action_repeat)
        spec = self.env.spec
        capacity = r.env_steps // r.action_repeat + spec.max_agent_steps + 1
        self.buffer = ReplayBuffer(capacity, spec.obs_dim, spec.action_dim, spec.snapshot_dim)
        self.agent = build_agent(spec.obs_dim, spec.action_dim, config)
        self.budget = PreferenceBudget(config.query.budget)
        self.outstanding: dict[int, QueryPair] = {}
        self.state = LoopState(
            next_round_env_step=max(config.query.first_round_env_step, r.seed_env_steps),
            next_eval_env_step=r.eval_every_env_steps,
            next_checkpoint_env_step=r.checkpoint_every_env_steps,
        )
        self._random = np.random.default_rng(r.seed + 3)
        self._spent = dict.fromkeys(TIMED_PARTS, 0.0)
        self._unfitted_since = time.monotonic()  # of the first label not fitted yet
        found = checkpoint_folder(self.out) if resume else None
        if found is not None:
            if found.name != CHECKPOINT:
                found.rename(self.out / CHECKPOINT)
                log.warning(
                    "the last checkpoint save in %s was cut off before it was renamed into "
                    "place; resuming from the checkpoint it had written",
                    self.out,
                )
            self._load_checkpoint()
            if not (self.out / "config.json").exists():  # a branch: its own settings
                self._write_config()
            elif self.state.env_step < r.env_steps:  # goes on: under the settings given now
                self._record_changed_settings()
        else:
            if resume and (self.out / "metrics.csv").exists():
                log.warning(
                    "no checkpoint in %s to resume from: starting again from env step 0 "
                    "(its metrics.csv is replaced)",
                    self.out,
                )
            self._write_config()
            with (self.out / "metrics.csv").open("w", newline="") as f:
                csv.DictWriter(f, METRIC_FIELDS).writeheader()
            (self.out / MACHINES).unlink(missing_ok=True)  # of a start whose checkpoint is gone
            for name in (CHECKPOINT, STAGED, ASIDE):  # an earlier start's, which a resume
                shutil.rmtree(self.out / name, ignore_errors=True)  # would mix with this one

    def _write_config(self) -> None:
        (self.out / "config.json").write_text(json.dumps(self.config.to_dict(), indent=2))

    def _record_changed_settings(self) -> None:
        """Rewrite config.json when the run resumes with other settings than it holds, and add
        what changed (`{"run.env_steps": [old, new], ...}`) and the env step to
        resumed_with.json, so the folder says what the rest of the run ran under."""
        stored = json.loads((self.out / "config.json").read_text())
        changes = changed_settings(stored, json.loads(json.dumps(self.config.to_dict())))
        if not changes:
            return
        path = self.out / "resumed_with.json"
        history = json.loads(path.read_text()) if path.exists() else []
        history.append({"env_step": self.state.env_step, "changes": changes})
        path.write_text(json.dumps(history, indent=2))
        self._write_config()
        log.info("resumed at env step %d with other settings: %s", self.state.env_step, changes)

    def close(self) -> None:
        """Release the run folder (`run()` does at its end, however it ends)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    # --- the loop -----------------------------------------------------------------------
    def run(self) -> dict:
        if self._lock is None:
            self._lock = lock_run_folder(self.out)
        try:
            return self._run()
        finally:
            self.close()

    def _run(self) -> dict:
        r, s = self.config.run, self.state
        done = self.out / "summary.json"
        if s.env_step >= r.env_steps and done.exists():  # resumed when already finished
            return json.loads(done.read_text())
        with (self.out / MACHINES).open("a") as f:  # wall clocks compare on one machine only
            f.write(json.dumps({"from_env_step": s.env_step, **describe_machine()}) + "\n")
        started = time.perf_counter() - s.wall_s
        # A scripted teacher's run stops at an episode end when asked (Ctrl-C, SIGTERM): it
        # may be hours from its last scheduled checkpoint. A run taught through the service
        # stops at once, as the service it would wait on may be stopping too; it checkpoints
        # after every round it asks anyway.
        with contextlib.nullcontext() if self._remote else deferred_stop():
            self._loop(started)
        return self._finish(started)

    def _loop(self, started: float) -> None:
        """Episodes until the run's env steps, with evaluations, metrics rows, query rounds and
        checkpoints on their schedules; after the episode in which a stop was asked for
        (`agent.stopping`), a checkpoint there and `Stopped`."""
        r, s = self.config.run, self.state
        while s.env_step < r.env_steps:
            row = self._episode()
            s.wall_s = time.perf_counter() - started
            if s.env_step >= s.next_eval_env_step or s.env_step >= r.env_steps:
                with self._timed("eval"):
                    row.update(self._evaluate())
                s.next_eval_env_step += r.eval_every_env_steps
            row["wall_s"] = round(s.wall_s, 1)
            for part in TIMED_PARTS:
                row[f"{part}_s"] = f"{self._spent[part]:.2f}"
                self._spent[part] = 0.0
            self._write_row(row)
            if self.progress:
                self.progress(row)
            if hasattr(self.feedback, "report"):
                self.feedback.report(row)
            asked = self._remote and self._ask_and_learn(select=True)
            scheduled = s.env_step >= s.next_checkpoint_env_step or s.env_step >= r.env_steps
            if s.env_step >= s.next_checkpoint_env_step:  # before saving, so a resumed run
                s.next_checkpoint_env_step += r.checkpoint_every_env_steps  # does not save again
            if asked or scheduled:
                with self._timed("checkpoint"):
                    self._save_checkpoint()
                    if scheduled and r.keep_checkpoints:
                        self._keep_checkpoint()
            if stop_requested() and s.env_step < r.env_steps:
                if not (asked or scheduled):
                    self._save_checkpoint()
                log.warning("stopped at env step %d; --resume goes on from here", s.env_step)
                raise Stopped

    def _finish(self, started: float) -> dict:
        if hasattr(self.feedback, "finish"):
            self._learn_from(self.feedback.finish(), final=True)
            with self._timed("checkpoint"):
                self._save_checkpoint()
        self._check_folder()
        summary = self._summary(time.perf_counter() - started)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def _episode(self) -> dict:
        r, s, agent = self.config.run, self.state, self.agent
        env = self.env
        obs = env.reset()
        context = env.context
        agent.start_episode()
        true_return, success = 0.0, False
        plan_ms, update_ms, losses = [], [], []
        while True:
            if s.env_step < r.seed_env_steps:
                action = self._random.uniform(-1.0, 1.0, size=env.spec.action_dim)
            elif s.planning:
                t0 = time.perf_counter()
                action = agent.plan(obs)
                plan_ms.append((time.perf_counter() - t0) * 1000)
            else:
                action = agent.policy_action(obs)
            result = env.step(action)
            self.buffer.add(obs, action, result, s.episode, context)
            s.env_step += result.env_steps
            s.agent_step += 1
            true_return += result.oracle.true_reward
            success = success or result.oracle.success
            if s.env_step >= r.seed_env_steps:
                updates = r.updates_per_agent_step
                if not s.pretrained:
                    if r.seed_pretraining:
                        updates = s.agent_step  # one pass of updates over the random data
                    s.pretrained = True
                for _ in range(updates):
                    t0 = time.perf_counter()
                    losses.append(agent.update(self.buffer))
                    update_ms.append((time.perf_counter() - t0) * 1000)
            self._ask_and_learn(select=not self._remote)
            self._refit_if_due()
            obs = result.obs
            if result.truncated or s.env_step >= r.env_steps:
                break
        s.episode += 1
        betas = agent.betas
        row = {
            "env_step": s.env_step,
            "agent_step": s.agent_step,
            "episode": s.episode,
            "phase": "seed"
            if s.env_step <= r.seed_env_steps
            else ("plan" if s.planning else "policy"),
            "episode_return": round(true_return, 3),
            "episode_success": int(success),
            "labels_used": self.budget.labelled,
            "queries_asked": self.budget.asked,
            "beta_r": f"{betas.r:.4g}",
            "beta_d": f"{betas.d:.4g}",
            "beta_v": f"{betas.v:.4g}",
            "plan_ms": f"{np.mean(plan_ms):.1f}" if plan_ms else "",
            "update_ms": f"{np.mean(update_ms):.1f}" if update_ms else "",
        }
        for key in METRIC_FIELDS:
            values = [m[key] for m in losses if key in m]
            if values:
                row[key] = f"{np.mean(values):.4g}"
        return row

    def _ask_and_learn(self, select: bool = True) -> bool:
        """Poll for answers and learn from them; when `select` and a round is due, ask the
        next round of queries. Returns whether queries were asked."""
        s, q = self.state, self.config.query
        asked = False
        # The planning phase asks all but `labels_after_switch` of the budget; the policy phase
        # asks those (with none kept, no round comes due after the switch).
        planning_share = self._planning_share()
        phase_left = planning_share - self.budget.asked if s.planning else self.budget.remaining
        due = (s.planning or q.labels_after_switch > 0) and (
            s.next_round_env_step <= s.env_step < self.config.run.env_steps
        )
        if select and due:
            self._retire_stale()
        if select and due and phase_left > 0:
            count = self.budget.grant(min(q.queries_per_round, phase_left))
            since = self._query_pool_start()
            if count and len(self.buffer.valid_starts(q.segment_length)) > 0:
                with self._timed("select"):
                    pairs = self.agent.select_queries(self.buffer, count, s.next_query_id, since)
                s.round_first_query.append(s.next_query_id)
                s.next_query_id += len(pairs)
                self.budget.record_asked(len(pairs))
                self._tell_budget()
                self.outstanding.update({p.query_id: p for p in pairs})
                self.feedback.submit(pairs, self.buffer)
                asked = bool(pairs)
                log.info("asked %d queries at env step %d", len(pairs), s.env_step)
        if select and due:
            s.next_round_env_step += q.round_every_env_steps
        self._learn_from(self.feedback.poll())
        if s.planning and self.budget.answered_up_to(planning_share):
            self._fit_pending()  # the frozen copy and the policy phase see every label
            if self.config.optim.reward_fit_at_switch == "fresh":
                self._refit_live_reward()
            s.planning = False
            s.switch_env_step = s.env_step
            s.switch_buffer_size = self.buffer.size
            self._freeze_reward()
            if q.labels_after_switch:
                s.next_round_env_step = s.env_step + q.round_every_env_steps
                log.info(
                    "planning share of the budget spent at env step %d: acting with the policy, "
                    "%d queries left for it",
                    s.env_step,
                    self.budget.remaining,
                )
            else:
                log.info(
                    "preference budget spent at env step %d: acting with the policy", s.env_step
                )
        return asked

    def _refit_live_reward(self) -> None:
        with self._timed("reward_fit"):
            metrics = self.agent.refit_live_reward(self.buffer)
        log.info(
            "live reward heads re-fitted afresh at the switch, env step %d: %s",
            self.state.env_step,
            metrics,
        )

    def _freeze_reward(self) -> None:
        if not hasattr(self.agent, "freeze_reward"):  # the baselines' reward is on (s, a)
            return
        self.agent.freeze_reward()
        s = self.state
        if self.config.optim.reward_after_switch in REFIT_AFTER_SWITCH:
            if self.agent.frozen_reward is None:  # not one resumed with the checkpoint
                self._refit_frozen_reward()
            if s.next_refit_env_step is None:
                s.next_refit_env_step = s.env_step + self._refit_every_env_steps

    @property
    def _refit_every_env_steps(self) -> int:
        return self.config.query.round_every_env_steps * self.config.optim.refit_every_rounds

    def _refit_if_due(self) -> None:
        """With `reward_after_switch='refit'`, past the switch: the TD target's reward fitted
        anew on the current encoder every `refit_every_rounds` rounds' env steps."""
        s = self.state
        due = s.next_refit_env_step is not None and s.env_step >= s.next_refit_env_step
        if due and not s.planning and s.env_step < self.config.run.env_steps:
            self._refit_frozen_reward()
            s.next_refit_env_step += self._refit_every_env_steps

    def _refit_frozen_reward(self) -> None:
        with self._timed("reward_fit"):
            metrics = self.agent.refit_frozen_reward(self.buffer)
        log.info(
            "TD reward re-fitted on fresh heads at env step %d: %s", self.state.env_step, metrics
        )

    def _query_pool_start(self) -> int:
        """The first buffer transition a round draws its pairs from: 0 while planning; after
        the switch (labels kept for π) π's own transitions, so those labels rank the states π
        reaches, which the planning phase's labels may never have (docs/benchmarks.md, Session
        29). The whole buffer while π has fewer than two segments of its own."""
        s, length = self.state, self.config.query.segment_length
        if s.planning or s.switch_buffer_size is None:
            return 0
        return (
            s.switch_buffer_size
            if len(self.buffer.valid_starts(length, s.switch_buffer_size)) >= 2
            else 0
        )

    def _planning_share(self) -> int:
        """The queries the planning phase asks: the budget less those kept for π."""
        return self.budget.total - self.config.query.labels_after_switch

    def _tell_budget(self) -> None:
        """The planning phase's share of the budget not yet asked, as a fraction of that share
        (the whole budget unless `labels_after_switch`): optimism and novelty fade with it and
        are 0 once the planner stops."""
        share = self._planning_share()
        left = max(0, share - self.budget.asked) if self.state.planning else 0
        self.agent.set_budget_left(left / share if share > 0 else 0.0)

    def _learn_from(self, answers, final: bool = False) -> None:
        """Add the answers to the labels and re-fit the reward. In process a round's answers
        arrive together and are fitted at once. From people they trickle in, one per poll, and
        a fit per label would keep the agent fitting instead of acting (a fit passes over every
        label), so they are fitted once `refit_labels` have come in, or `refit_after_s` after
        the first of them, or at the budget switch, or at the end (`final`); until then the
        joint updates already learn from them."""
        s, q = self.state, self.config.query
        for answer in answers:
            pair = self.outstanding.pop(answer.query_id, None)
            if pair is None:
                log.warning("ignoring an answer to unknown query %d", answer.query_id)
                continue
            self.budget.record_answer(answer)
            if self.agent.labels.add(pair, answer) and self._remote:
                if s.unfitted_labels == 0:
                    self._unfitted_since = time.monotonic()
                s.unfitted_labels += 1
        if not self._remote:
            if answers:
                self._fit_reward()
            return
        due = s.unfitted_labels >= (q.refit_labels or q.queries_per_round) or (
            s.unfitted_labels > 0 and time.monotonic() - self._unfitted_since >= q.refit_after_s
        )
        if due or final:
            self._fit_pending()

    def _fit_pending(self) -> None:
        """Fit the labels from a remote source not fitted yet, if any."""
        if self.state.unfitted_labels > 0:
            self._fit_reward()

    def _fit_reward(self) -> None:
        with self._timed("reward_fit"):
            metrics = self.agent.train_reward(self.buffer)
        log.info("reward model: %s, %d labels", metrics, len(self.agent.labels))
        self.state.unfitted_labels = 0

    def _retire_stale(self) -> None:
        """Withdraw queries a remote source (people) has not answered that are no longer worth
        asking: those still open after `stale_rounds` further rounds came due (skipped, or
        behind newer ones), those the reward model has made uninformative (its members'
        disagreement fell below `uninformative_fraction` of what it was when asked), and those
        the source could not put in front of people (`not_stored`: an upload that failed, or
        two identical clips). Their budget is asked anew."""
        s, q = self.state, self.config.query
        if not hasattr(self.feedback, "retire") or not self.outstanding:
            return
        cutoff = (
            s.round_first_query[-q.stale_rounds]
            if len(s.round_first_query) >= q.stale_rounds
            else -1
        )
        open_pairs = list(self.outstanding.values())
        now = self.agent.pair_disagreement(self.buffer, open_pairs)
        not_stored = getattr(self.feedback, "not_stored", set())
        stale = sorted(
            p.query_id
            for p, spread in zip(open_pairs, now, strict=True)
            if p.query_id < cutoff
            or p.query_id in not_stored
            or (p.uncertainty > 0 and spread < q.uninformative_fraction * p.uncertainty)
        )
        if not stale:
            return
        withdrawn = self.feedback.retire(stale)
        for qid in withdrawn:
            self.outstanding.pop(qid, None)
        self.budget.record_withdrawn(len(withdrawn))
        self._tell_budget()
        log.info("withdrew %d unanswered queries (stale or uninformative)", len(withdrawn))

    # --- evaluation ---------------------------------------------------------------------
    def _evaluate(self) -> dict:
        r, s = self.config.run, self.state
        successes, returns = evaluate(
            self.agent, self.config, s, r.seed + 10_000 + s.evals, r.eval_episodes
        )
        s.evals += 1
        return {
            "eval_success": f"{np.mean(successes):.3f}",
            "eval_return": f"{np.mean(returns):.2f}",
            "reward_accuracy": f"{self._reward_accuracy():.4f}",
        }

    def _reward_accuracy(self) -> float:
        """Agreement with the true reward on random buffer pairs never shown to the teacher."""
        r, length = self.config.run, self.config.query.segment_length
        rng = np.random.default_rng(r.seed + 99 + self.state.evals)
        first, second = self.buffer.sample_pairs(r.accuracy_pairs, length, rng)
        if len(first) == 0:  # fewer than two segments fit yet
            return math.nan
        asked = set(zip(self.agent.labels.first, self.agent.labels.second, strict=True))
        keep = np.array(
            [
                (a, b) not in asked and (b, a) not in asked
                for a, b in zip(first, second, strict=True)
            ]
        )
        return self.agent.reward_accuracy(self.buffer, first[keep], second[keep], length)

    @contextlib.contextmanager
    def _timed(self, part: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self._spent[part] += time.perf_counter() - start

    # --- files --------------------------------------------------------------------------
    def _check_folder(self) -> None:
        """Before each write: the folder is still the one this trainer locked (`runlock`)."""
        if self._lock is not None:
            check_held(self._lock, self.out)

    def _write_row(self, row: dict) -> None:
        self._check_folder()
        with (self.out / "metrics.csv").open("a", newline="") as f:
            csv.DictWriter(f, METRIC_FIELDS, extrasaction="ignore").writerow(row)

    def _summary(self, finished_wall_s: float) -> dict:
        """The run's totals. `wall_s` is the clock at the last metrics row, as in the CSV;
        `finished_wall_s` adds what came after it (the last checkpoint, and a remote run's
        last fit), and `after_last_row_s` says which part that time went to."""
        rows = list(csv.DictReader((self.out / "metrics.csv").open()))
        evals = [row for row in rows if row["eval_success"]]
        return {
            "method": self.config.method,
            "task": self.config.run.task,
            "seed": self.config.run.seed,
            "env_steps": self.state.env_step,
            "budget_switch_env_step": self.state.switch_env_step,
            "labels_used": self.budget.labelled,
            "queries_asked": self.budget.asked,
            "final_eval_success": float(evals[-1]["eval_success"]) if evals else None,
            "final_reward_accuracy": float(evals[-1]["reward_accuracy"]) if evals else None,
            "wall_s": round(self.state.wall_s, 1),
            "finished_wall_s": round(finished_wall_s, 1),
            "after_last_row_s": {part: round(self._spent[part], 2) for part in TIMED_PARTS},
            "machines": [json.loads(line) for line in (self.out / MACHINES).open()],
        }

    def _save_checkpoint(self) -> None:
        self._check_folder()
        tmp = self.out / STAGED
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        torch.save(self.agent.state_dict(), tmp / "agent.pt")
        self.buffer.save(tmp / "buffer.npz")
        trainer = {
            "state": vars(self.state),
            "budget": self.budget.state_dict(),
            "outstanding": {str(k): _pair_to_json(p) for k, p in self.outstanding.items()},
            "random": self._random.bit_generator.state,
            "feedback": self.feedback.state_dict()
            if hasattr(self.feedback, "state_dict")
            else None,
        }
        (tmp / MARKER).write_text(json.dumps(trainer))
        final = self.out / CHECKPOINT
        old = self.out / ASIDE
        shutil.rmtree(old, ignore_errors=True)
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
        log.info("checkpoint at env step %d", self.state.env_step)

    def _keep_checkpoint(self) -> None:
        kept = self.out / "checkpoints" / f"env{self.state.env_step:07d}"
        shutil.rmtree(kept, ignore_errors=True)
        shutil.copytree(self.out / CHECKPOINT, kept)
        shutil.copy2(self.out / "metrics.csv", kept / "metrics.csv")

    def _load_checkpoint(self) -> None:
        folder = self.out / CHECKPOINT
        trainer = json.loads((folder / MARKER).read_text())
        self.state = LoopState(**trainer["state"])
        self.budget = PreferenceBudget(**trainer["budget"])
        # A run resumed or branched with another --budget goes on under it, as under the other
        # settings given now; one the checkpoint has already asked past cannot.
        total = self.config.query.budget
        if total < self.budget.asked:
            raise ConfigError(
                f"the checkpoint has asked {self.budget.asked} queries; a budget of {total} "
                "is below that"
            )
        self.budget.total = total
        self.outstanding = {int(k): _pair_from_json(v) for k, v in trainer["outstanding"].items()}
        self._random.bit_generator.state = trainer["random"]
        if trainer["feedback"] is not None and hasattr(self.feedback, "load_state_dict"):
            self.feedback.load_state_dict(trainer["feedback"])
        self.agent.load_state_dict(torch.load(folder / "agent.pt", weights_only=False))
        self.buffer.load(folder / "buffer.npz")
        if self.state.switch_env_step is not None and self.state.switch_buffer_size is None:
            # A checkpoint from before the field: one transition per agent step, so the buffer
            # held the switch's agent step's worth (its env step over the action repeat).
            self.state.switch_buffer_size = min(
                self.buffer.size, self.state.switch_env_step // self.config.run.action_repeat
            )
        self._tell_budget()
        if not self.state.planning:  # a checkpoint past the switch from before the frozen copy
            self._freeze_reward()
        for _ in range(self.state.episode):  # replay the goal sequence to where it stopped
            self.env.reset()
        if hasattr(self.feedback, "resubmit"):
            self.feedback.resubmit(list(self.outstanding.values()), self.buffer)
        self._truncate_metrics(self.state.env_step)
        log.info("resumed at env step %d", self.state.env_step)

    def _truncate_metrics(self, env_step: int) -> None:
        path = self.out / "metrics.csv"
        rows = [row for row in csv.DictReader(path.open()) if int(row["env_step"]) <= env_step]
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, METRIC_FIELDS)
            writer.writeheader()
            writer.writerows(rows)


def branch(checkpoint: Path, out: Path) -> int:
    """Make `out` a new run that continues from `checkpoint` (a run's `checkpoint/` or one kept
    under `checkpoints/`): the agent, buffer, labels and metrics up to that step are copied, and
    the trainer then resumes there with its own settings (e.g. an ablation). Returns the step."""
    checkpoint, out = Path(checkpoint), Path(out)
    missing = [name for name in CHECKPOINT_FILES if not (checkpoint / name).exists()]
    if missing:
        raise ConfigError(f"{checkpoint} is not a checkpoint folder (no {', '.join(missing)})")
    metrics = checkpoint / "metrics.csv"
    if not metrics.exists():
        metrics = checkpoint.parent / "metrics.csv"
    if not metrics.exists():
        raise ConfigError(f"no metrics.csv in {checkpoint} or beside it")
    if (out / CHECKPOINT).exists() or (out / "metrics.csv").exists():
        raise ConfigError(f"{out} already holds a run; branch into a new folder")
    out.mkdir(parents=True, exist_ok=True)
    env_step = json.loads((checkpoint / MARKER).read_text())["state"]["env_step"]
    note = {"checkpoint": str(checkpoint.resolve()), "env_step": env_step}
    (out / "branched_from.json").write_text(json.dumps(note, indent=2))
    shutil.copy2(metrics, out / "metrics.csv")
    staged = out / BRANCHING  # renamed whole: a copy cut short is never resumed from
    shutil.rmtree(staged, ignore_errors=True)
    shutil.copytree(checkpoint, staged, ignore=shutil.ignore_patterns("metrics.csv"))
    staged.rename(out / CHECKPOINT)
    return env_step


def changed_settings(old: dict, new: dict, prefix: str = "") -> dict[str, list]:
    """The settings that differ between two config dicts, as {"section.name": [old, new]}
    (a setting one of them lacks is None there)."""
    changes: dict[str, list] = {}
    for key in sorted(old.keys() | new.keys()):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            changes.update(changed_settings(a, b, f"{prefix}{key}."))
        elif a != b:
            changes[f"{prefix}{key}"] = [a, b]
    return changes


def unbranch(out: Path) -> None:
    """Remove what `branch` (and a trainer that could not load it) put in `out`."""
    out = Path(out)
    for name in (CHECKPOINT, BRANCHING):
        shutil.rmtree(out / name, ignore_errors=True)
    for name in ("metrics.csv", "branched_from.json", "config.json", LOCK_NAME):
        (out / name).unlink(missing_ok=True)


def _pair_to_json(pair: QueryPair) -> dict:
    return {
        "query_id": pair.query_id,
        "first": pair.first.start,
        "second": pair.second.start,
        "length": pair.first.length,
        "score": pair.score,
        "uncertainty": pair.uncertainty,
    }


def _pair_from_json(data: dict) -> QueryPair:
    from agent.preferences import Segment

    return QueryPair(
        query_id=data["query_id"],
        first=Segment(data["first"], data["length"]),
        second=Segment(data["second"], data["length"]),
        score=data["score"],
        uncertainty=data["uncertainty"],
    )
