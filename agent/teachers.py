"""Scripted teachers of the B-Pref family (Lee et al. 2021): answer queries from true rewards.

Answers follow the label convention of `agent.preferences` (FIRST = σ⁰ preferred, SECOND = σ¹
preferred, EQUAL = tie, SKIP = no label).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.errors import ConfigError, unknown_choice
from agent.preferences import Answer, Choice, OracleSegments

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TeacherConfig:
    """How a scripted teacher departs from a perfect one. Defaults give the perfect oracle."""

    beta: float = math.inf
    """Rationality. inf: always prefer the higher return. Finite: sample the answer with
    P(σ¹ ≻ σ⁰) = sigmoid(beta · (R¹ − R⁰)); 0 answers by coin flip."""
    gamma: float = 1.0
    """Myopia discount in (0, 1]: the return used for the choice is Σ_t gamma^(T−1−t) r_t, so
    the last step of a segment weighs 1 and earlier steps less. 1 = no myopia."""
    eps_mistake: float = 0.0
    """Probability of flipping a FIRST/SECOND choice after it is made (EQUAL/SKIP are kept)."""
    skip_fraction: float = 0.0
    """Answer SKIP when max(R⁰, R¹) < skip_fraction × return_scale (undiscounted returns)."""
    equal_fraction: float = 0.0
    """Answer EQUAL when |R⁰ − R¹| < equal_fraction × return_scale (undiscounted returns)."""

    def __post_init__(self) -> None:
        if math.isnan(self.beta) or self.beta < 0:
            raise ConfigError(f"teacher beta must be >= 0 (inf = rational), got {self.beta}")
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"teacher gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 <= self.eps_mistake <= 1.0:
            raise ConfigError(f"teacher eps_mistake must be in [0, 1], got {self.eps_mistake}")
        for name in ("skip_fraction", "equal_fraction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"teacher {name} must be finite and >= 0, got {value}")

    @property
    def uses_thresholds(self) -> bool:
        """Whether the teacher needs a calibrated `return_scale`."""
        return self.skip_fraction > 0.0 or self.equal_fraction > 0.0


TEACHERS: dict[str, TeacherConfig] = {
    "oracle": TeacherConfig(),
    "noisy": TeacherConfig(beta=1.0),  # B-Pref's "stoc"
    "myopic": TeacherConfig(gamma=0.9),
    "mistake": TeacherConfig(eps_mistake=0.1),
    "skip": TeacherConfig(skip_fraction=0.1),
    "equal": TeacherConfig(equal_fraction=0.1),
}
"""B-Pref's standard teachers, by name."""


def discounted_return(rewards: np.ndarray, gamma: float = 1.0) -> float:
    """Σ_t gamma^(T−1−t) r_t over a segment's per-step rewards (the last step weighs 1)."""
    r = np.asarray(rewards, dtype=np.float64)
    if gamma == 1.0:
        return float(r.sum())
    weights = gamma ** np.arange(r.shape[0] - 1, -1, -1, dtype=np.float64)
    return float(weights @ r)


def _sigmoid(x: float) -> float:
    """Logistic function, without overflow for large |x|."""
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    z = math.exp(x)
    return z / (1.0 + z)


_FLIP = {Choice.FIRST: Choice.SECOND, Choice.SECOND: Choice.FIRST}


