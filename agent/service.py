"""The agent's side of the labeling service: the only module of `agent/` that knows URLs.

- `ServiceClient`: HTTP with retries and backoff; 4xx answers raise `ServiceError` at once.
- `HttpFeedback`: the `FeedbackSource` that puts the agent's queries in front of people. It
  renders and uploads clips in separate worker processes (each with its own renderer), creates
  the pairs (never one whose two clips are identical), long-polls the label feed in a
  background thread and never blocks the training loop. Pair keys are the agent's query ids
  (`q<id>`), so uploads are idempotent and a resumed agent recognises its pairs and their
  labels.
- `run_teacher`: a B-Pref scripted teacher that signs in as an ordinary annotator account with
  the teacher role, reads the hidden true returns and answers through the same HTTP path as a
  person.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import queue
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import httpx
import numpy as np

from agent.core.buffer import ReplayBuffer
from agent.envs.types import EpisodeContext
from agent.preferences import Answer, Choice, OracleSegments, QueryPair
from agent.render import RenderConfig
from agent.teachers import ScriptedTeacher

log = logging.getLogger(__name__)

_RETRY_STATUS = {429, 500, 502, 503, 504}
_CHOICE_OF_PREFERENCE = {
    "a": Choice.FIRST,
    "b": Choice.SECOND,
    "equal": Choice.EQUAL,
    "skip": Choice.SKIP,
}


class ServiceError(Exception):
    """The service refused a request (4xx), or stayed unreachable past the retry limit."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


class IdenticalClipsError(Exception):
    """The two segments of a pair rendered to the same frames (e.g. a robot at rest at the same
    pose): a person could only answer "equal", so the pair is not uploaded."""


class ServiceClient:
    """Calls the service; retries connection errors and 5xx with exponential backoff (0.25 s
    doubling to 8 s) for up to `max_wait` seconds, so a restart of the service is ridden out."""

    def __init__(self, server: str, token: str, *, timeout: float = 30.0, max_wait: float = 300.0):
        self.server = server.rstrip("/")
        self.max_wait = max_wait
        self._http = httpx.Client(
            base_url=self.server,
            headers={"Authorization": f"Bearer {token}"},
            timeout=timeout,
        )

    def call(self, method: str, path: str, *, timeout: float | None = None, **kwargs):
        deadline = time.monotonic() + self.max_wait
        pause = 0.25
        while True:
            try:
                extra = {} if timeout is None else {"timeout": timeout}
                response = self._http.request(method, path, **kwargs, **extra)
            except httpx.TransportError as exc:
                problem = f"{exc.__class__.__name__}: {exc}"
            else:
                if response.status_code < 400:
                    return response.json() if response.content else None
                if response.status_code not in _RETRY_STATUS:
                    try:
                        detail = response.json().get("detail", response.text)
                    except ValueError:
                        detail = response.text
                    raise ServiceError(
                        f"{method} {path}: {response.status_code} {detail}", response.status_code
                    )
                problem = f"HTTP {response.status_code}"
            if time.monotonic() + pause > deadline:
                raise ServiceError(f"{method} {path}: the service is unreachable ({problem})")
            log.info("%s %s failed (%s); retrying in %.2f s", method, path, problem, pause)
            time.sleep(pause)
            pause = min(pause * 2, 8.0)

    def close(self) -> None:
        self._http.close()


# --- rendering and uploading, in worker processes -------------------------------------------


@dataclass
class SegmentJob:
    """One segment, with everything a renderer in another process needs."""

    snapshots: np.ndarray
    context: EpisodeContext
    env_step_start: int
    env_step_end: int
    rewards: np.ndarray
    success: bool


@dataclass
class PairJob:
    key: str
    score: float
    uncertainty: float
    round: int
    first: SegmentJob
    second: SegmentJob
    created: float


