"""Argument checks, the one home of every "bad value" error of the package.

Each raises ``ValueError`` naming the argument and the offending value in one line. The losses,
the hook and the criteria call them on their arguments; the recipes' configuration check calls
the same ones with the configuration's dotted names.
"""

from __future__ import annotations

import math
from typing import Any


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_positive(name: str, value: Any, *, allow_none: bool = False) -> None:
    """Raise unless ``value`` is a finite number > 0 (or ``None`` when ``allow_none``).

    Examples:
        >>> check_positive("lr", 0.0)
        Traceback (most recent call last):
        ...
        ValueError: lr must be a positive finite number, got 0.0.
    """
    if value is None and allow_none:
        return
    if not _is_number(value) or not 0 < value < math.inf:
        or_none = " or None" if allow_none else ""
        raise ValueError(f"{name} must be a positive finite number{or_none}, got {value!r}.")


def check_threshold(name: str, value: Any) -> None:
    """A dropout threshold: a finite number > 0, or ``None`` (no dropout)."""
    check_positive(name, value, allow_none=True)


def check_positive_int(name: str, value: Any) -> None:
    """Raise unless ``value`` is an integer >= 1 (``True`` is not one)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}.")


def check_fraction(name: str, value: Any, *, include_one: bool = True) -> None:
    """Raise unless ``value`` is a number in ``(0, 1]`` (``(0, 1)`` without ``include_one``)."""
    if not _is_number(value) or not (0 < value <= 1 if include_one else 0 < value < 1):
        interval = "(0, 1]" if include_one else "(0, 1)"
        raise ValueError(f"{name} must be a number in {interval}, got {value!r}.")


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    """Raise unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}.")


def check_bool(name: str, value: Any) -> None:
    """Raise unless ``value`` is ``True`` or ``False``."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}.")


def check_adaptation_band(factor: Any, tolerance: Any) -> None:
    """Raise unless an adaptive rule's ``factor`` is > 1 and its ``tolerance`` >= 1 (finite).

    Examples:
        >>> check_adaptation_band(1.5, 0.5)
        Traceback (most recent call last):
        ...
        ValueError: tolerance must be at least 1, got 0.5.
    """
    if not _is_number(factor) or not 1 < factor < math.inf:
        raise ValueError(f"factor must be greater than 1, got {factor!r}.")
    if not _is_number(tolerance) or not 1 <= tolerance < math.inf:
        raise ValueError(f"tolerance must be at least 1, got {tolerance!r}.")
