"""Statistics of the report: aggregates over tasks with rliable, and bootstrap intervals.

The aggregates over tasks (IQM, probability of improvement, performance profiles) and their
stratified-bootstrap intervals are rliable's (Agarwal et al. 2021), given the report's data shape:
per task a list of run scores, whose lengths may differ. The interval of a mean over the runs of one
task (a table cell, a point of a curve) is the same bootstrap vectorised over the replicates here.
Every bootstrap draws its random numbers from a seed and the name of what it estimates, so a report
is the same every time it is written from the same runs.
"""

from __future__ import annotations

import contextlib
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence

import numpy as np

#: Coverage of every interval of the report.
CONFIDENCE = 0.95


def mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (``ddof=1``); the std is ``None`` for fewer than 2 values.

    Examples:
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


def min_max_normalise(values: Sequence[float], low: float, high: float) -> np.ndarray:
    """``(values - low) / (high - low)``.

    Examples:
        >>> min_max_normalise([2.0, 4.0], 2.0, 6.0).tolist()
        [0.0, 0.5]
    """
    if high == low:
        raise ValueError(f"min-max normalisation needs high > low, got low = high = {low}")
    return (np.asarray(values, dtype=float) - low) / (high - low)


def stream_seed(seed: int, name: str) -> list[int]:
    """The seed of the random numbers of the statistic ``name``: ``seed`` and a stable hash of it."""
    return [seed, zlib.crc32(name.encode())]


@contextlib.contextmanager
def seeded_global_numpy(seed: int, name: str) -> Iterator[None]:
    """Seed NumPy's global generator for one rliable call, and restore it afterwards.

    rliable's stratified bootstrap draws its resampling indices from ``np.random`` (its
    ``random_state`` argument does not reach them), so this is how its intervals become
    reproducible.
    """
    state = np.random.get_state()
    np.random.seed(np.random.SeedSequence(stream_seed(seed, name)).generate_state(1)[0])
    try:
        yield
    finally:
        np.random.set_state(state)


def _rliable() -> tuple[object, object]:
    """rliable's ``library`` and ``metrics`` modules (imported when first needed: it is slow)."""
    try:
        from rliable import library, metrics
    except ImportError as error:
        raise ImportError(
            f"the report's aggregate statistics need rliable ({error}); "
            "install the report extra: pip install 'torchrl_sd[report]'"
        ) from error
    return library, metrics


def _task_arrays(scores: Mapping[str, Sequence[float]]) -> list[np.ndarray]:
    """The tasks with scores, each as a ``(n_runs, 1)`` array: rliable's shape of one task."""
    arrays = [np.asarray(v, dtype=float).reshape(-1, 1) for v in scores.values() if len(v)]
    if not arrays:
        raise ValueError("no task has scores")
    return arrays


def _pooled(tasks: Sequence[np.ndarray]) -> np.ndarray:
    return np.concatenate([task.ravel() for task in tasks])


def _task_means(tasks: Sequence[np.ndarray]) -> np.ndarray:
    """The per-task means as rliable's ``(1 run, n_tasks)`` score matrix."""
    return np.array([[task.mean() for task in tasks]])


