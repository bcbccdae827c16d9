"""The report's tables (docs/reports.md, "Files written"): DataFrames, as CSV and Markdown."""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from torchrl_sd.report import stats
from torchrl_sd.report.cells import Cell, Cells, atari_reference_scores, env_key
from torchrl_sd.report.runs import Run
from torchrl_sd.run_schema import FINAL_WINDOW, METRIC_COLUMNS

#: A table spec: Markdown header -> the text of a row's cell.
Spec = dict[str, Callable[[dict[str, Any]], str]]
g3, thousands = "{:.3g}".format, "{:,.0f}".format


def method_note(reps: int, seed: int) -> str:
    """The line of every report file that names its definitions and its intervals' method."""
    return (
        "Definitions: docs/reports.md. Intervals: 95% percentile intervals over the resamples of "
        f"the runs, exact up to {stats.EXACT_LIMIT:,} resamples, else {reps} bootstrap resamples "
        f"seeded with {seed} and the scores."
    )


def frame(rows: list[dict[str, Any]] | list[tuple], columns: Sequence[str]) -> pd.DataFrame:
    """``rows`` as a DataFrame of ``columns`` holding the values as given (no casting)."""
    return pd.DataFrame(rows, columns=list(columns), dtype=object)


def format_number(value: float | None, like: float | None = None) -> str:
    """A number with decimals by the magnitude of ``like`` (default: itself); ``—`` for none.

    >>> format_number(177585.4), format_number(12.345), format_number(0.031), format_number(None)
    ('177585', '12.3', '0.031', '—')
    """
    if value is None or not math.isfinite(value):
        return "—"
    magnitude = abs(like if like is not None and math.isfinite(like) else value)
    decimals = 0 if magnitude >= 1000 else 1 if magnitude >= 10 else 2 if magnitude >= 1 else 3
    return f"{value:.{decimals}f}"


def interval_text(text: Callable[[float], str], estimate: float, low: float, high: float) -> str:
    """``estimate [low, high]``, each as ``text`` writes it."""
    return f"{text(estimate)} [{text(low)}, {text(high)}]"


def over_runs_text(values: list[float], text: Callable[[float], str], reps: int, seed: int) -> str:
    """The mean of the runs' ``values``; with 2 to 4 runs their range, from 5 on its interval."""
    if not values:
        return ""
    mean = float(np.mean(values))
    if len(values) == 1:
        return text(mean)
    if len(values) < 5:
        return f"{text(mean)} (range {text(min(values))}–{text(max(values))})"
    return interval_text(text, mean, *stats.mean_interval(values, reps, seed))


def kept_text(kept: float) -> str:
    """A kept fraction as docs/reports.md, "Page tables", writes it.

    >>> kept_text(1.0), kept_text(1 - 9.34e-6), kept_text(0.76401)
    ('1', '1 − 9.3e-6', '0.7640')
    """
    if kept == 1:
        return "1"
    if kept > 0.999:
        mantissa, exponent = f"{1 - kept:.1e}".split("e")
        return f"1 − {mantissa}e{int(exponent)}"
    return f"{kept:.4f}"


def write_csv(path: Path, table: pd.DataFrame) -> None:
    """Write a DataFrame: ``None``/NaN empty, bools ``true``/``false``, floats exact (repr)."""

    def text(v: Any) -> str:
        if v is None or isinstance(v, float) and not math.isfinite(v):
            return ""
        return (
            str(v).lower() if isinstance(v, bool) else repr(v) if isinstance(v, float) else str(v)
        )

    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerows(
            [table.columns, *([text(v) for v in row] for row in table.itertuples(index=False))]
        )


def markdown(table: pd.DataFrame, spec: Spec | None = None) -> str:
    """A Markdown table of ``table``'s rows through ``spec`` (default: its columns as they are).

    >>> print(markdown(pd.DataFrame({"a": [1]}), {"a": lambda r: str(r["a"]), "b": lambda r: "x|y"}))
    | a | b |
    | --- | --- |
    | 1 | x\\|y |
    """
    if spec is not None:
        rows = [[text(row) for text in spec.values()] for row in table.to_dict("records")]
        table = pd.DataFrame(rows, columns=list(spec))

    def line(cells: Sequence[Any]) -> str:  # one line per row
        return "| " + " | ".join(" ".join(str(c).split()).replace("|", "\\|") for c in cells) + " |"

    rows = table.itertuples(index=False)
    return "\n".join([line(table.columns), line(["---"] * len(table.columns)), *map(line, rows)])


