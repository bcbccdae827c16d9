"""Masked statistics and divergences used by the sample-dropout losses (Lin et al., arXiv:2302.02299).

Every reduction over samples in this package goes through :func:`masked_mean`, which is the
paper's ``sum(m * x) / max(sum(m), 1)``. A ``mask`` of ``None`` means "every sample". Masked-out
positions are *selected away* (``torch.where``), never multiplied by zero, so a non-finite value
in a dropped sample cannot leak into the result or its gradient.
"""

from __future__ import annotations

import torch
from torch import distributions as d


def _select(x: torch.Tensor, mask: torch.Tensor | None, fill: float = 0.0) -> torch.Tensor:
    if mask is None:
        return x
    return torch.where(mask.expand_as(x), x, fill)


def _at_least_one(count: torch.Tensor | int) -> torch.Tensor | int:
    """``max(count, 1)``, for a count that is a number or a tensor (without a host sync)."""
    return max(count, 1) if isinstance(count, int) else count.clamp_min(1)


def mask_count(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Number of kept entries of ``x`` as a tensor of ``x``'s dtype (``x.numel()`` without mask)."""
    if mask is None:
        return torch.tensor(x.numel(), dtype=x.dtype, device=x.device)
    return mask.expand_as(x).sum().to(x.dtype)


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``sum(m * x) / max(sum(m), 1)``: the mean over kept entries, 0 when none is kept.

    Examples:
        >>> import torch
        >>> x = torch.tensor([1.0, 2.0, 6.0])
        >>> masked_mean(x, torch.tensor([True, False, True]))
        tensor(3.5000)
        >>> masked_mean(x, torch.zeros(3, dtype=torch.bool))
        tensor(0.)
    """
    return _select(x, mask).sum() / mask_count(x, mask).clamp_min(1)


def masked_variance(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Population variance over kept entries, ``mean_m(x^2) - mean_m(x)^2`` (computed centred).

    Examples:
        >>> import torch
        >>> masked_variance(torch.tensor([1.0, 3.0, 100.0]), torch.tensor([True, True, False]))
        tensor(1.)
    """
    centred = x - masked_mean(x, mask)
    return masked_mean(centred * centred, mask)


def masked_max(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Maximum over kept entries (``-inf`` when none is kept)."""
    return _select(x, mask, float("-inf")).max()


def masked_min(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Minimum over kept entries (``+inf`` when none is kept)."""
    return _select(x, mask, float("inf")).min()


def masked_standardize(
    x: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    exclude_dims: tuple[int, ...] = (),
    eps: float | None = None,
) -> torch.Tensor:
    """``(x - mean_m(x)) / max(std_m(x), eps)`` with mean and unbiased std over kept entries.

    With every entry kept this is exactly TorchRL's advantage standardisation (unbiased std,
    ``eps`` = float32 resolution), so a mask that keeps everything changes nothing. Dropped entries
    are standardised with the kept statistics too (they are masked out of the loss later).

    Args:
        x: the values, typically advantages.
        mask: the kept entries, broadcastable to ``x``.
        exclude_dims: dimensions kept independent (statistics are taken per index along them).
        eps: lower bound on the std; defaults to ``torch.finfo(torch.float).resolution``.

    Examples:
        >>> import torch
        >>> x = torch.tensor([1.0, 3.0, 50.0])
        >>> masked_standardize(x, torch.tensor([True, True, False]))
        tensor([-0.7071,  0.7071, 33.9411])
    """
    if eps is None:
        eps = torch.finfo(torch.float).resolution
    excluded = {dim % x.ndim for dim in exclude_dims}
    dims = [dim for dim in range(x.ndim) if dim not in excluded]
    if mask is None:
        count = torch.ones_like(x).sum(dims, keepdim=True)
        mean = x.sum(dims, keepdim=True) / count.clamp_min(1)
        squared = (x - mean).pow(2).sum(dims, keepdim=True)
    else:
        selected = mask.expand_as(x).bool()
        count = selected.to(x.dtype).sum(dims, keepdim=True)
        mean = torch.where(selected, x, 0).sum(dims, keepdim=True) / count.clamp_min(1)
        squared = torch.where(selected, (x - mean).pow(2), 0).sum(dims, keepdim=True)
    std = (squared / (count - 1).clamp_min(1)).sqrt()
    return (x - mean) / std.clamp_min(eps)


def masked_surrogate_terms(
    log_ratio: torch.Tensor,
    advantage: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    clip_bounds: tuple[torch.Tensor | float, torch.Tensor | float] | None = None,
    log_is_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Per-sample terms of the sample-dropout surrogate, to be averaged over the kept samples.

    With the log-ratio :math:`\ell_i`, the dropout indicator :math:`m_i` and the advantage
    :math:`A_i`, the log-ratio of a dropped sample is selected to 0 *before* the exponential,

    .. math::

        \tilde\ell_i = m_i \ell_i, \qquad \tilde r_i = e^{\tilde\ell_i}, \qquad
        s_i = m_i \, w_i \tilde r_i A_i \quad \text{or, with } \texttt{clip\_bounds}, \quad
        s_i = m_i \min\bigl(w_i \tilde r_i A_i,\
              w_i \, e^{\operatorname{clip}(\tilde\ell_i, \ell_{lo}, \ell_{hi})} A_i\bigr)

    where :math:`w_i = e^{\text{log\_is\_weight}_i}` (1 when it is ``None``) is TorchRL's
    gradient-free behaviour-to-proximal weight. The loss is
    :math:`-\sum_i s_i / \max(\sum_i m_i, 1)` (SD-PPO with ``clip_bounds``, SD-ESPO and
    SD-TRPO without). Selecting rather than multiplying keeps a dropped sample whose ratio
    overflows (the very samples dropout removes) out of the forward *and* the backward pass:
    ``inf * 0`` would be NaN.

    Args:
        log_ratio: :math:`\ell_i = \log\pi_\theta(a_i|s_i) - \log\pi_{old}(a_i|s_i)`.
        advantage: :math:`A_i`, the shape of ``log_ratio``.
        mask: :math:`m_i`, boolean, the shape of ``log_ratio``; ``None`` keeps every sample.
        clip_bounds: ``(log(1 - eps), log(1 + eps))``, bounds on the log-ratio (PPO's clip);
            ``None`` for the unclipped surrogate.
        log_is_weight: the log of :math:`w_i`, the shape of ``log_ratio``, or ``None``.

    Returns:
        :math:`s_i`, the shape of ``log_ratio``: exactly 0 where ``mask`` is False.

    Examples:
        >>> import math, torch
        >>> log_ratio = torch.tensor([0.0, math.log(1.5), 800.0])  # r = 1, 1.5, inf
        >>> advantage = torch.tensor([1.0, 2.0, 1.0])
        >>> kept = torch.tensor([True, True, False])
        >>> masked_surrogate_terms(log_ratio, advantage, kept)
        tensor([1., 3., 0.])
        >>> bounds = (math.log(0.8), math.log(1.2))
        >>> masked_surrogate_terms(log_ratio, advantage, kept, clip_bounds=bounds)
        tensor([1.0000, 2.4000, 0.0000])
    """
    for name, value in (("advantage", advantage), ("mask", mask), ("log_is_weight", log_is_weight)):
        if value is not None and value.shape != log_ratio.shape:
            raise ValueError(
                f"{name} must have the shape of log_ratio {tuple(log_ratio.shape)}, "
                f"got {tuple(value.shape)}."
            )
    if mask is not None:
        log_ratio = torch.where(mask, log_ratio, 0)
        advantage = torch.where(mask, advantage, 0)
    behaviour_log_ratio = log_ratio if log_is_weight is None else log_ratio + log_is_weight
    terms = behaviour_log_ratio.exp() * advantage
    if clip_bounds is None:
        return terms
    clipped_log_ratio = log_ratio.clamp(*clip_bounds)
    if log_is_weight is not None:
        clipped_log_ratio = clipped_log_ratio + log_is_weight
    return torch.minimum(terms, clipped_log_ratio.exp() * advantage)


def effective_sample_size(
    log_weight: torch.Tensor, mask: torch.Tensor | None = None, *, count: torch.Tensor | None = None
) -> torch.Tensor:
    """Normalised effective sample size ``(sum w)^2 / (n * sum w^2)`` of the kept importance weights.

    0 when no weight is kept. ``count`` is ``n``, :func:`mask_count` of ``mask``, from a caller
    that has it already.

    Examples:
        >>> import torch
        >>> effective_sample_size(torch.zeros(4))
        tensor(1.)
    """
    log_w = _select(log_weight, mask, float("-inf")).flatten()
    ess = (2 * log_w.logsumexp(0) - (2 * log_w).logsumexp(0)).exp()
    if mask is None and log_w.numel() > 0:
        return ess / log_w.numel()
    if count is None:
        count = mask_count(log_weight, mask)
    return torch.where(count > 0, ess / count.clamp_min(1), torch.zeros_like(ess))


def per_sample_kl(
    old_dist: d.Distribution, new_dist: d.Distribution, log_ratio: torch.Tensor
) -> torch.Tensor:
    """``KL(pi_old(.|s) || pi(.|s))`` per sample.

    Analytic when torch knows the pair of distributions (Gaussian, categorical, one-hot
    categorical, TorchRL's ``TanhNormal``); otherwise the unbiased, non-negative estimator
    ``(r - 1) - log r`` on the stored action, with ``log r = log_ratio``.

    Args:
        old_dist: the distribution before the update (no gradient).
        new_dist: the current distribution.
        log_ratio: ``log pi(a|s) - log pi_old(a|s)`` for the stored actions.

    Examples:
        >>> import torch
        >>> from torch.distributions import Normal, Independent
        >>> old = Independent(Normal(torch.zeros(2, 1), torch.ones(2, 1)), 1)
        >>> new = Independent(Normal(torch.tensor([[0.0], [1.0]]), torch.ones(2, 1)), 1)
        >>> per_sample_kl(old, new, log_ratio=torch.zeros(2))
        tensor([0.0000, 0.5000])
    """
    try:
        return d.kl_divergence(old_dist, new_dist)
    except NotImplementedError:
        return log_ratio.exp() - 1 - log_ratio


@torch.no_grad()
def dropout_diagnostics(
    log_ratio: torch.Tensor,
    valid: torch.Tensor | None,
    kept: torch.Tensor | None,
    *,
    over_valid: dict[str, torch.Tensor] | None = None,
    over_kept: dict[str, torch.Tensor] | None = None,
    surrogate: torch.Tensor | None = None,
    ratio: torch.Tensor | None = None,
    ess: torch.Tensor | None = None,
    kept_means: dict[str, torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """The per-step diagnostics of sample dropout, in a few fused reductions.

    With ``r = exp(log_ratio)``, ``valid`` the valid samples and ``kept`` the kept ones (each
    ``None`` for "every sample"; ``kept=None`` means the valid ones):

    * ``kept_fraction`` = ``sum(kept) / sum(valid)``;
    * ``ratio_mean_bias`` = ``mean_valid(r) - 1`` and ``ratio_deviation`` = ``mean_valid(|r-1|)``;
    * ``ratio_max``, ``ratio_min`` over the kept samples (``-inf``/``+inf`` when none is kept);
    * ``ESS``: :func:`effective_sample_size` of the kept weights;
    * ``surrogate_variance`` = ``mean_kept(x^2) - mean_kept(x)^2`` of the per-sample surrogate
      ``x`` when given;
    * the mean over valid samples of each entry of ``over_valid``, and over kept samples of each
      entry of ``over_kept``, under its own name.

    ``ratio`` (``exp(log_ratio)``), ``ess`` (the ``ESS`` above) and ``kept_means`` (means over
    the kept samples, output under their names as those of ``over_kept`` are) are passed by a
    caller that has them already.

    Examples:
        >>> import torch
        >>> log_ratio = torch.tensor([1.0, 1.5, 3.0]).log()
        >>> kept = torch.tensor([True, True, False])
        >>> out = dropout_diagnostics(log_ratio, None, kept)
        >>> {k: round(float(v), 4) for k, v in out.items()}  # doctest: +NORMALIZE_WHITESPACE
        {'kept_fraction': 0.6667, 'ratio_mean_bias': 0.8333, 'ratio_deviation': 0.8333,
         'ratio_max': 1.5, 'ratio_min': 1.0, 'ESS': 0.9615}
    """
    if ratio is None:
        ratio = log_ratio.exp()
    kept = valid if kept is None else kept
    valid_names = ["ratio_mean_bias", "ratio_deviation", *(over_valid or {})]
    valid_values = [
        ratio,
        (ratio - 1).abs(),
        *(v.expand_as(ratio) for v in (over_valid or {}).values()),
    ]
    valid_sums = _select(
        torch.stack(valid_values, -1), None if valid is None else valid.unsqueeze(-1)
    )
    # without a mask the count is a number: dividing by it is the same float division
    valid_count = ratio.numel() if valid is None else mask_count(ratio, valid)
    valid_means = valid_sums.flatten(0, -2).sum(0) / _at_least_one(valid_count)

    kept_names = [*(over_kept or {})]
    kept_values = [*(v.expand_as(ratio) for v in (over_kept or {}).values())]
    if surrogate is not None:
        kept_values += [surrogate, surrogate * surrogate]
    kept_count = ratio.numel() if kept is None else mask_count(ratio, kept)
    kept_sample_means = None
    if kept_values:
        kept_sums = _select(
            torch.stack(kept_values, -1), None if kept is None else kept.unsqueeze(-1)
        )
        kept_sample_means = kept_sums.flatten(0, -2).sum(0) / _at_least_one(kept_count)
    if kept is None:
        ratio_min, ratio_max = torch.aminmax(ratio)
        kept_fraction = ratio.new_ones(())
    else:
        ratio_min, ratio_max = masked_min(ratio, kept), masked_max(ratio, kept)
        kept_fraction = kept_count / _at_least_one(valid_count)

    out = {
        "kept_fraction": kept_fraction,
        "ratio_mean_bias": valid_means[0] - 1,
        "ratio_deviation": valid_means[1],
        **{name: valid_means[2 + i] for i, name in enumerate(valid_names[2:])},
        "ratio_max": ratio_max,
        "ratio_min": ratio_min,
        "ESS": ess
        if ess is not None
        else effective_sample_size(log_ratio, kept, count=None if kept is None else kept_count),
        **{name: kept_sample_means[i] for i, name in enumerate(kept_names)},
        **(kept_means or {}),
    }
    if surrogate is not None:
        mean, mean_square = kept_sample_means[-2], kept_sample_means[-1]
        out["surrogate_variance"] = (mean_square - mean * mean).clamp_min(0)
    return out
