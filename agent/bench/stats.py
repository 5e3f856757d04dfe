"""Aggregate scores the way Agarwal et al. (2021, "Deep RL at the edge of the statistical
precipice") recommend: interquartile mean (IQM) with stratified-bootstrap confidence intervals.

Scores are arrays of shape (runs, tasks) or (runs, tasks, steps).

- IQM: the mean of the middle half of all runs × tasks values, i.e. SciPy's
  `trim_mean(x, 0.25)`: sort the n values, drop ⌊n/4⌋ from each end, average the rest.
- Stratified bootstrap: each replication draws `runs` run indices with replacement *within
  each task* (the strata), so every task keeps its weight; the CI is the percentile interval of
  the replicated IQMs.

**Decision:** written here with NumPy rather than taken from `rliable`, the reference
implementation: rliable 1.2 requires `arch < 8`, and arch 7 fails to import beside pandas 3
(`deprecate_kwarg() missing 1 required positional argument`, seen 2026-12-14), which would pin
users' pandas and pull in pandas, seaborn, arch and statsmodels for 40 lines of arithmetic.
The definitions match rliable's `aggregate_iqm` and `StratifiedBootstrap`
(tests/agent/test_bench.py checks hand-computed values).
"""

from __future__ import annotations

import numpy as np


def iqm(scores: np.ndarray) -> np.ndarray | float:
    """Interquartile mean over runs and tasks: (runs, tasks) -> float,
    (runs, tasks, steps) -> (steps,)."""
    scores = np.asarray(scores, dtype=float)
    flat = scores.reshape(scores.shape[0] * scores.shape[1], -1)
    result = _trimmed_mean(flat[None])[0]
    return float(result[0]) if scores.ndim == 2 else result


def _trimmed_mean(values: np.ndarray) -> np.ndarray:
    """(reps, n, steps) -> (reps, steps): mean after dropping ⌊n/4⌋ values at each end."""
    n = values.shape[1]
    cut = int(0.25 * n)
    ordered = np.sort(values, axis=1)
    return ordered[:, cut : n - cut].mean(axis=1)


def stratified_bootstrap_ci(
    scores: np.ndarray, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile CI of the IQM under a bootstrap stratified by task.

    Returns (lower, upper), each a float array of shape () for (runs, tasks) input or (steps,)
    for (runs, tasks, steps).
    """
    scores = np.asarray(scores, dtype=float)
    final_only = scores.ndim == 2
    if final_only:
        scores = scores[..., None]
    runs, tasks, steps = scores.shape
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, runs, size=(reps, runs, tasks))
    resampled = scores[draws, np.arange(tasks)[None, None, :]]  # (reps, runs, tasks, steps)
    replicated = _trimmed_mean(resampled.reshape(reps, runs * tasks, steps))
    tail = (1 - confidence) / 2 * 100
    lower, upper = np.percentile(replicated, [tail, 100 - tail], axis=0)
    if final_only:
        return lower[0], upper[0]
    return lower, upper


def mean_ranks(table: dict[str, dict[str, float]]) -> dict[str, float]:
    """Mean over tasks of each method's rank (1 = best, ties share the average rank).

    `table` maps task -> method -> score; a method is ranked only on the tasks it has."""
    ranks: dict[str, list[float]] = {}
    for scores in table.values():
        scores = {method: round(value, 9) for method, value in scores.items()}  # float noise
        ordered = sorted(scores.values(), reverse=True)
        for method, value in scores.items():
            first = ordered.index(value) + 1
            ties = ordered.count(value)
            ranks.setdefault(method, []).append(first + (ties - 1) / 2)
    return {method: float(np.mean(values)) for method, values in ranks.items()}