RESULTS_COLUMNS: tuple[str, ...] = tuple(
    "env algo baseline n_seeds mean std n_failed better_than_baseline family n_unfinished "
    "frames_min frames_max eval_mean eval_std n_eval ci_low ci_high eval_ci_low eval_ci_high".split()
)
RUNS_COLUMNS: tuple[str, ...] = tuple(
    "path env algo seed status counted frames final_return final_eval_return reason wall_time "
    "machine commit".split()
)
FAMILY_TITLES = {"mujoco": "MuJoCo", "dmc": "DMControl", "atari": "Atari (raw scores)"}


def results_table(cells: Cells) -> pd.DataFrame:
    """One row per environment x algorithm, with :data:`RESULTS_COLUMNS`."""
    rows = [
        {"algo": c.label, "n_seeds": len(c.counted)}
        | {name: getattr(c, name) for name in RESULTS_COLUMNS if hasattr(c, name)}
        for c in cells.in_order()
    ]
    return frame(rows, RESULTS_COLUMNS)


def runs_table(runs: list[Run], include_unfinished: bool = False) -> pd.DataFrame:
    """One row per run, with :data:`RUNS_COLUMNS` (``machine``, ``commit``: from a record)."""
    rows = []
    for run in runs:
        record = run.record or {}
        git = record.get("git") or {}
        commit = git.get("commit")
        rows.append(
            {"path": str(run.path), "env": run.env, "algo": run.label, "seed": run.seed}
            | {"status": run.status, "counted": run.counted(include_unfinished)}
            | {"frames": run.final_frames, "final_return": run.final_return}
            | {"final_eval_return": run.final_eval_return}
            | {"reason": run.reason_not_counted(include_unfinished)}
            | {"wall_time": run.summary.get("wall_time")}
            | {"machine": (record.get("machine") or {}).get("cpu") if run.record else None}
            | {"commit": commit + "+changes" if commit and git.get("dirty") else commit}
        )
    return frame(rows, RUNS_COLUMNS)


def _cell_text(cell: Cell | None, evaluation: bool) -> str:
    """A cell of results.md at the mean's precision: ``mean [low, high]`` from 5 runs on,
    ``mean (range low–high)`` with 2 to 4 (their percentile interval is no 95% interval), and n."""
    if cell is None:
        return ""
    prefix = "eval_" if evaluation else ""
    mean, low, high = (getattr(cell, prefix + name) for name in ("mean", "ci_low", "ci_high"))
    text = format_number(mean)
    if mean is not None and cell.best_in_group and not evaluation:
        text = f"**{text}**"
    finals = [run.final_eval_return if evaluation else run.final_return for run in cell.counted]
    finals = [value for value in finals if value is not None and math.isfinite(value)]
    if mean is not None and 1 < len(finals) < 5:
        low, high = (format_number(f(finals), like=mean) for f in (min, max))
        text += f" (range {low}–{high})"
    elif mean is not None and low is not None and high is not None:
        text += f" [{format_number(low, like=mean)}, {format_number(high, like=mean)}]"
    if evaluation:
        return f"{text} (n={cell.n_eval})"
    flags = [f"n={len(cell.counted)}"]
    flags += [f"{cell.n_failed} failed"] * bool(cell.n_failed)
    flags += [f"{cell.n_unfinished} unfinished"] * bool(cell.n_unfinished)
    return f"{text} ({', '.join(flags)})"


