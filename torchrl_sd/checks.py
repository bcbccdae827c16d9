"""Argument checks, the one home of every "bad value" error of the package.

Each raises ``ValueError`` naming the argument and the offending value in one line. The losses,
the hook and the criteria call them on their arguments; the recipes' configuration check calls
the same ones with the configuration's dotted names.
"""

from __future__ import annotations

import difflib
import math
import sys
from collections.abc import Iterable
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
    """A dropout threshold: a finite number > 0, a one-element tensor holding one, or ``None``.

    Examples:
        >>> check_threshold("delta", -3.0)
        Traceback (most recent call last):
        ...
        ValueError: delta must be a positive finite number (a float or a one-element tensor), a dropout criterion or None, got -3.0.
    """
    number = value
    # a tensor exists only once torch is imported; the torch-free callers never import it
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(value, torch.Tensor):
        is_real = value.numel() == 1 and not value.is_complex() and value.dtype != torch.bool
        number = value.item() if is_real else None
    if value is None or (_is_number(number) and 0 < number < math.inf):
        return
    raise ValueError(
        f"{name} must be a positive finite number (a float or a one-element tensor), a dropout "
        f"criterion or None, got {value!r}."
    )


def check_keywords(
    owner: str, given: Iterable[str], accepted: Iterable[str], hints: dict[str, str] | None = None
) -> None:
    """Raise ``TypeError`` for the first of ``given`` not in ``accepted``, naming the nearest.

    The nearest name is ``hints[name]`` when given (a name another loss uses for the same
    thing, such as ``delta`` for ``rho``), otherwise the closest accepted name by
    :func:`difflib.get_close_matches`.

    Examples:
        >>> check_keywords("SDTRPOLoss", ["delta"], ["rho", "max_kl"], {"delta": "rho"})
        Traceback (most recent call last):
        ...
        TypeError: SDTRPOLoss got an unexpected keyword argument 'delta'; did you mean 'rho'?
    """
    accepted = sorted(set(accepted))
    for name in given:
        if name in accepted:
            continue
        nearest = (hints or {}).get(name)
        if nearest is None:
            close = difflib.get_close_matches(name, accepted, n=1, cutoff=0.0)
            nearest = close[0] if close else None
        suggestion = f"; did you mean {nearest!r}?" if nearest is not None else "."
        raise TypeError(f"{owner} got an unexpected keyword argument {name!r}{suggestion}")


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
