"""Dropout indicators of sample dropout (Lin et al., arXiv:2302.02299, Section 4.2).

Each function is pure and returns a boolean tensor of the shape of its input: ``True`` marks a
sample that is *kept* in the objective. The masks are computed without gradient (the paper's
stop-gradient): they select samples, they are never differentiated.
"""

from __future__ import annotations

from typing import Literal

import torch

from torchrl_sd.checks import check_adaptation_band, check_choice, check_fraction, check_positive

Side = Literal["both", "left", "right"]
OnEmpty = Literal["keep_all", "skip"]

SIDES: tuple[str, ...] = ("both", "left", "right")
ON_EMPTY: tuple[str, ...] = ("keep_all", "skip")


@torch.no_grad()
def ratio_dropout_mask(
    log_ratio: torch.Tensor, delta: float | torch.Tensor, side: Side = "both"
) -> torch.Tensor:
    """The ratio-based dropout indicator (paper eq. ``dropout_indicator`` and its ablations).

    With ``r = exp(log_ratio)`` a sample is kept when

    * ``side="both"`` (SD): ``|r - 1| < delta``;
    * ``side="left"`` (LSD, drops ratios that are too small): ``1 - r < delta``;
    * ``side="right"`` (RSD, drops ratios that are too large): ``r - 1 < delta``.

    Args:
        log_ratio: ``log pi(a|s) - log pi_old(a|s)`` per sample.
        delta: the dropout threshold, > 0: a float, or a one-element tensor (a loss's
            ``delta`` buffer, checked when it is set, not here: that would synchronise).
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
    if not isinstance(delta, torch.Tensor):
        check_positive("delta", delta)
    return ratio_deviation(log_ratio, side) < delta


@torch.no_grad()
def kl_dropout_mask(kl: torch.Tensor, rho: float | torch.Tensor) -> torch.Tensor:
    """The KL-based dropout indicator (paper eq. ``kl_based_dropout_indicator``): ``KL_i < rho``.

    Args:
        kl: per-sample ``KL(pi_old(.|s_i) || pi(.|s_i))`` (see
            :func:`torchrl_sd.stats.per_sample_kl`).
        rho: the dropout threshold, > 0 (a float, or a one-element tensor as ``delta`` of
            :func:`ratio_dropout_mask`).

    Examples:
        >>> import torch
        >>> kl_dropout_mask(torch.tensor([0.0, 0.005, 0.02]), rho=0.01)
        tensor([ True,  True, False])
    """
    if not isinstance(rho, torch.Tensor):
        check_positive("rho", rho)
    return kl.detach() < rho


def apply_on_empty(
    keep: torch.Tensor, valid: torch.Tensor | None, on_empty: OnEmpty
) -> torch.Tensor:
    """Combine a dropout mask with a validity mask and resolve the all-dropped case.

    The result keeps the samples that are both valid and kept. When no valid sample is kept,
    ``on_empty="keep_all"`` keeps every valid sample (as the authors' release does,
    https://github.com/LinZichuan/sdpo), ``"skip"`` keeps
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


# -- criteria that read the ratio distribution (beyond the paper) ------------------------------


def ratio_deviation(log_ratio: torch.Tensor, side: Side = "both") -> torch.Tensor:
    """The deviation of ``r = exp(log_ratio)`` from 1 that a ``side`` of dropout penalises.

    ``|r - 1|`` for ``"both"``, ``max(1 - r, 0)`` for ``"left"`` (ratios that are too small),
    ``max(r - 1, 0)`` for ``"right"`` (too large). It is never negative; the paper's
    indicator, :func:`ratio_dropout_mask`, keeps the samples whose deviation is below ``delta``.

    Examples:
        >>> import torch
        >>> log_ratio = torch.tensor([0.0, 0.5, -0.5]).log1p()  # r = 1, 1.5, 0.5
        >>> ratio_deviation(log_ratio)
        tensor([0.0000, 0.5000, 0.5000])
        >>> ratio_deviation(log_ratio, side="right")
        tensor([0.0000, 0.5000, 0.0000])
    """
    check_choice("side", side, SIDES)
    deviation = log_ratio.detach().exp() - 1
    if side == "both":
        return deviation.abs()
    return (-deviation if side == "left" else deviation).clamp_min(0)


def _ranked(
    deviation: torch.Tensor, valid: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flattened deviations sorted ascending (invalid ones last, as ``inf``), the order, validity."""
    flat = deviation.flatten()
    flat_valid = torch.ones_like(flat, dtype=torch.bool) if valid is None else valid.flatten()
    ranked, order = torch.where(flat_valid, flat, torch.inf).sort(stable=True)
    return ranked, order, flat_valid[order]


@torch.no_grad()
def quantile_dropout_mask(
    log_ratio: torch.Tensor,
    q: float,
    side: Side = "both",
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Keep the share ``q`` of the samples with the smallest ratio deviation.

    With ``d_i`` the :func:`ratio_deviation` of the ``n`` valid samples and ``d_(k)`` the k-th
    smallest, a sample is kept when ``d_i <= d_(ceil(q * n))``: the ``ceil(q * n)`` least
    deviating samples and any tied with the last of them. Unlike a fixed ``delta`` it drops the
    same share of each minibatch whatever the scale of the ratios; one-sided, only samples that
    deviate on that side (``d_i > 0``) can be dropped. Invalid samples are marked kept here and
    removed by the loss's validity mask (:func:`apply_on_empty`).

    Args:
        log_ratio: ``log pi(a|s) - log pi_old(a|s)`` per sample.
        q: the kept share, in ``(0, 1]`` (``1`` keeps everything).
        side: which deviations are dropped.
        valid: the samples the quantile is taken over (``None``: every sample).

    Examples:
        >>> import torch
        >>> r = torch.tensor([1.0, 1.1, 0.7, 2.0, 1.05])
        >>> quantile_dropout_mask(r.log(), q=0.6)  # keeps the 3 deviations 0, 0.05, 0.1
        tensor([ True,  True, False, False,  True])
        >>> quantile_dropout_mask(r.log(), q=0.6, side="left")  # only r = 0.7 deviates left
        tensor([ True,  True, False,  True,  True])
    """
    check_fraction("q", q)
    return _quantile_kept(ratio_deviation(log_ratio, side), q, valid)


@torch.no_grad()
def kl_quantile_dropout_mask(
    kl: torch.Tensor, q: float, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Keep the share ``q`` of the states with the smallest KL (SD-TRPO's indicator by quantile).

    With ``KL_i = KL(pi_old(.|s_i) || pi(.|s_i))`` over the ``n`` valid states and ``KL_(k)`` the
    k-th smallest, a state is kept when ``KL_i <= KL_(ceil(q * n))``: the quantile form of the
    paper's ``KL_i < rho`` (:func:`kl_dropout_mask`), which drops about ``1 - q`` of the batch
    whatever the size of the step. The loss ANDs the result with its validity mask.

    Args:
        kl: per-state KL, >= 0 (see :func:`torchrl_sd.stats.per_sample_kl`).
        q: the kept share, in ``(0, 1]``.
        valid: the states the quantile is taken over (``None``: every state).

    Examples:
        >>> import torch
        >>> kl_quantile_dropout_mask(torch.tensor([0.0, 0.004, 0.02, 0.001]), q=0.5)
        tensor([ True, False, False,  True])
    """
    check_fraction("q", q)
    return _quantile_kept(kl.detach(), q, valid)


def _quantile_kept(deviation: torch.Tensor, q: float, valid: torch.Tensor | None) -> torch.Tensor:
    """``d_i <= d_(ceil(q n))`` over the ``n`` valid deviations; a zero deviation is always kept."""
    ranked, _, ranked_valid = _ranked(deviation, valid)
    count = ranked_valid.sum()
    last_kept = (torch.ceil(q * count).long() - 1).clamp(0, ranked.numel() - 1)
    threshold = ranked.gather(0, last_kept.reshape(1)).reshape(())
    return (deviation <= threshold) | (deviation == 0)


@torch.no_grad()
def variance_target_dropout_mask(
    log_ratio: torch.Tensor,
    advantage: torch.Tensor,
    target: float,
    side: Side = "both",
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Drop the fewest, most deviating samples that bring the surrogate's variance to ``target``.

    The paper's variance theorem bounds ``sigma = E[(r A)^2] - E[r A]^2``, the variance of the
    importance-sampling estimate's terms ``x_i = r_i A_i``. Its estimate over a kept set ``K``
    is ``v(K) = mean_K(x^2) - mean_K(x)^2`` (the ``surrogate_variance`` diagnostic). With the
    valid samples ranked by :func:`ratio_deviation`, ascending, this keeps the longest prefix
    ``K_m`` (the ``m`` least deviating samples) with ``v(K_m) <= target``: the smallest set of
    drops, largest deviations first, that meets the target. ``v(K_1) = 0``, so at least one
    sample is kept; ties in the deviation are ranked by position. Computed for every prefix at
    once from cumulative sums, in ``O(n log n)``. With standardised advantages ``target=1`` asks
    for no more variance than the on-policy estimate (``r = 1``) has.

    Args:
        log_ratio: ``log pi(a|s) - log pi_old(a|s)`` per sample.
        advantage: the advantage the surrogate multiplies, broadcastable to ``log_ratio``.
        target: the largest accepted variance, > 0.
        side: which deviations are ranked (one-sided, samples with no deviation on that side
            rank first, in position order).
        valid: the samples considered (``None``: every sample); invalid ones are marked kept
            here and removed by the loss's validity mask.

    Examples:
        >>> import torch
        >>> r = torch.tensor([1.0, 1.2, 0.9, 3.0])
        >>> advantage = torch.tensor([1.0, -1.0, 1.0, 1.0])
        >>> # ranked x = r A: 1.0, 0.9, -1.2, 3.0; v of the prefixes: 0, 0.0025, 1.03, 2.21
        >>> variance_target_dropout_mask(r.log(), advantage, target=1.1)
        tensor([ True,  True,  True, False])
        >>> variance_target_dropout_mask(r.log(), advantage, target=1.0)
        tensor([ True, False,  True, False])
    """
    check_positive("target", target)
    deviation = ratio_deviation(log_ratio, side)
    surrogate = (log_ratio.detach().exp() * advantage.detach()).expand_as(deviation).flatten()
    _, order, ranked_valid = _ranked(deviation, valid)
    x = torch.where(ranked_valid, surrogate[order], 0)
    count = ranked_valid.cumsum(0).to(x.dtype)
    mean = x.cumsum(0) / count.clamp_min(1)
    variance = (x * x).cumsum(0) / count.clamp_min(1) - mean * mean
    # the prefix ending at rank j: count[j] valid samples; the longest one within the target
    within = (variance <= target) & ranked_valid
    ranks = torch.arange(x.numel(), device=x.device)
    longest = torch.where(within, ranks, -1).max()
    kept_ranked = (ranks <= longest) | ~ranked_valid
    return torch.empty_like(kept_ranked).scatter_(0, order, kept_ranked).reshape(deviation.shape)


@torch.no_grad()
def adapted_threshold(
    threshold: torch.Tensor,
    measured: torch.Tensor,
    target: float,
    *,
    loosen_when_above: bool,
    factor: float = 1.5,
    tolerance: float = 1.5,
) -> torch.Tensor:
    """The threshold for the next minibatch, steered toward a target like PPO's adaptive KL.

    With ``m`` the measure on this minibatch: when ``m > tolerance * target`` the threshold is
    multiplied by ``factor`` if ``loosen_when_above`` (a measure that a larger threshold lowers,
    such as the dropped fraction) and divided by it otherwise (one that a larger threshold
    raises, such as the surrogate's variance); when ``m < target / tolerance`` the opposite;
    in between it is unchanged. A non-finite measure leaves it unchanged.

    Args:
        threshold: the current threshold (a scalar tensor).
        measured: the measure on the minibatch just masked with ``threshold``.
        target: where the measure is steered, > 0.
        loosen_when_above: whether a measure above the target calls for a larger threshold.
        factor: the multiplicative step, > 1.
        tolerance: the band ``[target / tolerance, target * tolerance]`` left alone, >= 1.

    Examples:
        >>> import torch
        >>> delta = torch.tensor(0.5)
        >>> adapted_threshold(delta, torch.tensor(0.3), 0.1, loosen_when_above=True)  # drops 30%
        tensor(0.7500)
        >>> adapted_threshold(delta, torch.tensor(0.3), 1.0, loosen_when_above=False)
        tensor(0.7500)
        >>> adapted_threshold(delta, torch.tensor(1.2), 1.0, loosen_when_above=False)
        tensor(0.5000)
    """
    check_positive("target", target)
    check_adaptation_band(factor, tolerance)
    above = measured > tolerance * target
    below = measured < target / tolerance
    up = above if loosen_when_above else below
    down = below if loosen_when_above else above
    return torch.where(up, threshold * factor, torch.where(down, threshold / factor, threshold))