def _segment_job(buffer: ReplayBuffer, segment, action_repeat: int) -> SegmentJob:
    idx = segment.indices()
    episode = int(buffer.episode[segment.start])
    return SegmentJob(
        snapshots=buffer.snapshots[idx].copy(),
        context=buffer.contexts[episode],
        env_step_start=int(segment.start * action_repeat),
        env_step_end=int((segment.start + segment.length) * action_repeat),
        rewards=buffer.oracle_rewards(segment),
        success=buffer.oracle_success(segment),
    )


def _render_worker(server, token, experiment_id, task, seed, render, jobs, results) -> None:
    """Worker process: render both clips of each pair, upload them, create the pair."""
    from agent.render import encode_clip, make_renderer

    config = RenderConfig(**render)
    renderer = make_renderer(task, config)
    client = ServiceClient(server, token)
    base = f"/api/agent/experiments/{experiment_id}"
    with tempfile.TemporaryDirectory(prefix="ubp2-clips-") as tmp:
        while (job := jobs.get()) is not None:
            try:
                segments = (job.first, job.second)
                frames = [renderer.render(seg.context, seg.snapshots) for seg in segments]
                # compared as pixels, not as files: H.264 bytes are not stable across encodes
                if np.array_equal(frames[0], frames[1]):
                    raise IdenticalClipsError(
                        "both segments render to the same frames; not asked (withdrawn at the "
                        "next round)"
                    )
                infos = [
                    encode_clip(f, Path(tmp) / f"{job.key}-{i}{config.suffix}", config)
                    for i, f in enumerate(frames)
                ]
                clip_ids = []
                for seg, info in zip(segments, infos, strict=True):
                    meta = dict(
                        sha256=info.sha256,
                        duration_s=info.duration_s,
                        frame_count=info.frame_count,
                        fps=info.fps,
                        width=info.width,
                        height=info.height,
                        codec=info.codec,
                        task=task,
                        seed=seed,
                        env_step_start=seg.env_step_start,
                        env_step_end=seg.env_step_end,
                        camera=config.camera_for(task),
                        true_return=float(seg.rewards.sum()),
                        success=seg.success,
                        rewards=[float(r) for r in seg.rewards],
                    )
                    data = info.path.read_bytes()
                    info.path.unlink()
                    clip = client.call(
                        "POST",
                        f"{base}/clips",
                        data={"meta": json.dumps(meta)},
                        files={"file": (info.path.name, data, "application/octet-stream")},
                    )
                    clip_ids.append(clip["id"])
                client.call(
                    "POST",
                    f"{base}/pairs",
                    json={
                        "pairs": [
                            dict(
                                key=job.key,
                                clip_a=clip_ids[0],
                                clip_b=clip_ids[1],
                                score=job.score,
                                uncertainty=job.uncertainty,
                                round=job.round,
                            )
                        ]
                    },
                )
                results.put((job.key, None, time.time() - job.created))
            except Exception as exc:  # reported to the agent, which logs it
                results.put(
                    (job.key, f"{exc.__class__.__name__}: {exc}", time.time() - job.created)
                )
    renderer.close()
    client.close()


# --- the feedback source --------------------------------------------------------------------


def pair_key(query_id: int) -> str:
    return f"q{query_id}"


def query_id_of(key: str) -> int | None:
    return int(key[1:]) if key.startswith("q") and key[1:].isdigit() else None


