"""The files of a training run directory: their names, their columns, and what is read from them.

Torch-free and dependency-free, so that whatever writes run directories and whatever reads them
share one definition. A run directory (one Hydra job) holds:

* ``config.yaml``: the resolved configuration of the run (``algo``, ``env``, ``seed``, ...).
* ``metrics.csv``: one row per training iteration, with the columns of :data:`METRIC_COLUMNS`
  (a value that does not apply to the algorithm, such as ``kl`` for PPO, is left empty).
* ``checkpoints/last.pt``: the latest checkpoint, from which a run resumes.
* ``summary.json``: written when the run ends, with :data:`SUMMARY_FIELDS`; ``status`` is
  ``"completed"`` or ``"failed"`` (then ``error`` holds the message). A run directory without it
  is still running or was killed.
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
from collections.abc import Iterable
from pathlib import Path
from typing import Any

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.csv"
SUMMARY_FILE = "summary.json"
CHECKPOINT_FILE = "checkpoints/last.pt"

#: Columns of ``metrics.csv``, in order. Diagnostics are averaged over the iteration's
#: optimizer steps (see docs/theory.md); returns are undiscounted episode returns.
METRIC_COLUMNS: tuple[str, ...] = (
    "iteration",
    "frames",
    "wall_time",
    "train_return",
    "train_episodes",
    "eval_return",
    "learning_rate",
    "loss_objective",
    "loss_critic",
    "entropy",
    "kept_fraction",
    "surrogate_variance",
    "ratio_max",
    "ratio_min",
    "ratio_mean_bias",
    "ratio_deviation",
    "kl_approx",
    "clip_fraction",
    "ESS",
    "early_stop_step",
    "optimizer_steps",
    "kl",
    "line_search_steps",
    "step_accepted",
    "ratio_max_after",
    "ratio_min_after",
    "ratio_deviation_after",
)

#: Fields of ``summary.json``.
SUMMARY_FIELDS: tuple[str, ...] = (
    "status",
    "algo",
    "env",
    "seed",
    "frames",
    "iterations",
    "wall_time",
    "final_return",
    "final_eval_return",
    "peak_rss_mib",
    "error",
    "code",  # {"commit": ..., "dirty": ...} of the recipe's checkout, or None outside git
    "machine",  # CPU model, cores, platform and Python of the run's last segment
)

#: How many ``train_return`` values the final return averages.
FINAL_WINDOW = 10


def final_return(train_return: Iterable[float | None], window: int = FINAL_WINDOW) -> float | None:
    r"""The final return of a run: the mean of the last ``window`` values of its ``train_return``.

    .. math::

        R_\text{final} = \frac{1}{k} \sum_{i=m-k+1}^{m} R_i, \qquad k = \min(\text{window}, m)

    where :math:`R_1, \dots, R_m` are the rows of ``metrics.csv`` whose ``train_return`` has a
    value (an empty, NaN or infinite cell is skipped: an iteration in which no episode ended).
    ``summary.json``'s ``final_return`` and the report both use this definition.

    Args:
        train_return: the ``train_return`` column, one value (or ``None``) per iteration.
        window: how many values the mean takes (at most).

    Returns:
        The mean, or ``None`` when no row has a value.

    Examples:
        >>> final_return([None, 1.0, 2.0, None, 4.0], window=2)
        3.0
        >>> final_return([None, float("nan")]) is None
        True
    """
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")
    values = [float(v) for v in train_return if v is not None and math.isfinite(v)][-window:]
    return sum(values) / len(values) if values else None


def final_eval_return(eval_return: Iterable[float | None]) -> float | None:
    """The final evaluation return of a run: ``eval_return`` of the last row, if it has one.

    An earlier evaluation is not taken instead: it was at fewer frames.

    Args:
        eval_return: the ``eval_return`` column, one value (or ``None``) per iteration.

    Returns:
        The last row's value, or ``None`` when it is empty, NaN or infinite.

    Examples:
        >>> final_eval_return([None, 5.0, 7.0]), final_eval_return([5.0, None])
        (7.0, None)
    """
    values = list(eval_return)
    last = values[-1] if values else None
    return float(last) if last is not None and math.isfinite(last) else None


def cpu_model() -> str:
    """The CPU model: ``model name`` of ``/proc/cpuinfo``, else ``platform.processor()``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_description() -> dict[str, Any]:
    """This machine: CPU model, logical cores, platform and Python (no host name)."""
    return {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
    }


def git_commit(path: Path) -> dict[str, Any] | None:
    """The commit of the git checkout holding ``path`` and whether it has changes; ``None`` if none."""
    where = path if path.is_dir() else path.parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(where), *args], capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}