def _family_tables(cells: Cells, heading: str, evaluation: bool = False) -> list[str]:
    """Per family, a heading and its table: environments as rows, labels as columns."""
    lines = []
    for family in cells.families():
        envs = cells.envs_in(family)
        labels = [la for la in cells.labels if any(cells.get(e, la) for e in envs)]
        if evaluation:
            envs = [e for e in envs if any((c := cells.get(e, la)) and c.n_eval for la in labels)]
        table = pd.DataFrame(
            [[env] + [_cell_text(cells.get(env, la), evaluation) for la in labels] for env in envs],
            columns=["env", *labels],
        )
        if envs:
            lines += ["", f"{heading} {FAMILY_TITLES.get(family, family)}", "", markdown(table)]
    return lines


#: The table of results.md's runs left out, from :func:`runs_table`'s rows.
LEFT_OUT_TABLE: Spec = {
    "run": lambda r: r["path"],
    "env": lambda r: r["env"] or "?",
    "algo": lambda r: r["algo"] or "?",
    "seed": lambda r: "?" if r["seed"] is None else str(r["seed"]),
    "status": lambda r: r["status"],
    "reason": lambda r: r["reason"] or "",
}


def render_results(cells: Cells, runs: list[Run]) -> str:
    """``results.md``: the table per family, the evaluation table, and the runs left out."""
    counted = [r.final_frames for r in runs if r.counted(cells.include_unfinished)]
    frames = [f for f in counted if f is not None]
    span = f"{min(frames):,.0f}" if frames else "unknown"
    if frames and min(frames) != max(frames):
        span += f" to {max(frames):,.0f}"
    which = (
        "completed runs and unfinished runs (`--include-unfinished`)"
        if cells.include_unfinished
        else 'completed runs (`summary.json` status `"completed"`)'
    )
    lines = [
        "# Results",
        "",
        f"Final return (a run's mean of its last {FINAL_WINDOW} train returns): per cell the mean "
        "over the counted runs, its interval (from 5 runs; with 2 to 4, their range) and n; **bold**: "
        "the highest mean of each group of a baseline and its variants. "
        + method_note(cells.reps, cells.seed),
        "",
        f"Counted: {which}. "
        + (f"Runs end at {span} frames." if counted else "**No run is counted.**"),
        *_family_tables(cells, "##"),
    ]
    if any(c.n_eval for c in cells.cells.values()):
        lines += ["", "## Final evaluation return", *_family_tables(cells, "###", evaluation=True)]
    left_out = [r for r in runs if not r.counted(cells.include_unfinished)]
    if left_out:
        table = runs_table(left_out, cells.include_unfinished)
        lines += ["", "## Runs not counted", "", markdown(table, LEFT_OUT_TABLE)]
    notes = cells.notes + [f"{r.path}: {w}" for r in runs for w in r.warnings]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"


def _diagnostic(*names: str, text: Callable[[float], str]) -> Callable[[dict[str, Any]], str]:
    """The cell of the row's diagnostics ``<name>_mean``, joined by `` / ``."""

    def cell(row: dict[str, Any]) -> str:
        values = [row["diagnostics"].get(f"{name}_mean") for name in names]
        return "—" if None in values else " / ".join(map(text, values))

    return cell


def _final_returns(row: dict[str, Any]) -> str:
    finals, cells = [run.final_return for run in row["cell"].counted], row["cells"]
    return over_runs_text(finals, f"{{:,.{row['digits']}f}}".format, cells.reps, cells.seed)


#: The columns of a page table: name -> the text of a row (its cell, name, diagnostics, digits).
PAGE_COLUMNS: Spec = {
    "task": lambda r: r["cell"].env,
    "algorithm": lambda r: r["algorithm"],
    "n": lambda r: str(len(r["cell"].counted)),
    "final return": _final_returns,
    "seeds' final returns": lambda r: "; ".join(
        f"{run.final_return:,.{r['digits']}f}"
        for run in sorted(r["cell"].counted, key=lambda x: x.seed or 0)
    ),
    "kept fraction": _diagnostic("kept_fraction", text=kept_text),
    "steps per iteration": _diagnostic("early_stop_step", text="{:#.4g}".format),
    "surrogate variance": _diagnostic("surrogate_variance", text="{:.3f}".format),
    "mean |r − 1|": _diagnostic("ratio_deviation", text="{:#.3g}".format),
    "mean |r − 1| after the step": _diagnostic("ratio_deviation_after", text="{:#.3g}".format),
    "log r max / min": _diagnostic("log_ratio_max", "log_ratio_min", text="{:.3f}".format),
    "log r max / min after the step": _diagnostic(
        "log_ratio_max_after", "log_ratio_min_after", text="{:.3f}".format
    ),
}


