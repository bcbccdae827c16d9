"""The diagnostics table: per environment and algorithm, each run's mean of the logged diagnostics.

The diagnostics are those of sample dropout: the variance of the surrogate objective over the kept
samples, the range and the mean bias of the probability ratios, the kept fraction and ESPO's
early-stop step, and, for runs with ``diagnostics.after_step=true``, the ratio deviation and range
after each step (``metrics.csv`` columns; see ``docs/theory.md``).

The table of dropout over training cuts each run into equal parts of its frames and says, part by
part, how much the mask kept and how far the ratios went: whether the mask acts, and when.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from torchrl_sd.report import prose
from torchrl_sd.report.cells import Cells, mean_interval
from torchrl_sd.report.formatting import markdown_table
from torchrl_sd.report.runs import Run

#: The per-run summaries in ``diagnostics.csv``: the mean over the run's iterations of a
#: ``metrics.csv`` column, or of its log for ``log_*``.
DIAGNOSTIC_SUMMARIES: tuple[str, ...] = (
    "surrogate_variance",
    "ratio_mean_bias",
    "ratio_deviation",
    "log_ratio_max",
    "log_ratio_min",
    "kept_fraction",
    "early_stop_step",
    "ratio_deviation_after",
    "log_ratio_max_after",
    "log_ratio_min_after",
)
#: The statistics of each summary over the runs of a cell, as ``<name>_<statistic>`` columns.
SUMMARY_STATISTICS: tuple[str, ...] = ("mean", "std", "ci_low", "ci_high")
#: The table of dropout over training cuts each run into this many equal parts of its frames.
TRAINING_PARTS = 10
#: The columns of ``dropout_over_training.csv``: one row per counted run and part.
OVER_TRAINING_COLUMNS: tuple[str, ...] = (
    "env",
    "algo",
    "seed",
    "part",
    "frames_from",
    "frames_to",
    "iterations",
    "kept_fraction_mean",
    "kept_fraction_min",
    "iterations_dropping",
    "ratio_max_max",
    "ratio_min_min",
    "ratio_max_after_max",
    "ratio_min_after_min",
)


def run_diagnostic(run: Run, name: str) -> float | None:
    """The mean over ``run``'s iterations of diagnostic ``name`` (``None`` if never logged)."""
    if name.startswith("log_"):
        column = run.column(name.removeprefix("log_"))
        with np.errstate(divide="ignore", invalid="ignore"):
            values = np.log(column)
    else:
        values = run.column(name)
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else None


def diagnostics_rows(cells: Cells) -> list[dict[str, Any]]:
    """One row per environment and algorithm: each diagnostic's mean, std and interval over runs."""
    rows = []
    for env in cells.envs:
        for label in cells.labels:
            cell = cells.get(env, label)
            if cell is None or not cell.counted:
                continue
            row: dict[str, Any] = {"env": env, "algo": label, "n_seeds": len(cell.counted)}
            for name in DIAGNOSTIC_SUMMARIES:
                values = [v for run in cell.counted if (v := run_diagnostic(run, name)) is not None]
                row[f"{name}_mean"] = float(np.mean(values)) if values else None
                row[f"{name}_std"] = float(np.std(values, ddof=1)) if len(values) > 1 else None
                row[f"{name}_ci_low"], row[f"{name}_ci_high"] = mean_interval(
                    values, cells.reps, cells.seed, f"{env}/{label}/{name}"
                )
            rows.append(row)
    return rows


def training_part(frames: np.ndarray, final_frames: float, parts: int) -> np.ndarray:
    """The part (0 to ``parts - 1``) of a run each iteration falls in, by its frames.

    Part ``p`` holds the iterations that end in ``(p, p + 1] * final_frames / parts``.

    Examples:
        >>> training_part(np.array([100.0, 500.0, 501.0, 1000.0]), 1000.0, 2).tolist()
        [0, 0, 1, 1]
    """
    part = np.ceil(frames * parts / final_frames).astype(int) - 1
    return np.clip(part, 0, parts - 1)


def _extreme(values: np.ndarray, reduce: Any) -> float | None:
    finite = values[np.isfinite(values)]
    return float(reduce(finite)) if finite.size else None