class ScriptedTeacher:
    """A synthetic annotator that answers from the true rewards of both segments.

    Rules, in B-Pref's order, on the returns R⁰ (first) and R¹ (second):

    1. skip: SKIP if max(R⁰, R¹) < skip_fraction × return_scale (undiscounted sums);
    2. equal: EQUAL if |R⁰ − R¹| < equal_fraction × return_scale (undiscounted sums);
    3. choice on the gamma-discounted returns: rational (beta = inf) picks the higher one, and
       an exact tie gives EQUAL if equal_fraction > 0, else FIRST (as B-Pref's `R⁰ < R¹`
       label); stochastic (finite beta) samples SECOND with probability
       sigmoid(beta · (R¹ − R⁰));
    4. mistake: flip FIRST <-> SECOND with probability eps_mistake.

    Randomness comes from the teacher's own generator, drawn in the order queries are answered:
    the same seed, config and sequence of queries give the same answers.
    """

    def __init__(self, config: TeacherConfig, seed: int, return_scale: float | None = None) -> None:
        self.config = config
        self.seed = seed
        self.return_scale: float | None = None
        """Mean true return of a segment of the task's length; sets the skip/equal thresholds."""
        if return_scale is not None:
            self._set_scale(return_scale)
        self._rng = np.random.default_rng(seed)

    def calibrate(self, segment_returns: np.ndarray) -> None:
        """Set `return_scale` to the mean of |returns| of segments of the task's length.

        Absolute values: Meta-World rewards are >= 0, so this is the mean return there; the toy
        task's rewards are negative, and a negative scale would turn the thresholds negative
        (nothing would ever be EQUAL). Note that on a task whose returns are all negative the
        skip rule (max return below a positive threshold) skips every pair.
        """
        returns = np.asarray(segment_returns, dtype=np.float64).ravel()
        if returns.size == 0:
            raise ValueError("calibrate needs at least one segment return")
        self._set_scale(float(np.abs(returns).mean()))
        log.info(
            "teacher return scale %.4g from %d segments (skip < %.4g, equal < %.4g)",
            self.return_scale,
            returns.size,
            self.config.skip_fraction * self.return_scale,
            self.config.equal_fraction * self.return_scale,
        )

    def _set_scale(self, scale: float) -> None:
        if not (math.isfinite(scale) and scale >= 0.0):
            raise ValueError(f"return scale must be finite and >= 0, got {scale}")
        self.return_scale = float(scale)

    def _thresholds(self) -> tuple[float, float]:
        """(skip, equal) thresholds in return units; 0 where the rule is off."""
        cfg = self.config
        if not cfg.uses_thresholds:
            return 0.0, 0.0
        if self.return_scale is None:
            raise RuntimeError(
                "teacher has skip_fraction/equal_fraction > 0 but no return scale; "
                "call calibrate() with segment returns of the task first"
            )
        return cfg.skip_fraction * self.return_scale, cfg.equal_fraction * self.return_scale

    def answer(self, query_id: int, oracle: OracleSegments) -> Answer:
        """Answer one query from the true per-step rewards of its two segments."""
        return Answer(query_id=query_id, choice=self._choose(oracle))

    def answer_many(self, items: Sequence[tuple[int, OracleSegments]]) -> list[Answer]:
        """Answer queries in order; the same as calling `answer` on each."""
        return [self.answer(query_id, oracle) for query_id, oracle in items]

    def _choose(self, oracle: OracleSegments) -> Choice:
        cfg = self.config
        skip_thr, equal_thr = self._thresholds()
        r0 = discounted_return(oracle.first_rewards)
        r1 = discounted_return(oracle.second_rewards)
        if not (math.isfinite(r0) and math.isfinite(r1)):
            raise ValueError("oracle rewards must be finite")

        if cfg.skip_fraction > 0.0 and max(r0, r1) < skip_thr:
            return Choice.SKIP
        if cfg.equal_fraction > 0.0 and abs(r0 - r1) < equal_thr:
            return Choice.EQUAL

        if cfg.gamma != 1.0:
            r0 = discounted_return(oracle.first_rewards, cfg.gamma)
            r1 = discounted_return(oracle.second_rewards, cfg.gamma)

        if math.isinf(cfg.beta):
            if r0 == r1:
                return Choice.EQUAL if cfg.equal_fraction > 0.0 else Choice.FIRST
            choice = Choice.SECOND if r1 > r0 else Choice.FIRST
        else:
            p_second = _sigmoid(cfg.beta * (r1 - r0))
            choice = Choice.SECOND if self._rng.random() < p_second else Choice.FIRST

        if cfg.eps_mistake > 0.0 and self._rng.random() < cfg.eps_mistake:
            choice = _FLIP[choice]
        return choice


def make_teacher(name: str, seed: int, **overrides: float) -> ScriptedTeacher:
    """Build the named preset teacher, optionally with some config fields replaced."""
    if name not in TEACHERS:
        raise unknown_choice("teacher", name, TEACHERS)
    fields = [f.name for f in dataclasses.fields(TeacherConfig)]
    for key in overrides:
        if key not in fields:
            raise unknown_choice("teacher setting", key, fields)
    config = dataclasses.replace(TEACHERS[name], **overrides)
    return ScriptedTeacher(config, seed)