def _probability_text(cells: Cells, cell: Cell, versus: dict[str, Any]) -> str:
    """``P(row > baseline) [low, high]`` on the row's task alone; ``—`` without a baseline."""
    baseline = versus.get(cell.label, versus.get("*"))
    if isinstance(baseline, dict):
        baseline = baseline.get(cell.env)
    other = cells.get(cell.env, baseline) if baseline not in (None, cell.label) else None
    if other is None or not other.counted or not cell.counted:
        return "—"
    finals = cells.finals_by_task([cell.env])
    x, y = ({cell.env: finals[label][cell.env]} for label in (cell.label, baseline))
    estimate, low, high, _ = stats.probability_of_improvement(x, y, cells.reps, cells.seed)
    return interval_text("{:.2f}".format, estimate, low, high)


def check_page_tables(declarations: Any) -> None:
    """``ValueError`` naming the first page table declared wrong."""
    if not isinstance(declarations, list | tuple):
        raise ValueError(f"page tables must be a list, got {type(declarations).__name__}")
    for table in declarations:
        name = table.get("name") if isinstance(table, dict) else table
        if not isinstance(table, dict) or not {"name", "rows", "columns"} <= set(table):
            raise ValueError(f"page table {name!r}: needs name, rows and columns")
        if not isinstance(table["rows"], dict) or not isinstance(table["columns"], list):
            raise ValueError(f"page table {name!r}: rows is a mapping, columns a list")
        for column in table["columns"]:
            pair = isinstance(column, list) and len(column) == 2
            key = column if isinstance(column, str) else column[1] if pair else None
            if not isinstance(key, dict) and key not in PAGE_COLUMNS:
                raise ValueError(f"page table {name!r}: unknown column {column!r}")


def page_table(cells: Cells, diagnostic: pd.DataFrame, table: dict[str, Any]) -> str:
    """A declared table of a results page, as Markdown (docs/reports.md, "Page tables")."""
    named = list(table["rows"].values())
    for versus in (c[1] for c in table["columns"] if isinstance(c, list)):
        if isinstance(versus, dict):  # the baselines: labels, or task -> label
            named += [
                v for b in versus.values() for v in (b.values() if isinstance(b, dict) else [b])
            ]
    missing = list(dict.fromkeys(la for la in named if la is not None and la not in cells.labels))
    if missing:
        raise ValueError(f"page table {table['name']!r}: no run labelled {', '.join(missing)}")
    by_cell = {(row["env"], row["algo"]): row for row in diagnostic.to_dict("records")}
    rows = [
        {"cell": c, "cells": cells, "algorithm": name, "digits": table.get("digits", 0)}
        | {"diagnostics": by_cell.get((c.env, c.label), {})}
        for env in cells.envs
        for name, label in table["rows"].items()
        if (c := cells.get(env, label)) and c.counted
    ]
    spec: Spec = {}
    for column in table["columns"]:
        header, key = (column, column) if isinstance(column, str) else column
        if isinstance(key, dict):
            spec[header] = lambda r, versus=key: _probability_text(cells, r["cell"], versus)
        else:
            spec[header] = PAGE_COLUMNS[key]
    return markdown(pd.DataFrame(rows), spec) + "\n"


