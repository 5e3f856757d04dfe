"""The wire format of the labeling service: request and response bodies.

Plain pydantic, no server imports, so the agent's HTTP client may import it too.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

Role = Literal["agent", "annotator", "teacher", "researcher"]
Choice = Literal["left", "right", "equal", "skip"]
Preference = Literal["a", "b", "equal", "skip"]
ExperimentStatus = Literal["running", "paused", "finished"]
Key = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$")

DB_INT_MAX = 2**31 - 1
"""The largest whole number every supported database keeps in an integer column (PostgreSQL's
`integer`): ids, steps and cursors above it are refused as bad input before any query."""
Id = Annotated[int, Field(ge=1, le=DB_INT_MAX)]
Step = Annotated[int, Field(ge=0, le=DB_INT_MAX)]


class Strict(BaseModel):
    """A request body: unknown fields, NaN and infinities are refused, and so is the NUL
    character in any text (PostgreSQL cannot store it), nested values included."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="after")
    @classmethod
    def _storable(cls, value: Any) -> Any:
        _check_storable(value)
        return value


def _check_storable(value: Any) -> None:
    if isinstance(value, str):
        if "\x00" in value:
            raise ValueError("text must not contain the NUL character")
    elif isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            raise ValueError("numbers must be finite (no NaN or Infinity)")
    elif isinstance(value, dict):
        for key, item in value.items():
            _check_storable(key)
            _check_storable(item)
    elif isinstance(value, list | tuple):
        for item in value:
            _check_storable(item)


# --- accounts -------------------------------------------------------------------------------


class AnnotatorCreate(Strict):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.@-]+$")
    role: Role = "annotator"


class AnnotatorOut(BaseModel):
    id: int
    name: str
    role: Role
    active: bool
    created_at: float


class AnnotatorCreated(AnnotatorOut):
    token: str = Field(description="shown once; the service keeps only its hash")


class AnnotatorUpdate(Strict):
    active: bool


# --- experiments ----------------------------------------------------------------------------


class ExperimentCreate(Strict):
    name: str = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:-]+$")
    task: str = Field(min_length=1, max_length=64)
    method: str = Field(min_length=1, max_length=64)
    config: dict[str, Any] = Field(default_factory=dict)
    budget: int = Field(ge=1, le=1_000_000, description="labels this experiment may collect")
    redundancy: int = Field(1, ge=1, le=10, description="labels wanted per pair")
    gold_fraction: float = Field(
        0.0, ge=0, le=1, description="share of pairs also answered by the teacher role (gold)"
    )
    description: str = Field("", max_length=4000, description="what 'better' means, for people")


class ExperimentUpdate(Strict):
    status: ExperimentStatus | None = None
    description: str | None = Field(None, max_length=4000)


class ExperimentOut(BaseModel):
    id: int
    name: str
    task: str
    method: str
    config: dict[str, Any]
    budget: int
    redundancy: int
    gold_fraction: float
    description: str
    status: ExperimentStatus
    labels_count: int
    created_at: float


# --- clips ----------------------------------------------------------------------------------


class ClipMeta(Strict):
    """Sent with an upload (the `meta` form field, as JSON)."""

    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="of the file; checked")
    duration_s: float = Field(gt=0, le=600)
    frame_count: int = Field(ge=1, le=100_000)
    fps: float = Field(gt=0, le=240)
    width: int = Field(ge=16, le=4096)
    height: int = Field(ge=16, le=4096)
    codec: Literal["h264", "vp9"]
    task: str = Field(min_length=1, max_length=64)
    seed: Step | None = None
    env_step_start: Step
    env_step_end: Step
    camera: str | None = Field(None, max_length=64)
    checkpoint: str | None = Field(None, max_length=256)
    # Hidden from annotators; readable by the teacher role.
    true_return: float | None = None
    success: bool | None = None
    rewards: list[float] | None = Field(None, max_length=10_000, description="per step")


class ClipOut(BaseModel):
    id: int
    sha256: str
    content_type: str
    size_bytes: int
    duration_s: float
    frame_count: int
    fps: float
    width: int
    height: int
    codec: str
    task: str
    seed: int | None
    env_step_start: int
    env_step_end: int
    camera: str | None
    checkpoint: str | None


# --- pairs ----------------------------------------------------------------------------------


class PairCreate(Strict):
    key: str = Key
    clip_a: Id = Field(description="clip id")
    clip_b: Id = Field(description="clip id")
    score: float = Field(description="the agent's selection score; highest is asked first")
    uncertainty: float | None = None
    round: Step | None = None
    gold: bool = False


class PairBatch(Strict):
    pairs: list[PairCreate] = Field(min_length=1, max_length=1000)


class PairOut(BaseModel):
    id: int
    key: str
    clip_a: int
    clip_b: int
    score: float
    uncertainty: float | None
    round: int | None
    gold: bool
    status: Literal["pending", "leased", "labelled", "retired"]
    labels_needed: int
    labels_count: int
    created_at: float


