"""Statistics of the report: final returns, IQM, normalisation, probability of improvement, bootstrap.

Plain NumPy functions. The bootstrap functions are vectorised over the replicates and take their
random numbers from a generator seeded by a fixed seed and the name of what they estimate, so a
report is the same every time it is written from the same runs.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping, Sequence

import numpy as np

#: How many ``train_return`` values the final return averages.
FINAL_WINDOW = 10


def final_return(
    train_return: Sequence[float | None] | np.ndarray, window: int = FINAL_WINDOW
) -> float | None:
    """The mean of the last ``window`` finite values of a run's ``train_return`` column.

    Rows without a value (empty, NaN or infinite) are skipped, so the window counts rows that have a
    value. Fewer than ``window`` values: their mean. None: ``None``.

    >>> final_return([None, 1.0, 2.0, None, 4.0], window=2)
    3.0
    >>> final_return([None, float("nan")]) is None
    True
    """
    values = np.asarray(train_return, dtype=float)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return None
    return float(np.mean(values[-window:]))


def mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (``ddof=1``); the std is ``None`` for fewer than 2 values.

    >>> mean_std([1.0, 2.0, 3.0])
    (2.0, 1.0)
    >>> mean_std([5.0])
    (5.0, None)
    """
    if len(values) == 0:
        return None, None
    array = np.asarray(values, dtype=float)
    std = float(np.std(array, ddof=1)) if len(array) > 1 else None
    return float(np.mean(array)), std


def _trim(n: int, proportion: float) -> int:
    return int(proportion * n)


def iqm(values: Sequence[float] | np.ndarray, axis: int = -1) -> float | np.ndarray:
    """Interquartile mean: the mean of the middle 50% of the values.

    The lowest and the highest ``floor(n / 4)`` values are dropped and the rest averaged, which is
    ``scipy.stats.trim_mean(values, 0.25)`` (and rliable's IQM). With fewer than 4 values nothing is
    dropped. Along ``axis`` of a 2-D array: one IQM per row.

    >>> iqm([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 100.0])
    4.5
    >>> iqm([3.0, 1.0, 2.0])
    2.0
    """
    array = np.sort(np.asarray(values, dtype=float), axis=axis)
    n = array.shape[axis]
    cut = _trim(n, 0.25)
    trimmed = np.take(array, np.arange(cut, n - cut), axis=axis)
    result = trimmed.mean(axis=axis)
    return float(result) if np.ndim(result) == 0 else result


def min_max_normalise(values: Sequence[float], low: float, high: float) -> np.ndarray:
    """``(values - low) / (high - low)``.

    >>> min_max_normalise([2.0, 4.0], 2.0, 6.0).tolist()
    [0.0, 0.5]
    """
    if high == low:
        raise ValueError("min-max normalisation needs high > low")
    return (np.asarray(values, dtype=float) - low) / (high - low)


def human_normalise(score: float | np.ndarray, random: float, human: float) -> float | np.ndarray:
    """Human-normalised score ``(score - random) / (human - random)``.

    >>> human_normalise(14.6, -20.7, 14.6)
    1.0
    """
    return (score - random) / (human - random)


def probability_of_improvement(x: Sequence[float], y: Sequence[float]) -> float:
    """``P(X > Y)`` on one task: the fraction of pairs ``(x_i, y_j)`` with ``x_i > y_j``, ties half.

    >>> probability_of_improvement([3.0, 4.0], [1.0, 3.0])
    0.875
    """
    xs = np.asarray(x, dtype=float)[:, None]
    ys = np.asarray(y, dtype=float)[None, :]
    return float(((xs > ys) + 0.5 * (xs == ys)).mean())


def average_probability_of_improvement(
    x: Mapping[str, Sequence[float]], y: Mapping[str, Sequence[float]]
) -> float:
    """``P(X > Y)`` averaged over the tasks that both ``x`` and ``y`` (task -> scores) have.

    >>> average_probability_of_improvement({"a": [2.0], "b": [0.0]}, {"a": [1.0], "b": [0.0]})
    0.75
    """
    tasks = [task for task in x if task in y and len(x[task]) and len(y[task])]
    if not tasks:
        raise ValueError("no task with scores for both")
    return float(np.mean([probability_of_improvement(x[t], y[t]) for t in tasks]))


def make_rng(seed: int, name: str) -> np.random.Generator:
    """A generator seeded by ``seed`` and a stable hash of ``name`` (independent of other names)."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def _resample(values: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``reps`` resamples with replacement of a 1-D array, as a ``(reps, n)`` array."""
    return values[rng.integers(0, len(values), size=(reps, len(values)))]


def _interval(replicates: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicates, [alpha, 1.0 - alpha])
    return float(low), float(high)


