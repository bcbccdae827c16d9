"""Dropout indicators of sample dropout (see docs/theory.md).

Each function is pure and returns a boolean tensor of the shape of its input: ``True`` marks a
sample that is *kept* in the objective. The masks are computed without gradient (the paper's
stop-gradient): they select samples, they are never differentiated.
"""

from __future__ import annotations

from typing import Literal

import torch

Side = Literal["both", "left", "right"]
OnEmpty = Literal["keep_all", "skip"]

SIDES: tuple[str, ...] = ("both", "left", "right")
ON_EMPTY: tuple[str, ...] = ("keep_all", "skip")


def check_threshold(name: str, value: float | None) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is ``None`` or a finite number > 0."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a positive number or None, got {value!r}.")
    if not value > 0 or value == float("inf"):
        raise ValueError(f"{name} must be a positive finite number or None, got {value!r}.")


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}.")


@torch.no_grad()
def ratio_dropout_mask(log_ratio: torch.Tensor, delta: float, side: Side = "both") -> torch.Tensor:
    """The ratio-based dropout indicator (paper eq. ``dropout_indicator`` and its ablations).

    With ``r = exp(log_ratio)`` a sample is kept when

    * ``side="both"`` (SD): ``|r - 1| < delta``;
    * ``side="left"`` (LSD, drops ratios that are too small): ``1 - r < delta``;
    * ``side="right"`` (RSD, drops ratios that are too large): ``r - 1 < delta``.

    Args:
        log_ratio: ``log pi(a|s) - log pi_old(a|s)`` per sample.
        delta: the dropout threshold, > 0.
        side: which deviations are dropped.

    Examples:
        >>> import torch
        >>> log_ratio = torch.tensor([0.0, 0.5, -0.5]).log1p()  # r = 1, 1.5, 0.5
        >>> ratio_dropout_mask(log_ratio, delta=0.25)
        tensor([ True, False, False])
        >>> ratio_dropout_mask(log_ratio, delta=0.25, side="left")
        tensor([ True,  True, False])
        >>> ratio_dropout_mask(log_ratio, delta=0.25, side="right")
        tensor([ True, False,  True])
    """
    check_threshold("delta", delta)
    check_choice("side", side, SIDES)
    deviation = log_ratio.detach().exp() - 1
    if side == "both":
        return deviation.abs() < delta
    if side == "left":
        return -deviation < delta
    return deviation < delta


@torch.no_grad()
def kl_dropout_mask(kl: torch.Tensor, rho: float) -> torch.Tensor:
    """The KL-based dropout indicator (paper eq. ``kl_based_dropout_indicator``): ``KL_i < rho``.

    Args:
        kl: per-sample ``KL(pi_old(.|s_i) || pi(.|s_i))`` (see
            :func:`torchrl_sd.stats.per_sample_kl`).
        rho: the dropout threshold, > 0.

    Examples:
        >>> import torch
        >>> kl_dropout_mask(torch.tensor([0.0, 0.005, 0.02]), rho=0.01)
        tensor([ True,  True, False])
    """
    check_threshold("rho", rho)
    return kl.detach() < rho


def apply_on_empty(
    keep: torch.Tensor, valid: torch.Tensor | None, on_empty: OnEmpty
) -> torch.Tensor:
    """Combine a dropout mask with a validity mask and resolve the all-dropped case.

    The result keeps the samples that are both valid and kept. When no valid sample is kept,
    ``on_empty="keep_all"`` keeps every valid sample (the authors' release), ``"skip"`` keeps
    none (the losses are then exactly zero). No host synchronisation is needed.

    Args:
        keep: the dropout mask.
        valid: TorchRL's validity mask of the same shape, or ``None`` when every sample is valid.
        on_empty: ``"keep_all"`` or ``"skip"``.

    Examples:
        >>> import torch
        >>> none_kept = torch.tensor([False, False, False])
        >>> valid = torch.tensor([True, True, False])
        >>> apply_on_empty(none_kept, valid, "keep_all")
        tensor([ True,  True, False])
        >>> apply_on_empty(none_kept, valid, "skip")
        tensor([False, False, False])
    """
    check_choice("on_empty", on_empty, ON_EMPTY)
    kept = keep if valid is None else keep & valid
    if on_empty == "skip":
        return kept
    fallback = torch.ones_like(kept) if valid is None else valid
    return torch.where(kept.any(), kept, fallback)
