"""rliable's aggregates over tasks and their percentile intervals over the resamples of each
task's runs (a *stratum*), exact or bootstrap: docs/reports.md, "Confidence intervals"."""

from __future__ import annotations

import itertools
import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from functools import cache

import numpy as np

#: Coverage of every interval of the report.
CONFIDENCE = 0.95
#: The largest number of distinct resamples enumerated exactly (a stratum of 10 runs has 92,378).
EXACT_LIMIT = 100_000
#: (strata, per stratum the counts of its runs per resample) -> the value per resample.
Statistic = Callable[[list[np.ndarray], list[np.ndarray]], np.ndarray]
#: task -> the scores of its runs.
Scores = Mapping[str, Sequence[float]]


@cache
def resamples_of(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every distinct resample of ``n`` runs as counts per run, and its multinomial probability."""
    draws = itertools.combinations_with_replacement(range(n), n)
    counts = np.array([np.bincount(draw, minlength=n) for draw in draws])
    ways = [math.factorial(n) // math.prod(math.factorial(c) for c in row) for row in counts]
    return counts, np.array(ways) / n**n


def resamples(
    strata: Sequence[np.ndarray], reps: int, seed: int
) -> tuple[list[np.ndarray], np.ndarray]:
    """Per stratum its runs' counts per resample, and each resample's probability."""
    sizes = [len(stratum) for stratum in strata]
    if math.prod(math.comb(2 * n - 1, n) for n in sizes) <= EXACT_LIMIT:
        spaces = [resamples_of(n) for n in sizes]
        grid = np.indices([len(p) for _, p in spaces]).reshape(len(spaces), -1)
        counts = [c[index] for (c, _), index in zip(spaces, grid, strict=True)]
        return counts, np.prod([p[index] for (_, p), index in zip(spaces, grid, strict=True)], 0)
    identity = b"".join(np.int64(len(s)).tobytes() + s.tobytes() for s in strata)
    rng = np.random.default_rng([seed, zlib.crc32(identity)])
    counts = [rng.multinomial(n, np.full(n, 1.0 / n), size=reps) for n in sizes]
    return counts, np.full(reps, 1.0 / reps)


def weighted_quantiles(
    values: np.ndarray, weights: np.ndarray, quantiles: Sequence[float]
) -> np.ndarray:
    """Per column of ``values``, the smallest value whose cumulative weight reaches each quantile.

    >>> weighted_quantiles(np.array([3.0, 1.0, 2.0]), np.array([0.5, 0.25, 0.25]), [0.3, 0.5])
    array([2., 2.])
    """
    columns = values.reshape(len(values), -1)
    order = np.argsort(columns, axis=0, kind="stable")  # NaN last
    ordered = np.take_along_axis(columns, order, axis=0)
    cumulative = np.cumsum(np.where(np.isnan(ordered), 0.0, weights[order]), axis=0)
    total = cumulative[-1]
    out = np.full((len(quantiles), columns.shape[1]), np.nan)
    found = total > 0
    for row, q in enumerate(quantiles):
        # a small slack, so that a cumulative weight that is q but for rounding reaches q
        first = np.argmax(cumulative >= q * total - 1e-12, axis=0)
        out[row, found] = ordered[first[found], np.flatnonzero(found)]
    return out.reshape((len(quantiles), *values.shape[1:]))


def interval(
    strata: Sequence[np.ndarray | Sequence[float]], statistic: Statistic, reps: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``statistic`` of the runs and its 95% percentile interval over their resamples."""
    arrays = []
    for stratum in map(lambda s: np.asarray(s, dtype=float), strata):
        rows = stratum.reshape(len(stratum), -1)  # by value, so that the runs' order is ignored
        arrays.append(stratum[np.lexsort(rows.T[::-1])])
    counts, weights = resamples(arrays, reps, seed)
    with np.errstate(invalid="ignore", divide="ignore"):  # a mean over no value is NaN
        estimate = statistic(arrays, [np.ones((1, len(a)), dtype=int) for a in arrays])[0]
        values = np.asarray(statistic(arrays, counts), dtype=float)
    values[~np.isfinite(values)] = np.nan
    alpha = (1.0 - CONFIDENCE) / 2.0
    low, high = weighted_quantiles(values, weights, [alpha, 1.0 - alpha])
    return estimate, low, high


def _pooled(strata: list[np.ndarray], counts: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The pooled scores in ascending order and, per resample, the cumulative count up to each."""
    values = np.concatenate(strata)
    order = np.argsort(values, kind="stable")
    return values[order], np.cumsum(np.hstack(counts)[:, order], axis=1)


def _iqm(strata: list[np.ndarray], counts: list[np.ndarray]) -> np.ndarray:
    """The mean of the pooled runs but the lowest and the highest quarter (rounded down)."""
    values, cumulative = _pooled(strata, counts)
    n = int(cumulative[0, -1])
    cut = n // 4
    before = np.hstack([np.zeros((len(cumulative), 1)), cumulative[:, :-1]])
    kept = np.clip(np.minimum(cumulative, n - cut) - np.maximum(before, cut), 0, None)
    return kept @ values / (n - 2 * cut)


def _median(strata: list[np.ndarray], counts: list[np.ndarray]) -> np.ndarray:
    values, cumulative = _pooled(strata, counts)
    n = int(cumulative[0, -1])
    middle = [(n + 1) // 2, n // 2 + 1]
    return np.mean([values[np.argmax(cumulative >= k, axis=1)] for k in middle], axis=0)


#: Statistics over tasks: ``iqm``, ``mean``, ``median`` of the pooled runs of all tasks.
AGGREGATE_STATISTICS: dict[str, Statistic] = {
    "iqm": _iqm,
    "mean": lambda strata, counts: (
        np.hstack(counts) @ np.concatenate(strata) / sum(map(len, strata))
    ),
    "median": _median,
}


def aggregate_interval(
    scores: Scores, statistic: str, reps: int = 5000, seed: int = 0
) -> tuple[float, float, float]:
    """``(estimate, ci_low, ci_high)`` of a statistic of :data:`AGGREGATE_STATISTICS`."""
    if statistic not in AGGREGATE_STATISTICS:
        raise ValueError(f"unknown statistic {statistic!r}: one of {sorted(AGGREGATE_STATISTICS)}")
    tasks = [np.asarray(v, dtype=float) for v in scores.values() if len(v)]
    if not tasks:
        raise ValueError("no task has scores")
    return tuple(float(v) for v in interval(tasks, AGGREGATE_STATISTICS[statistic], reps, seed))


def probability_of_improvement(
    x: Scores, y: Scores, reps: int = 5000, seed: int = 0
) -> tuple[float, float, float, int]:
    """``(estimate, ci_low, ci_high, n_tasks)`` of :math:`P(X > Y)` over the tasks both ran."""
    tasks = [task for task in x if task in y and len(x[task]) and len(y[task])]
    if not tasks:
        raise ValueError(f"no task with scores for both: {sorted(x)} and {sorted(y)}")
    count = len(tasks)

    def average(strata: list[np.ndarray], counts: list[np.ndarray]) -> np.ndarray:
        per_task = []
        for t in range(count):
            xs, ys, cx, cy = strata[t], strata[count + t], counts[t], counts[count + t]
            wins = (xs[:, None] > ys[None, :]) + 0.5 * (xs[:, None] == ys[None, :])
            per_task.append(np.sum((cx @ wins) * cy, axis=1) / (len(xs) * len(ys)))
        return np.mean(per_task, axis=0)

    strata = [x[t] for t in tasks] + [y[t] for t in tasks]
    estimate, low, high = interval(strata, average, reps, seed)
    return float(estimate), float(low), float(high), count


def _nan_mean(curves: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per resample, the mean over its runs of each column, NaN skipped."""
    present = np.isfinite(curves)
    return counts @ np.where(present, curves, 0.0) / (counts @ present)


def bootstrap_mean_interval(
    values: Sequence[float] | np.ndarray, reps: int = 5000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(mean, ci_low, ci_high)`` over runs of ``(n_runs,)`` values or ``(n_runs, n_points)``."""
    array = np.asarray(values, dtype=float)
    if array.ndim not in (1, 2) or array.shape[0] == 0:
        raise ValueError(f"values must be (n_runs,) or (n_runs, n_points), got {array.shape}")
    columns = array.reshape(array.shape[0], -1)
    bands = interval([columns], lambda strata, counts: _nan_mean(strata[0], counts[0]), reps, seed)
    return tuple(band.reshape(array.shape[1:]) for band in bands)


def mean_interval(values: list[float], reps: int, seed: int) -> tuple[float | None, float | None]:
    """The 95% interval of the mean of ``values``; ``(None, None)`` for fewer than 2."""
    if len(values) < 2:
        return None, None
    _, low, high = bootstrap_mean_interval(values, reps=reps, seed=seed)
    return float(low), float(high)


def bootstrap_ratio_interval(
    numerator: np.ndarray, denominator: np.ndarray, reps: int = 5000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r""":math:`\bar x / \bar y` per column of two sets of curves, and its 95% interval."""
    x, y = np.asarray(numerator, dtype=float), np.asarray(denominator, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1] or not len(x) or not len(y):
        raise ValueError(f"curves must be (n_runs, n_points) alike, got {x.shape} and {y.shape}")

    def ratio(strata: list[np.ndarray], counts: list[np.ndarray]) -> np.ndarray:
        return _nan_mean(strata[0], counts[0]) / _nan_mean(strata[1], counts[1])

    return interval([x, y], ratio, reps, seed)


def interpolate_on_grid(
    frames: Sequence[float | None] | np.ndarray,
    values: Sequence[float | None] | np.ndarray,
    grid: np.ndarray,
) -> np.ndarray:
    """``values(frames)`` interpolated onto ``grid``: NaN outside, a repeated frame's last value."""
    f, y = np.asarray(frames, dtype=float), np.asarray(values, dtype=float)
    keep = np.isfinite(f) & np.isfinite(y)
    if not keep.any():
        return np.full(len(grid), np.nan)
    order = np.argsort(f[keep], kind="stable")
    f, y = f[keep][order], y[keep][order]
    last = np.append(f[1:] != f[:-1], True)  # the last of each run of equal frames
    f, y = f[last], y[last]
    if len(f) == 1:
        return np.where(grid == f[0], y[0], np.nan)
    return np.interp(grid, f, y, left=np.nan, right=np.nan)