class PairBatchOut(BaseModel):
    pairs: list[PairOut]
    created: int = Field(description="how many of them are new (the rest existed by key)")


class RetireRequest(Strict):
    keys: list[str] = Field(min_length=1, max_length=1000)


class RetireOut(BaseModel):
    retired: list[str]
    not_retired: list[str] = Field(description="unknown, already labelled or already retired")


# --- annotating -----------------------------------------------------------------------------


class NextRequest(Strict):
    exclude: list[Id] = Field(
        default_factory=list, max_length=20, description="pair ids the client already holds"
    )
    experiment_id: Id | None = None
    gold_only: bool = Field(False, description="teacher role: only gold pairs' teacher slots")


class ClipView(BaseModel):
    clip_id: int
    url: str = Field(description="signed, short-lived; usable in a <video> element")
    duration_s: float
    frame_count: int
    fps: float
    width: int
    height: int
    env_step_start: int
    env_step_end: int


class ExperimentBrief(BaseModel):
    id: int
    name: str
    task: str
    description: str


class PairView(BaseModel):
    pair_id: int
    lease_id: int
    lease_expires: float
    experiment: ExperimentBrief
    left: ClipView
    right: ClipView


class NextOut(BaseModel):
    state: Literal["pair", "waiting", "budget_reached", "too_many_leases"]
    message: str
    pair: PairView | None = None


class LabelCreate(Strict):
    submission_id: str = Key
    pair_id: Id
    choice: Choice
    left_clip_id: Id = Field(description="the clip the annotator saw on the left")
    answer_ms: int | None = Field(None, ge=0, le=24 * 3600 * 1000)


class LabelOut(BaseModel):
    id: int
    pair_id: int
    submission_id: str
    choice: Choice
    preference: Preference
    left_clip_id: int
    right_clip_id: int
    answer_ms: int | None
    created_at: float
    final_at: float
    undone_at: float | None
    duplicate: bool = Field(False, description="true when this submission id was seen before")


class UndoRequest(Strict):
    label_id: Id | None = Field(None, description="default: your most recent label")


class UndoOut(BaseModel):
    label: LabelOut
    pair: PairView | None = Field(description="the pair again, to answer anew")


class ExperimentProgress(BaseModel):
    experiment_id: int
    name: str
    labels: int


class ProgressOut(BaseModel):
    annotator: AnnotatorOut
    labels: int
    labels_last_hour: int
    undone: int
    median_answer_ms: float | None
    experiments: list[ExperimentProgress]


class OracleClip(BaseModel):
    clip_id: int
    true_return: float | None
    success: bool | None
    rewards: list[float] | None


class OracleOut(BaseModel):
    pair_id: int
    a: OracleClip
    b: OracleClip


# --- the agent's feed -----------------------------------------------------------------------


class FeedLabel(BaseModel):
    id: int
    pair_id: int
    pair_key: str
    preference: Preference
    annotator_id: int
    annotator_role: Role
    created_at: float


class FeedOut(BaseModel):
    labels: list[FeedLabel]
    cursor: int = Field(description="pass as `after` next time")
    waiting_final: int = Field(
        description="labels held back: inside their undo window, or after one that is"
    )


class MetricsBatch(Strict):
    records: list[dict[str, float | int | str | None]] = Field(min_length=1, max_length=1000)


class MetricsOut(BaseModel):
    stored: int


class MetricRecord(BaseModel):
    env_step: int
    data: dict[str, Any]
    created_at: float


# --- the researcher's view ------------------------------------------------------------------


class TimelineOut(BaseModel):
    """Cumulative standing labels over time, at most `points` points (every k-th label)."""

    t: list[float] = Field(description="Unix seconds")
    labels: list[int] = Field(description="standing (not undone) labels up to t")


class StatsOut(BaseModel):
    experiment: ExperimentOut
    budget_spent: int
    budget_remaining: int
    labels_total: int
    labels_undone: int
    labels_last_hour: int
    labels_per_hour: float | None = Field(
        description="over the span from first to last label; null for spans under a minute"
    )
    queue_depth: int = Field(description="pairs an annotator could be given now")
    pairs_total: int
    pairs_by_status: dict[str, int]
    median_answer_ms: float | None
    answer_ms_histogram: dict[str, int]
    skip_rate: float | None
    equal_rate: float | None
    left_rate: float | None = Field(description="share of decisive answers for the left clip")
    position_bias_p: float | None = Field(description="two-sided binomial test of left_rate = ½")
    annotator_agreement: float | None = Field(description="on pairs with several human labels")
    annotator_agreement_pairs: int
    teacher_agreement: float | None = Field(
        description="human labels agreeing with the teacher on the same pair (gold pairs)"
    )
    teacher_agreement_pairs: int
    median_pair_to_label_s: float | None
    annotators: int