class HttpFeedback:
    """The labeling service as a `FeedbackSource` (see the module docstring)."""

    remote = True
    """The trainer asks at episode ends and checkpoints right after, so a resumed agent knows
    every pair it ever put in front of people."""

    def __init__(
        self,
        client: ServiceClient,
        token: str,
        experiment: dict,
        *,
        render: RenderConfig,
        action_repeat: int,
        seed: int,
        workers: int = 1,
        poll_wait: float = 10.0,
        log_path: Path | None = None,
    ) -> None:
        self.client = client
        self._token = token
        self.experiment = client.call("POST", "/api/agent/experiments", json=experiment)
        self.experiment_id = self.experiment["id"]
        self._base = f"/api/agent/experiments/{self.experiment_id}"
        self._task = experiment["task"]
        self._render = render
        self._action_repeat = action_repeat
        self._seed = seed
        self._workers_wanted = max(1, workers)
        self._poll_wait = poll_wait
        self._log_path = log_path
        self._round = 0
        self._lock = threading.Lock()
        self._inbox: list[tuple[int, Answer, dict]] = []
        self._inbox_cursor = 0
        self._fetch_cursor = 0
        self.cursor = 0
        """Feed cursor of the last answer handed to the trainer (checkpointed)."""
        self.applied: list[int] = []
        """Ids of the labels handed to the trainer, in order (checkpointed with it)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._metrics: queue.Queue = queue.Queue()
        self._workers: list = []
        self._jobs = None
        self._results = None
        self.upload_seconds: list[float] = []
        """Per pair: from `submit` to the pair being visible to annotators."""
        self.upload_errors: list[str] = []
        self.not_stored: set[int] = set()
        """Query ids whose upload failed: the trainer withdraws them at its next round."""

    # -- lifecycle
    def _start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._ingest, name="label-feed", daemon=True)
        self._thread.start()
        threading.Thread(target=self._post_metrics, name="metrics", daemon=True).start()

    def _start_workers(self) -> None:
        if self._workers:
            return
        ctx = mp.get_context("spawn")  # each worker gets its own GL context and renderer
        self._jobs, self._results = ctx.Queue(), ctx.Queue()
        for _ in range(self._workers_wanted):
            proc = ctx.Process(
                target=_render_worker,
                args=(
                    self.client.server,
                    self._token,
                    self.experiment_id,
                    self._task,
                    self._seed,
                    asdict(self._render),
                    self._jobs,
                    self._results,
                ),
                daemon=True,
            )
            proc.start()
            self._workers.append(proc)

    def _stop_workers(self, timeout: float) -> None:
        """Let the render workers finish every pair queued so far, then stop them (a worker
        still busy after `timeout` seconds is terminated)."""
        if self._jobs is None:
            return
        for _ in self._workers:
            self._jobs.put(None)  # after the queued jobs: each worker ends when it reaches one
        deadline = time.monotonic() + timeout
        for proc in self._workers:
            proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.terminate()
        self._drain_results()
        self._workers, self._jobs = [], None

    def close(self) -> None:
        self._stop.set()
        self._stop_workers(timeout=30)
        self._metrics.put(None)
        if self._thread is not None:
            self._thread.join(timeout=self._poll_wait + 15)
        if self._log_path is not None:
            used = self._log_path.with_name("labels_applied.json")
            used.write_text(
                json.dumps({"experiment_id": self.experiment_id, "labels": self.applied})
            )
        self.client.close()

    # -- FeedbackSource
    def submit(self, pairs: Sequence[QueryPair], buffer: ReplayBuffer) -> None:
        if not pairs:
            return
        self._start()
        self._start_workers()
        self._round += 1
        now = time.time()
        for pair in pairs:
            self._jobs.put(
                PairJob(
                    key=pair_key(pair.query_id),
                    score=float(pair.score),
                    uncertainty=float(pair.uncertainty),
                    round=self._round,
                    first=_segment_job(buffer, pair.first, self._action_repeat),
                    second=_segment_job(buffer, pair.second, self._action_repeat),
                    created=now,
                )
            )

    def poll(self) -> list[Answer]:
        self._start()
        self._drain_results()
        with self._lock:
            batch, self._inbox = self._inbox, []
            cursor = self._inbox_cursor
        self.cursor = max(self.cursor, cursor)
        self.applied.extend(label_id for label_id, _, _ in batch)
        if batch and self._log_path is not None:
            with self._log_path.open("a") as f:
                for _, _, label in batch:
                    f.write(json.dumps(label) + "\n")
        return [answer for _, answer, _ in batch]

    def finish(self) -> list[Answer]:
        """End of the run: mark the experiment finished (the service hands out no more of its
        pairs and accepts no more labels), then collect every label still on its way. Pairs
        asked near the end are rendered and stored first, so no clip is left without its pair."""
        self._stop_workers(timeout=600)
        self.client.call("PATCH", self._base, json={"status": "finished"})
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self._poll_wait + 15)
        while True:  # labels inside their undo window become final within it
            feed = self.client.call(
                "GET", f"{self._base}/labels", params={"after": self._fetch_cursor, "wait": 5}
            )
            self._take(feed)
            if not feed["labels"] and feed["waiting_final"] == 0:
                break
        answers = self.poll()
        self._stop.clear()
        self._thread = None
        return answers

    # -- what the trainer may also call
    def retire(self, query_ids: Sequence[int]) -> list[int]:
        """Withdraw pairs nobody answered. Returns the query ids withdrawn: those retired now,
        retired before, or never stored (an upload that failed); a pair answered meanwhile is
        not withdrawn (its label is on its way through the feed)."""
        if not query_ids:
            return []
        keys = [pair_key(q) for q in query_ids]
        self.client.call("POST", f"{self._base}/pairs/retire", json={"keys": keys})
        status = {p["key"]: p["status"] for p in self.client.call("GET", f"{self._base}/pairs")}
        return [
            q for q, k in zip(query_ids, keys, strict=True) if status.get(k, "retired") == "retired"
        ]

    def resubmit(self, pairs: Sequence[QueryPair], buffer: ReplayBuffer) -> None:
        """After a restart: upload again the outstanding pairs the service does not have."""
        known = {p["key"] for p in self.client.call("GET", f"{self._base}/pairs")}
        missing = [p for p in pairs if pair_key(p.query_id) not in known]
        if missing:
            log.info("re-uploading %d pairs the service does not have", len(missing))
            self.submit(missing, buffer)

    def report(self, row: dict) -> None:
        """Training metrics for the dashboard; posted from a background thread."""
        record = {"env_step": int(row["env_step"])}
        for key in ("eval_success", "reward_accuracy", "beta_r", "beta_d", "beta_v"):
            value = row.get(key)
            if value not in (None, ""):
                record["success" if key == "eval_success" else key] = float(value)
        for key in ("labels_used", "queries_asked", "episode_success"):
            if row.get(key) not in (None, ""):
                record[key] = int(row[key])
        record["phase"] = row.get("phase", "")
        self._metrics.put(record)

    def state_dict(self) -> dict:
        return {"cursor": self.cursor, "round": self._round, "applied": list(self.applied)}

    def load_state_dict(self, state: dict) -> None:
        self.cursor = self._fetch_cursor = self._inbox_cursor = int(state["cursor"])
        self._round = int(state.get("round", 0))
        self.applied = [int(i) for i in state.get("applied", [])]

    # -- background work
    def _drain_results(self) -> None:
        if self._results is None:
            return
        while True:
            try:
                key, error, seconds = self._results.get_nowait()
            except queue.Empty:
                return
            if error is None:
                self.upload_seconds.append(seconds)
                log.info("pair %s visible to annotators after %.1f s", key, seconds)
            else:
                self.upload_errors.append(f"{key}: {error}")
                if (query_id := query_id_of(key)) is not None:
                    self.not_stored.add(query_id)
                log.error("could not upload pair %s: %s", key, error)

    def _ingest(self) -> None:
        while not self._stop.is_set():
            try:
                feed = self.client.call(
                    "GET",
                    f"{self._base}/labels",
                    params={"after": self._fetch_cursor, "wait": self._poll_wait},
                    timeout=self._poll_wait + 30,
                )
            except ServiceError as exc:
                log.warning("label feed: %s", exc)
                self._stop.wait(2.0)
                continue
            self._take(feed)

    def _take(self, feed: dict) -> None:
        """Queue a feed page's answers for the trainer and advance the cursor past it."""
        batch = []
        for label in feed["labels"]:
            query_id = query_id_of(label["pair_key"])
            if query_id is None:
                continue  # a pair the agent did not create
            answer = Answer(query_id, _CHOICE_OF_PREFERENCE[label["preference"]])
            batch.append((label["id"], answer, label))
        with self._lock:
            self._inbox.extend(batch)
            self._inbox_cursor = feed["cursor"]
        self._fetch_cursor = feed["cursor"]

    def _post_metrics(self) -> None:
        while (record := self._metrics.get()) is not None:
            records = [record]
            while True:  # send what has piled up in one request
                try:
                    more = self._metrics.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    self._metrics.put(None)
                    break
                records.append(more)
            try:
                self.client.call("POST", f"{self._base}/metrics", json={"records": records})
            except ServiceError as exc:
                log.warning("could not post metrics: %s", exc)