def pooled(statistic: Callable[[np.ndarray], np.ndarray]) -> Callable:
    """A statistic of the scores of all tasks pooled, from a row-wise statistic of a 2-D array."""

    def pooled_statistic(per_task: Sequence[np.ndarray]) -> np.ndarray:
        return statistic(np.concatenate(per_task, axis=-1))

    return pooled_statistic


#: Statistics over tasks and runs, each taking one ``(..., n_runs)`` array per task and returning
#: one value per leading index (per bootstrap replicate).
AGGREGATE_STATISTICS: dict[str, Callable] = {
    "iqm": pooled(lambda a: iqm(a, axis=-1)),
    "mean": pooled(lambda a: a.mean(axis=-1)),
    "median": pooled(lambda a: np.median(a, axis=-1)),
}


def stratified_bootstrap_ci(
    scores: Mapping[str, Sequence[float]],
    statistic: Callable[[Sequence[np.ndarray]], np.ndarray],
    reps: int = 5000,
    confidence: float = 0.95,
    rng: np.random.Generator | None = None,
) -> tuple[float, float, float]:
    """Point estimate and percentile confidence interval of ``statistic`` by stratified bootstrap.

    Args:
        scores: task -> the scores of the runs on that task (tasks may have different run counts).
        statistic: takes one array per task, of shape ``(n_runs,)`` for the point estimate and
            ``(reps, n_runs)`` for the replicates, and returns one value per row.
        reps: number of bootstrap replicates.
        confidence: coverage of the interval.
        rng: random generator (default: seeded with 0).

    Each replicate resamples, with replacement, the runs of each task separately (the strata), so
    every replicate keeps every task and its number of runs.

    Returns:
        ``(estimate, ci_low, ci_high)``.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    per_task = [np.asarray(v, dtype=float) for v in scores.values() if len(v)]
    if not per_task:
        raise ValueError("no scores")
    estimate = float(statistic(per_task))
    replicates = statistic([_resample(v, reps, rng) for v in per_task])
    return (estimate, *_interval(np.asarray(replicates), confidence))


def probability_of_improvement_ci(
    x: Mapping[str, Sequence[float]],
    y: Mapping[str, Sequence[float]],
    reps: int = 5000,
    confidence: float = 0.95,
    rng: np.random.Generator | None = None,
) -> tuple[float, float, float, int]:
    """Average ``P(X > Y)`` over the common tasks with a stratified-bootstrap interval.

    Each replicate resamples the runs of X and those of Y on each task separately.

    Returns:
        ``(estimate, ci_low, ci_high, n_tasks)``.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    tasks = [task for task in x if task in y and len(x[task]) and len(y[task])]
    if not tasks:
        raise ValueError("no task with scores for both")
    estimate = average_probability_of_improvement(x, y)
    total = np.zeros(reps)
    for task in tasks:
        xs = _resample(np.asarray(x[task], dtype=float), reps, rng)[:, :, None]
        ys = _resample(np.asarray(y[task], dtype=float), reps, rng)[:, None, :]
        total += ((xs > ys) + 0.5 * (xs == ys)).mean(axis=(1, 2))
    return (estimate, *_interval(total / len(tasks), confidence), len(tasks))


def interpolate_on_grid(
    frames: Sequence[float | None] | np.ndarray,
    values: Sequence[float | None] | np.ndarray,
    grid: np.ndarray,
) -> np.ndarray:
    """A curve ``values(frames)`` interpolated linearly onto ``grid``; NaN outside its frame range.

    Points with a non-finite frame or value are dropped; for repeated frames the last value is used.

    >>> interpolate_on_grid([0, 10, 20], [0.0, 1.0, None], np.array([5.0, 15.0])).tolist()
    [0.5, nan]
    """
    f = np.asarray(frames, dtype=float)
    y = np.asarray(values, dtype=float)
    keep = np.isfinite(f) & np.isfinite(y)
    f, y = f[keep], y[keep]
    out = np.full(len(grid), np.nan)
    if len(f) == 0:
        return out
    order = np.argsort(f, kind="stable")
    f, y = f[order], y[order]
    last = np.append(f[1:] != f[:-1], True)  # the last of each run of equal frames
    f, y = f[last], y[last]
    if len(f) == 1:
        out[grid == f[0]] = y[0]
        return out
    return np.interp(grid, f, y, left=np.nan, right=np.nan)


def mean_std_across(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, sample std and count per column of ``(n_seeds, n_points)`` curves, ignoring NaN.

    The mean is NaN where no curve has a value, the std where fewer than 2 have.
    """
    curves = np.atleast_2d(np.asarray(curves, dtype=float))
    valid = np.isfinite(curves)
    count = valid.sum(axis=0)
    filled = np.where(valid, curves, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, filled.sum(axis=0) / count, np.nan)
        squares = np.where(valid, (curves - mean) ** 2, 0.0).sum(axis=0)
        std = np.where(count > 1, np.sqrt(squares / (count - 1)), np.nan)
    return mean, std, count
