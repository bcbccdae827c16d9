"""The diagnostics table: per environment and algorithm, each run's mean of the logged diagnostics.

The diagnostics are those of sample dropout: the variance of the surrogate objective over the kept
samples, the range and the mean bias of the probability ratios, the kept fraction and ESPO's
early-stop step, and, for runs with ``diagnostics.after_step=true``, the ratio deviation and range
after each step (``metrics.csv`` columns; see ``docs/theory.md``).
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
