"""``diagnostics.md``/``.csv`` and ``dropout_over_training.csv``/``.md`` (docs/reports.md)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from torchrl_sd.report.cells import Cells
from torchrl_sd.report.stats import mean_interval
from torchrl_sd.report.tables import (
    frame,
    g3,
    interval_text,
    kept_text,
    markdown,
    method_note,
    over_runs_text,
    thousands,
)
from torchrl_sd.run_schema import METRIC_COLUMNS

#: The per-run means over iterations of a metrics column (of its log for ``log_*``).
DIAGNOSTIC_SUMMARIES: tuple[str, ...] = tuple(
    "surrogate_variance ratio_mean_bias ratio_deviation log_ratio_max log_ratio_min kept_fraction "
    "early_stop_step ratio_deviation_after log_ratio_max_after log_ratio_min_after".split()
)
assert {name.removeprefix("log_") for name in DIAGNOSTIC_SUMMARIES} <= set(METRIC_COLUMNS)
SUMMARY_STATISTICS: tuple[str, ...] = ("mean", "std", "ci_low", "ci_high")
DIAGNOSTICS_COLUMNS: tuple[str, ...] = (
    "env",
    "algo",
    "n_seeds",
    *(f"{n}_{s}" for n in DIAGNOSTIC_SUMMARIES for s in SUMMARY_STATISTICS),
)
TRAINING_PARTS = 10
#: The metrics columns over all samples averaged over a part's iterations, with their headers.
OVER_TRAINING_MEANS: dict[str, str] = {
    "train_return": "return",
    "surrogate_variance": "surrogate variance",
    "ratio_deviation": "mean |r − 1|",
    "ratio_deviation_after": "mean |r − 1| after the step",
}
#: The columns of a part reduced over its iterations: name -> (metrics column, reduction).
PART_REDUCTIONS: dict[str, tuple[str, Any]] = {
    "kept_fraction_mean": ("kept_fraction", np.mean),
    "kept_fraction_min": ("kept_fraction", np.min),
    "ratio_max_max": ("ratio_max", np.max),
    "ratio_min_min": ("ratio_min", np.min),
    "ratio_max_after_max": ("ratio_max_after", np.max),
    "ratio_min_after_min": ("ratio_min_after", np.min),
} | {f"{name}_mean": (name, np.mean) for name in OVER_TRAINING_MEANS}
OVER_TRAINING_COLUMNS: tuple[str, ...] = (
    *"env algo seed part frames_from frames_to iterations kept_fraction_mean kept_fraction_min "
    "iterations_dropping ratio_max_max ratio_min_min ratio_max_after_max ratio_min_after_min".split(),
    *(f"{name}_mean" for name in OVER_TRAINING_MEANS),
)


def _finite_or_none(values: np.ndarray, reduce: Any) -> float | None:
    finite = values[np.isfinite(values)]
    return float(reduce(finite)) if finite.size else None


def diagnostics_table(cells: Cells) -> pd.DataFrame:
    """Per environment and algorithm, each diagnostic's mean, std and interval over runs: of each
    run's mean over its iterations (of the log for ``log_*``)."""
    rows = []
    for cell in (c for c in cells.in_order() if c.counted):
        row: dict[str, Any] = {"env": cell.env, "algo": cell.label, "n_seeds": len(cell.counted)}
        for name in DIAGNOSTIC_SUMMARIES:
            values = []
            for run in cell.counted:
                column = run.column(name.removeprefix("log_"))
                if name.startswith("log_"):
                    with np.errstate(divide="ignore", invalid="ignore"):
                        column = np.log(column)
                if (value := _finite_or_none(column, np.mean)) is not None:
                    values.append(value)
            row[f"{name}_mean"] = float(np.mean(values)) if values else None
            row[f"{name}_std"] = float(np.std(values, ddof=1)) if len(values) > 1 else None
            interval = mean_interval(values, cells.reps, cells.seed)
            row[f"{name}_ci_low"], row[f"{name}_ci_high"] = interval
        rows.append(row)
    return frame(rows, DIAGNOSTICS_COLUMNS)


def training_part(frames: np.ndarray, final_frames: float, parts: int) -> np.ndarray:
    """The part of each iteration: ``p`` holds frames in ``(p, p + 1] * final_frames / parts``.

    >>> training_part(np.array([100.0, 500.0, 501.0, 1000.0]), 1000.0, 2).tolist()
    [0, 0, 1, 1]
    """
    return np.clip(np.ceil(frames * parts / final_frames).astype(int) - 1, 0, parts - 1)