# --- the scripted teacher over HTTP ---------------------------------------------------------


def _oracle_rewards(clip: dict) -> np.ndarray:
    if clip.get("rewards"):
        return np.asarray(clip["rewards"], dtype=np.float64)
    if clip.get("true_return") is not None:
        return np.asarray([clip["true_return"]], dtype=np.float64)
    raise ServiceError(f"clip {clip['clip_id']} has no hidden true return to answer from")


def run_teacher(
    client: ServiceClient,
    teacher: ScriptedTeacher,
    *,
    pace_s: float = 0.0,
    experiment_id: int | None = None,
    max_labels: int | None = None,
    stop: threading.Event | None = None,
    idle_s: float = 1.0,
    until_budget_reached: bool = False,
    gold_only: bool = False,
    on_label: Callable[[dict], None] | None = None,
) -> int:
    """Answer pairs as a scripted teacher until stopped (or `max_labels`, or the budget is
    reached when `until_budget_reached`). Returns the number of labels given."""
    stop = stop or threading.Event()
    given = 0
    returns: list[float] = []
    while not stop.is_set() and (max_labels is None or given < max_labels):
        nxt = client.call(
            "POST",
            "/api/annotator/next",
            json={"experiment_id": experiment_id, "gold_only": gold_only},
        )
        if nxt["state"] != "pair":
            if until_budget_reached and nxt["state"] == "budget_reached":
                break
            stop.wait(idle_s)
            continue
        pair = nxt["pair"]
        shown_at = time.monotonic()
        oracle = client.call("GET", f"/api/teacher/pairs/{pair['pair_id']}/oracle")
        first, second = _oracle_rewards(oracle["a"]), _oracle_rewards(oracle["b"])
        if teacher.config.uses_thresholds:
            returns.extend([float(first.sum()), float(second.sum())])
            teacher.calibrate(np.asarray(returns))
        if len(first) != len(second):
            first, second = np.asarray([first.sum()]), np.asarray([second.sum()])
        choice = teacher.answer(pair["pair_id"], OracleSegments(first, second)).choice
        left_is_a = pair["left"]["clip_id"] == oracle["a"]["clip_id"]
        screen = {
            Choice.FIRST: "left" if left_is_a else "right",
            Choice.SECOND: "right" if left_is_a else "left",
            Choice.EQUAL: "equal",
            Choice.SKIP: "skip",
        }[choice]
        if pace_s:
            stop.wait(pace_s)
        body = dict(
            submission_id=f"teacher-{pair['lease_id']}-{pair['pair_id']}",
            pair_id=pair["pair_id"],
            choice=screen,
            left_clip_id=pair["left"]["clip_id"],
            answer_ms=int((time.monotonic() - shown_at) * 1000),
        )
        try:
            label = client.call("POST", "/api/annotator/labels", json=body)
        except ServiceError as exc:
            if exc.status == 409:  # budget reached, pair retired meanwhile: nothing to keep
                log.info("teacher: %s", exc)
                continue
            raise
        given += 1
        if on_label is not None:
            on_label(label)
    return given
