"""Writing the report's tables: numbers, intervals, Markdown tables and CSV files."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any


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
    scale, unit = (100.0, "%") if percent else (1.0, "")
    e, lo, hi = (row[k] * scale for k in ("estimate", "ci_low", "ci_high"))
    digits = 0 if percent else 3
    return f"{e:.{digits}f}{unit} [{lo:.{digits}f}{unit}, {hi:.{digits}f}{unit}]"


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def write_csv(path: Path, columns: Sequence[str], rows: list[dict[str, Any]]) -> None:
    """Write ``rows`` (dicts) with ``columns``; ``None`` -> empty, bools -> ``true``/``false``."""
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_csv_value(row.get(column)) for column in columns])


def markdown_table(header: Sequence[str], rows: list[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table (``|`` in cells escaped).

    Examples:
        >>> print(markdown_table(["a", "b"], [["1", "x|y"]]))
        | a | b |
        | --- | --- |
        | 1 | x\\|y |
    """

    def clean(cell: object) -> str:
        return " ".join(str(cell).split()).replace("|", "\\|")  # one line per row

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(clean(c) for c in cells) + " |"

    return "\n".join([line(header), line(["---"] * len(header)), *map(line, rows)])
