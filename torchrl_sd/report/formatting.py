"""The report's tables: DataFrames of rows, written as CSV, and one spec to write them as Markdown.

A table spec maps each Markdown column's header to the text of a row's cell; :func:`markdown`
applies it to a DataFrame's rows (or writes a DataFrame of texts, such as a pivot, as it is).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

#: A table spec: Markdown header -> the text of a row's cell.
Spec = dict[str, Callable[[dict[str, Any]], str]]


def frame(rows: list[dict[str, Any]], columns: Sequence[str]) -> pd.DataFrame:
    """``rows`` as a DataFrame of ``columns`` holding the values as given (no casting)."""
    return pd.DataFrame(rows, columns=list(columns), dtype=object)


def records(table: pd.DataFrame) -> list[dict[str, Any]]:
    """The rows of a DataFrame as dicts."""
    return table.to_dict("records")


def format_number(value: float | None, like: float | None = None) -> str:
    """A number with a precision chosen by the magnitude of ``like`` (default: the value itself).

    Examples:
        >>> format_number(177585.4), format_number(2869.25), format_number(12.345), format_number(0.031)
        ('177585', '2869', '12.3', '0.031')
        >>> format_number(None)
        '—'
    """
    if value is None or not math.isfinite(value):
        return "—"
    magnitude = abs(like if like is not None and math.isfinite(like) else value)
    decimals = 0 if magnitude >= 1000 else 1 if magnitude >= 10 else 2 if magnitude >= 1 else 3
    return f"{value:.{decimals}f}"


def mean_interval_text(
    mean: float | None, low: float | None, high: float | None, bold: bool = False
) -> str:
    """``mean [low, high]`` with the interval's precision that of the mean; ``—`` without a mean.

    Examples:
        >>> mean_interval_text(1133.3, 1000.0, 1300.0), mean_interval_text(5.0, None, None, bold=True)
        ('1133 [1000, 1300]', '**5.00**')
    """
    text = format_number(mean)
    if mean is not None and bold:
        text = f"**{text}**"
    if mean is not None and low is not None and high is not None:
        text += f" [{format_number(low, like=mean)}, {format_number(high, like=mean)}]"
    return text


def estimate_interval_text(row: dict[str, Any], percent: bool = False) -> str:
    """An aggregate row's ``estimate [ci_low, ci_high]``, 3 decimals or whole percent.

    Examples:
        >>> estimate_interval_text({"estimate": 0.5, "ci_low": 0.25, "ci_high": 0.75}, percent=True)
        '50% [25%, 75%]'
    """
    scale, unit, digits = (100.0, "%", 0) if percent else (1.0, "", 3)
    e, lo, hi = (f"{row[k] * scale:.{digits}f}{unit}" for k in ("estimate", "ci_low", "ci_high"))
    return f"{e} [{lo}, {hi}]"


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def write_csv(path: Path, table: pd.DataFrame) -> None:
    """Write a DataFrame; ``None`` and NaN -> empty, bools -> ``true``/``false``, floats exact."""
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(table.columns)
        writer.writerows([_csv_value(v) for v in row] for row in table.itertuples(index=False))


def markdown(table: pd.DataFrame, spec: Spec | None = None) -> str:
    """A GitHub-flavoured Markdown table of ``table``'s rows through ``spec`` (``|`` escaped).

    Without a spec, the DataFrame's columns are the headers and its values the cells.

    Examples:
        >>> print(markdown(pd.DataFrame({"a": [1]}), {"a": lambda r: str(r["a"]), "b": lambda r: "x|y"}))
        | a | b |
        | --- | --- |
        | 1 | x\\|y |
    """
    if spec is not None:
        table = pd.DataFrame(
            [[text(row) for text in spec.values()] for row in records(table)], columns=list(spec)
        )

    def line(cells: Sequence[Any]) -> str:  # one line per row
        return "| " + " | ".join(" ".join(str(c).split()).replace("|", "\\|") for c in cells) + " |"

    rows = table.itertuples(index=False)
    return "\n".join([line(table.columns), line(["---"] * len(table.columns)), *map(line, rows)])