def _rliable_interval(
    tasks: list[np.ndarray], statistic: Callable[..., np.ndarray], reps: int, seed: int, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """rliable's estimate of ``statistic`` over ``tasks`` and its stratified-bootstrap interval
    (``(2, ...)``), its resampling seeded with ``seed`` and ``name``."""
    with seeded_global_numpy(seed, name):
        estimates, intervals = _rliable()[0].get_interval_estimates(
            {name: tasks}, statistic, reps=reps, confidence_interval_size=CONFIDENCE
        )
    return np.asarray(estimates[name]), np.asarray(intervals[name])


#: Statistics over tasks, each taking one ``(n_runs, 1)`` array per task (rliable's convention for
#: tasks with different run counts) and returning a 1-element array. ``iqm``, ``mean`` and
#: ``median`` pool the runs of all tasks; ``mean_of_task_means`` and ``median_of_task_means`` are
#: rliable's mean and median, over tasks of the per-task mean.
AGGREGATE_STATISTICS: dict[str, Callable[..., np.ndarray]] = {
    "iqm": lambda *tasks: np.array([_rliable()[1].aggregate_iqm(_pooled(tasks))]),
    "mean": lambda *tasks: np.array([_pooled(tasks).mean()]),
    "median": lambda *tasks: np.array([np.median(_pooled(tasks))]),
    "mean_of_task_means": lambda *tasks: np.array(
        [_rliable()[1].aggregate_mean(_task_means(tasks))]
    ),
    "median_of_task_means": lambda *tasks: np.array(
        [_rliable()[1].aggregate_median(_task_means(tasks))]
    ),
}


def aggregate_interval(
    scores: Mapping[str, Sequence[float]],
    statistic: str,
    reps: int = 5000,
    seed: int = 0,
    name: str = "",
) -> tuple[float, float, float]:
    r"""A statistic over tasks and its 95% stratified-bootstrap interval, by rliable.

    Each bootstrap replicate resamples with replacement the runs of each task separately (the
    strata), so every replicate keeps every task and its number of runs; the interval is the
    2.5% and 97.5% percentiles of the statistic over the replicates. The IQM, for :math:`N`
    pooled scores :math:`x_{(1)} \le \dots \le x_{(N)}`, is

    .. math::

        \text{IQM} = \frac{1}{N - 2c} \sum_{i=c+1}^{N-c} x_{(i)}, \qquad c = \lfloor N/4 \rfloor.

    Args:
        scores: task -> the scores of its runs (tasks may have different run counts).
        statistic: a key of :data:`AGGREGATE_STATISTICS`.
        reps: number of bootstrap replicates.
        seed: seed of the bootstrap, with ``name``.
        name: what is estimated (e.g. ``"mujoco/iqm/sd_ppo"``): each name draws its own numbers.

    Returns:
        ``(estimate, ci_low, ci_high)``.

    Examples:
        >>> aggregate_interval({"a": [0.0, 0.0, 0.0], "b": [1.0]}, "mean", reps=100)
        (0.25, 0.25, 0.25)
    """
    if statistic not in AGGREGATE_STATISTICS:
        raise ValueError(f"unknown statistic {statistic!r}: one of {sorted(AGGREGATE_STATISTICS)}")
    tasks = _task_arrays(scores)
    estimate, (low, high) = _rliable_interval(
        tasks, AGGREGATE_STATISTICS[statistic], reps, seed, name
    )
    return float(estimate[0]), float(low[0]), float(high[0])


def probability_of_improvement(
    x: Mapping[str, Sequence[float]],
    y: Mapping[str, Sequence[float]],
    reps: int = 5000,
    seed: int = 0,
    name: str = "",
) -> tuple[float, float, float, int]:
    r"""Average probability of improvement :math:`P(X > Y)` with its 95% interval, by rliable.

    .. math::

        P(X > Y) = \frac{1}{M} \sum_{m=1}^{M} \frac{1}{N_m K_m} \sum_{i=1}^{N_m} \sum_{j=1}^{K_m}
        \left( [x_{m,i} > y_{m,j}] + \tfrac12 [x_{m,i} = y_{m,j}] \right)

    over the :math:`M` tasks both ran (rliable's Mann-Whitney form). Each replicate resamples the
    runs of X and those of Y on each task separately.

    Args:
        x: task -> scores of X's runs.
        y: task -> scores of Y's runs.
        reps: number of bootstrap replicates.
        seed: seed of the bootstrap, with ``name``.
        name: what is estimated (each name draws its own numbers).

    Returns:
        ``(estimate, ci_low, ci_high, n_tasks)``.

    Examples:
        >>> probability_of_improvement({"a": [3.0, 4.0]}, {"a": [1.0, 3.0]}, reps=10)[0]
        0.875
    """
    metrics = _rliable()[1]
    tasks = [task for task in x if task in y and len(x[task]) and len(y[task])]
    if not tasks:
        raise ValueError(f"no task with scores for both: {sorted(x)} and {sorted(y)}")
    xs = [np.asarray(x[t], dtype=float).reshape(-1, 1) for t in tasks]
    ys = [np.asarray(y[t], dtype=float).reshape(-1, 1) for t in tasks]
    count = len(tasks)

    def average(*arrays: np.ndarray) -> np.ndarray:
        per_task = [
            metrics.probability_of_improvement(arrays[i], arrays[count + i]) for i in range(count)
        ]
        return np.array([np.mean(per_task)])

    estimate, (low, high) = _rliable_interval(xs + ys, average, reps, seed, name)
    return float(estimate[0]), float(low[0]), float(high[0]), count


def performance_profile(
    scores: Mapping[str, Sequence[float]],
    thresholds: np.ndarray,
    reps: int = 5000,
    seed: int = 0,
    name: str = "",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Performance profile (score distribution) with a 95% stratified-bootstrap band, by rliable.

    .. math::

        F(\tau) = \frac{1}{M} \sum_{m=1}^{M} \frac{1}{N_m} \sum_{i=1}^{N_m} [x_{m,i} > \tau]

    the fraction of runs scoring above :math:`\tau`, averaged over the :math:`M` tasks: rliable's
    score distribution (``create_performance_profile``) when every task has the same number of
    runs, and weighting each task equally when they do not.

    Args:
        scores: task -> the (normalised) scores of its runs.
        thresholds: the :math:`\tau` at which the profile is evaluated.
        reps: number of bootstrap replicates.
        seed: seed of the bootstrap, with ``name``.
        name: what is estimated (each name draws its own numbers).

    Returns:
        ``(profile, band_low, band_high)``, each of the shape of ``thresholds``.

    Examples:
        >>> performance_profile({"a": [0.2, 0.8]}, np.array([0.0, 0.5, 1.0]), reps=10)[0].tolist()
        [1.0, 0.5, 0.0]
    """
    tasks = _task_arrays(scores)
    taus = np.asarray(thresholds, dtype=float)

    def profile(*arrays: np.ndarray) -> np.ndarray:
        return np.mean([(task > taus[None, :]).mean(axis=0) for task in arrays], axis=0)

    estimate, band = _rliable_interval(tasks, profile, reps, seed, name)
    return estimate, band[0], band[1]


def bootstrap_mean_interval(
    values: Sequence[float] | np.ndarray,
    reps: int = 5000,
    seed: int = 0,
    name: str = "",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Mean over runs and its 95% bootstrap interval, per column, ignoring NaN.

    For runs :math:`x_1, \dots, x_n` of one task (one stratum), each replicate :math:`b` draws
    :math:`n` runs with replacement, :math:`\bar x^{*b} = \frac1n \sum_i x^{*b}_i`; the interval
    is the 2.5% and 97.5% percentiles of :math:`\bar x^{*1}, \dots, \bar x^{*B}` (rliable's
    stratified bootstrap restricted to one task, vectorised over the replicates). For
    ``(n_runs, n_points)`` curves the runs are resampled as whole rows and each column's mean
    skips NaN (points a run did not reach); a column without any value gives NaN.

    Args:
        values: ``(n_runs,)`` or ``(n_runs, n_points)``.
        reps: number of bootstrap replicates.
        seed: seed of the bootstrap, with ``name``.
        name: what is estimated (each name draws its own numbers).

    Returns:
        ``(mean, ci_low, ci_high)``, each of shape ``()`` for 1-D values, ``(n_points,)`` else.

    Examples:
        >>> [float(v) for v in bootstrap_mean_interval([2.0, 2.0, 2.0], reps=50)]
        [2.0, 2.0, 2.0]
    """
    array = np.asarray(values, dtype=float)
    if array.ndim not in (1, 2) or array.shape[0] == 0:
        raise ValueError(f"values must be (n_runs,) or (n_runs, n_points), got {array.shape}")
    columns = array.reshape(array.shape[0], -1)
    rng = np.random.default_rng(stream_seed(seed, name))
    indices = rng.integers(0, columns.shape[0], size=(reps, columns.shape[0]))
    with np.errstate(invalid="ignore"), _quiet_empty_slices():
        mean = np.nanmean(columns, axis=0)
        replicates = np.nanmean(columns[indices], axis=1)
        alpha = (1.0 - CONFIDENCE) / 2.0
        low, high = np.nanquantile(replicates, [alpha, 1.0 - alpha], axis=0)
    shape = array.shape[1:]
    return mean.reshape(shape), low.reshape(shape), high.reshape(shape)


def bootstrap_ratio_interval(
    numerator: np.ndarray,
    denominator: np.ndarray,
    reps: int = 5000,
    seed: int = 0,
    name: str = "",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Ratio of two means over runs, per column, and its 95% bootstrap interval.

    :math:`\bar x / \bar y` for the ``(n_x, n_points)`` curves ``numerator`` and the
    ``(n_y, n_points)`` curves ``denominator`` (NaN skipped as in
    :func:`bootstrap_mean_interval`); each replicate resamples the runs of each separately.

    Examples:
        >>> [float(v[0]) for v in bootstrap_ratio_interval(np.ones((2, 1)), 2 * np.ones((3, 1)))]
        [0.5, 0.5, 0.5]
    """
    x = np.asarray(numerator, dtype=float)
    y = np.asarray(denominator, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1] or not len(x) or not len(y):
        raise ValueError(f"curves must be (n_runs, n_points) alike, got {x.shape} and {y.shape}")
    rng = np.random.default_rng(stream_seed(seed, name))
    x_indices = rng.integers(0, len(x), size=(reps, len(x)))
    y_indices = rng.integers(0, len(y), size=(reps, len(y)))
    with np.errstate(invalid="ignore", divide="ignore"), _quiet_empty_slices():
        ratio = np.nanmean(x, axis=0) / np.nanmean(y, axis=0)
        replicates = np.nanmean(x[x_indices], axis=1) / np.nanmean(y[y_indices], axis=1)
        replicates[~np.isfinite(replicates)] = np.nan
        alpha = (1.0 - CONFIDENCE) / 2.0
        low, high = np.nanquantile(replicates, [alpha, 1.0 - alpha], axis=0)
    return ratio, low, high


@contextlib.contextmanager
def _quiet_empty_slices() -> Iterator[None]:
    """NaN for a column without values is the intended answer: no RuntimeWarning about it."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
        warnings.filterwarnings("ignore", "All-NaN slice encountered", RuntimeWarning)
        yield


def interpolate_on_grid(
    frames: Sequence[float | None] | np.ndarray,
    values: Sequence[float | None] | np.ndarray,
    grid: np.ndarray,
) -> np.ndarray:
    """A curve ``values(frames)`` interpolated linearly onto ``grid``; NaN outside its frame range.

    Points with a non-finite frame or value are dropped; for repeated frames the last value is used.

    Examples:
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