#: The per-run means over iterations of a metrics column (of its log for ``log_*``).
DIAGNOSTIC_SUMMARIES: tuple[str, ...] = tuple(
    "surrogate_variance ratio_mean_bias ratio_deviation log_ratio_max log_ratio_min kept_fraction "
    "early_stop_step ratio_deviation_after log_ratio_max_after log_ratio_min_after".split()
)
assert {name.removeprefix("log_") for name in DIAGNOSTIC_SUMMARIES} <= set(METRIC_COLUMNS)
DIAGNOSTICS_COLUMNS: tuple[str, ...] = ("env", "algo", "n_seeds") + tuple(
    f"{n}_{s}" for n in DIAGNOSTIC_SUMMARIES for s in ("mean", "std", "ci_low", "ci_high")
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
    """Per cell each diagnostic's mean, std and interval over runs of each run's mean (or log's)."""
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
            interval = stats.mean_interval(values, cells.reps, cells.seed)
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
                row = {"env": cell.env, "algo": cell.label, "seed": run.seed, "part": part + 1}
                row["frames_from"] = round(part * final / parts)
                row["frames_to"] = round((part + 1) * final / parts)
                row["iterations"] = int(index.sum())
                row["iterations_dropping"] = int((kept[index] < 1.0).sum())
                for key, (name, reduce) in PART_REDUCTIONS.items():
                    row[key] = _finite_or_none(run.column(name)[index], reduce)
                rows.append(row)
    return frame(rows, OVER_TRAINING_COLUMNS)


def _pooled_parts(table: pd.DataFrame, reps: int, seed: int) -> list[dict[str, Any]]:
    """The runs of each (env, algo, part) of :func:`dropout_over_training_table` pooled."""
    pooled = []
    for (env, algo, _), of in table.groupby(["env", "algo", "part"], sort=False):
        values = {name: [v for v in of[name] if v is not None] for name in of.columns}
        kept, least, first = values["kept_fraction_mean"], values["kept_fraction_min"], of.iloc[0]
        row = {"env": env, "algo": algo, "n": str(len(of))}
        row["frames"] = f"{first['frames_from']:,}-{first['frames_to']:,}"
        for name, header in OVER_TRAINING_MEANS.items():
            text = thousands if name == "train_return" else g3
            row[header] = over_runs_text(values[f"{name}_mean"], text, reps, seed)
        row["kept"] = kept_text(float(np.mean(kept))) if kept else ""
        row["least kept"] = kept_text(min(least)) if least else ""
        row["iterations dropping"] = f"{sum(of['iterations_dropping'])} of {sum(of['iterations'])}"
        for after, s in (("", ""), (" after the step", "_after")):
            low = min(values[f"ratio_min{s}_min"], default=None)
            high = max(values[f"ratio_max{s}_max"], default=None)
            text = "[" + ", ".join("" if v is None else g3(v) for v in (low, high)) + "]"
            row[f"kept ratio range{after}"] = "" if low is None and high is None else text
        pooled.append(row)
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


AGGREGATE_COLUMNS: tuple[str, ...] = tuple(
    "group normalisation metric algo baseline estimate ci_low ci_high n_tasks n_runs".split()
)
POI, MIN_MAX = "probability_of_improvement", "min-max normalised per task"


def aggregate_table(
    cells: Cells, reps: int = 5000, seed: int = 0, versus: Sequence[tuple[str, str]] = ()
) -> tuple[pd.DataFrame, list[str]]:
    """Rows of ``aggregates.csv`` and notes (docs/reports.md, "Files written")."""
    notes: list[str] = []
    reference = atari_reference_scores()
    groups = []  # per family, and MuJoCo+DMC: name, normalisation, label -> task -> scores
    for family in cells.families():
        raw = cells.finals_by_task(cells.envs_in(family))
        out: dict[str, dict[str, list[float]]] = {}
        for env in cells.envs_in(family):
            values = [v for by_env in raw.values() for v in by_env.get(env, [])]
            if not values:
                continue
            if family == "atari" and env_key(env) in reference:
                _, low, high = reference[env_key(env)]  # random and human
            else:
                if family == "atari":
                    notes.append(f"{env}: no reference scores, min-max normalised instead")
                low, high = min(values), max(values)
                if low == high:
                    notes.append(f"{env}: all final returns equal, left out of the aggregates")
                    continue
            for label, by_env in raw.items():
                if env in by_env:
                    out.setdefault(label, {})[env] = [(v - low) / (high - low) for v in by_env[env]]
        if out:
            groups.append((family, "human-normalised" if family == "atari" else MIN_MAX, out))
    non_atari = [group for group in groups if group[0] != "atari"]
    if len(non_atari) > 1:
        merged: dict[str, dict[str, list[float]]] = {}
        for _, _, scores in non_atari:
            for label, by_env in scores.items():
                merged.setdefault(label, {}).update(by_env)
        groups.append(("+".join(g[0] for g in non_atari), MIN_MAX, merged))
    compared = cells.ordered_pairs()
    for pair in versus:
        missing = [label for label in pair if label not in cells.labels]
        if missing:
            notes.append(f"--versus {pair[0]}:{pair[1]}: no run labelled {', '.join(missing)}")
        elif pair not in compared:
            compared.append(pair)
    rows: list[tuple] = []  # of AGGREGATE_COLUMNS
    for name, normalisation, by_label in groups:
        for label in (la for la in cells.labels if by_label.get(la)):
            scores, runs = by_label[label], sum(len(v) for v in by_label[label].values())
            for metric in ("iqm", "mean", "median"):
                interval = stats.aggregate_interval(scores, metric, reps, seed)
                rows.append(
                    (name, normalisation, metric, label, None, *interval, len(scores), runs)
                )
    poi_groups = [(f, cells.envs_in(f)) for f in cells.families()]
    poi_groups += [("all", cells.envs)] * (len(cells.families()) > 1)
    poi_groups += [(env, [env]) for env in cells.envs] * (len(cells.envs) > 1)
    for name, envs in poi_groups:
        raw = cells.finals_by_task(envs)
        for variant, baseline in compared:
            x, y = raw.get(variant, {}), raw.get(baseline, {})
            if common := set(x) & set(y):
                poi = stats.probability_of_improvement(x, y, reps, seed)  # with n_tasks
                runs = sum(len(x[t]) + len(y[t]) for t in common)
                rows.append((name, "none (raw final returns)", POI, variant, baseline, *poi, runs))
    return frame(rows, AGGREGATE_COLUMNS), notes


def _interval(row: dict[str, Any]) -> str:
    return interval_text("{:.3f}".format, row["estimate"], row["ci_low"], row["ci_high"])


#: The tables of ``aggregates.md``: a group's metrics per algorithm, and P(X > Y) per pair.
GROUP_TABLE = {
    "algo": lambda m: m["iqm"]["algo"],
    "tasks": lambda m: str(m["iqm"]["n_tasks"]),
    "runs": lambda m: str(m["iqm"]["n_runs"]),
} | {
    f"{name} [95% CI]": lambda m, key=key: _interval(m[key])
    for name, key in (("IQM", "iqm"), ("mean", "mean"), ("median", "median"))
}
POI_TABLE = {
    "pair": lambda r: f"P({r['algo']} > {r['baseline']})",
    "tasks": lambda r: str(r["n_tasks"]),
    "runs": lambda r: str(r["n_runs"]),
    "P(X > Y) [95% CI]": _interval,
}


def render_aggregates(table: pd.DataFrame, notes: list[str], reps: int, seed: int) -> str:
    """``aggregates.md``."""
    lines = ["# Aggregate statistics", "", method_note(reps, seed)]
    for group in dict.fromkeys(table["group"]):
        rows = table[table["group"] == group]
        by_algo: dict[str, dict[str, dict[str, Any]]] = {}
        for row in (r for r in rows.to_dict("records") if r["metric"] != POI):
            by_algo.setdefault(row["algo"], {})[row["metric"]] = row
        if by_algo:
            normalisation = next(iter(by_algo.values()))["iqm"]["normalisation"]
            metrics = markdown(pd.DataFrame(list(by_algo.values())), GROUP_TABLE)
            lines += ["", f"## {group}: {normalisation}", "", metrics]
        if len(poi := rows[rows["metric"] == POI]):
            lines += ["", f"### {group}: probability of improvement", "", markdown(poi, POI_TABLE)]
    if not len(table):
        lines += ["", "No counted runs: nothing to aggregate."]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"