def dropout_over_training_table(cells: Cells, parts: int = TRAINING_PARTS) -> pd.DataFrame:
    """Rows of ``dropout_over_training.csv``: per counted run logging a kept fraction and part."""
    rows = []
    for cell in cells.in_order():
        for run in sorted(cell.counted, key=lambda r: r.seed or 0):
            kept, frames = run.column("kept_fraction"), run.column("frames")
            if not np.isfinite(kept).any():
                continue
            final = float(np.nanmax(frames))
            part_of = training_part(frames, final, parts)
            for part in range(parts):
                index = part_of == part
                rows.append(
                    {"env": cell.env, "algo": cell.label, "seed": run.seed, "part": part + 1}
                    | {"frames_from": round(part * final / parts)}
                    | {"frames_to": round((part + 1) * final / parts)}
                    | {"iterations": int(index.sum())}
                    | {"iterations_dropping": int((kept[index] < 1.0).sum())}
                    | {
                        key: _finite_or_none(run.column(name)[index], reduce)
                        for key, (name, reduce) in PART_REDUCTIONS.items()
                    }
                )
    return frame(rows, OVER_TRAINING_COLUMNS)


def _range_text(lows: list[float | None], highs: list[float | None]) -> str:
    low = min((v for v in lows if v is not None), default=None)
    high = max((v for v in highs if v is not None), default=None)
    if low is None and high is None:
        return ""
    return "[" + ", ".join("" if v is None else g3(v) for v in (low, high)) + "]"


def _pooled_parts(table: pd.DataFrame, reps: int, seed: int) -> list[dict[str, Any]]:
    """The runs of each (env, algo, part) of :func:`dropout_over_training_table` pooled."""
    parts: dict[tuple, list[dict[str, Any]]] = {}
    for row in table.to_dict("records"):
        parts.setdefault((row["env"], row["algo"], row["part"]), []).append(row)
    pooled = []
    for (env, algo, _), of in parts.items():

        def values(name: str, of: list[dict[str, Any]] = of) -> list[float]:
            return [r[name] for r in of if r[name] is not None]

        kept, least = values("kept_fraction_mean"), values("kept_fraction_min")
        frames = f"{of[0]['frames_from']:,}-{of[0]['frames_to']:,}"
        dropping = (
            f"{sum(r['iterations_dropping'] for r in of)} of {sum(r['iterations'] for r in of)}"
        )
        pooled.append(
            {"env": env, "algo": algo, "n": str(len(of)), "frames": frames}
            | {
                header: over_runs_text(
                    values(f"{name}_mean"),
                    (lambda v: thousands(v, 0)) if name == "train_return" else g3,
                    reps,
                    seed,
                )
                for name, header in OVER_TRAINING_MEANS.items()
            }
            | {"kept": kept_text(float(np.mean(kept))) if kept else ""}
            | {"least kept": kept_text(min(least)) if least else ""}
            | {"iterations dropping": dropping}
            | {
                header: _range_text(
                    [r[f"ratio_min{s}_min"] for r in of], [r[f"ratio_max{s}_max"] for r in of]
                )
                for header, s in (
                    ("kept ratio range", ""),
                    ("kept ratio range after the step", "_after"),
                )
            }
        )
    return pooled


def _summary_text(row: dict[str, Any], name: str) -> str:
    mean, low, high = (row[f"{name}_{s}"] for s in ("mean", "ci_low", "ci_high"))
    if mean is None:
        return ""
    return g3(mean) if low is None else interval_text(g3, mean, low, high)


def render_diagnostics(table: pd.DataFrame, reps: int, seed: int) -> str:
    """``diagnostics.md``: per environment the diagnostics of each cell."""
    lines = ["# Diagnostics", "", "Per cell the mean over its runs of each run's mean over its "]
    lines[-1] += "iterations, with its interval. " + method_note(reps, seed)
    for env in dict.fromkeys(table["env"]):
        rows = table[table["env"] == env]
        names = [n for n in DIAGNOSTIC_SUMMARIES if rows[f"{n}_mean"].notna().any()]
        spec = {"algo": lambda r: r["algo"], "n": lambda r: str(r["n_seeds"])}
        spec |= {n: lambda r, n=n: _summary_text(r, n) for n in names}
        lines += ["", f"## {env}", "", markdown(rows, spec)]
    return "\n".join(lines) + "\n"


def render_dropout_over_training(over_training: pd.DataFrame, reps: int, seed: int) -> str:
    """``dropout_over_training.md``: per environment the runs of each cell and part pooled."""
    lines = [
        "Each run cut into ten equal parts of its frames, the runs of a cell pooled: per part the "
        "mean over its iterations of the return, the surrogate variance and mean |r − 1| (before "
        "and after the step), over all samples, then over the runs; with 2 to 4 runs their range, "
        "from 5 on the interval of the mean. The kept ratio ranges (least ratio_min, largest "
        "ratio_max) are over the samples the mask keeps only (all of them without a mask). "
        + method_note(reps, seed)
    ]
    if not len(over_training):
        return lines[0] + "\n\nNo counted run logs a kept fraction.\n"
    pooled = pd.DataFrame(_pooled_parts(over_training, reps, seed))
    for env in dict.fromkeys(pooled["env"]):
        lines += ["", f"**{env}**", "", markdown(pooled[pooled["env"] == env].drop(columns="env"))]
    return "\n".join(lines) + "\n"