def dropout_over_training_rows(cells: Cells, parts: int = TRAINING_PARTS) -> list[dict[str, Any]]:
    """Rows of ``dropout_over_training.csv`` (:data:`OVER_TRAINING_COLUMNS`).

    Per counted run that logs a kept fraction, per part of its frames: the mean and the least of
    its iterations' kept fractions, how many iterations dropped a sample (kept fraction below 1),
    and the largest ``ratio_max`` and least ``ratio_min`` of its iterations, at the loss and (with
    ``diagnostics.after_step=true``) after the step. An iteration's value of each column is
    already the mean over its optimizer steps.
    """
    rows = []
    for env in cells.envs:
        for label in cells.labels:
            cell = cells.get(env, label)
            for run in sorted(cell.counted if cell else [], key=lambda r: r.seed or 0):
                kept = run.column("kept_fraction")
                frames = run.column("frames")
                if not np.isfinite(kept).any():
                    continue
                final = float(np.nanmax(frames))
                part_of = training_part(frames, final, parts)
                for part in range(parts):
                    index = part_of == part
                    row: dict[str, Any] = {
                        "env": env,
                        "algo": label,
                        "seed": run.seed,
                        "part": part + 1,
                        "frames_from": round(part * final / parts),
                        "frames_to": round((part + 1) * final / parts),
                        "iterations": int(index.sum()),
                        "kept_fraction_mean": _extreme(kept[index], np.mean),
                        "kept_fraction_min": _extreme(kept[index], np.min),
                        "iterations_dropping": int((kept[index] < 1.0).sum()),
                    }
                    for name in ("ratio_max", "ratio_max_after"):
                        row[f"{name}_max"] = _extreme(run.column(name)[index], np.max)
                    for name in ("ratio_min", "ratio_min_after"):
                        row[f"{name}_min"] = _extreme(run.column(name)[index], np.min)
                    rows.append(row)
    return rows


def _fraction_text(value: float | None) -> str:
    if value is None:
        return ""
    return "1" if value == 1.0 else f"1 - {1.0 - value:.2g}" if value > 0.99 else f"{value:.4g}"


def _range_text(lows: list[float | None], highs: list[float | None]) -> str:
    low = min((v for v in lows if v is not None), default=None)
    high = max((v for v in highs if v is not None), default=None)
    if low is None and high is None:
        return ""
    return "[" + ", ".join("" if v is None else f"{v:.3g}" for v in (low, high)) + "]"


def render_over_training(rows: list[dict[str, Any]]) -> str:
    """The section of ``diagnostics.md`` on dropout over training: runs of a cell pooled."""
    lines = ["", "# Sample dropout over training", "", prose.OVER_TRAINING_DEFINITION]
    cells = dict.fromkeys((row["env"], row["algo"]) for row in rows)
    for env in dict.fromkeys(env for env, _ in cells):
        table = []
        for algo in (a for e, a in cells if e == env):
            for part in dict.fromkeys(row["part"] for row in rows):
                of = [r for r in rows if (r["env"], r["algo"], r["part"]) == (env, algo, part)]
                kept = [r["kept_fraction_mean"] for r in of if r["kept_fraction_mean"] is not None]
                dropping = sum(r["iterations_dropping"] for r in of)
                ranges = [
                    _range_text(
                        [r[f"ratio_min{suffix}_min"] for r in of],
                        [r[f"ratio_max{suffix}_max"] for r in of],
                    )
                    for suffix in ("", "_after")
                ]
                least = [v for r in of if (v := r["kept_fraction_min"]) is not None]
                table.append(
                    [
                        algo,
                        str(len(of)),
                        f"{of[0]['frames_from']:,}-{of[0]['frames_to']:,}",
                        _fraction_text(float(np.mean(kept)) if kept else None),
                        _fraction_text(min(least) if least else None),
                        f"{dropping} of {sum(r['iterations'] for r in of)}",
                        *ranges,
                    ]
                )
        header = ["algo", "n", "frames", "kept", "least kept", "iterations dropping"]
        header += ["ratio range", "ratio range after the step"]
        lines += ["", f"## {env}", "", markdown_table(header, table)]
    return "\n".join(lines) + "\n"


def diagnostics_columns() -> tuple[str, ...]:
    """The columns of ``diagnostics.csv``."""
    stats_columns = [f"{n}_{s}" for n in DIAGNOSTIC_SUMMARIES for s in SUMMARY_STATISTICS]
    return ("env", "algo", "n_seeds", *stats_columns)


def _summary_text(row: dict[str, Any], name: str) -> str:
    mean, low, high = (row[f"{name}_{s}"] for s in ("mean", "ci_low", "ci_high"))
    if mean is None:
        return ""
    return f"{mean:.3g}" if low is None else f"{mean:.3g} [{low:.3g}, {high:.3g}]"


def render_diagnostics(rows: list[dict[str, Any]], reps: int = 5000) -> str:
    """``diagnostics.md``: per environment, one row per algorithm, the logged diagnostics."""
    lines = ["# Diagnostics", "", prose.DIAGNOSTICS_DEFINITION.format(reps=reps)]
    for env in dict.fromkeys(row["env"] for row in rows):
        env_rows = [row for row in rows if row["env"] == env]
        names = [
            n for n in DIAGNOSTIC_SUMMARIES if any(r[f"{n}_mean"] is not None for r in env_rows)
        ]
        table = [
            [row["algo"], str(row["n_seeds"]), *(_summary_text(row, n) for n in names)]
            for row in env_rows
        ]
        lines += ["", f"## {env}", "", markdown_table(["algo", "n", *names], table)]
    return "\n".join(lines) + "\n"
