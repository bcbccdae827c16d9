"""Dropout criteria that set the ratio threshold from the ratio distribution (beyond the paper).

The paper's criterion is a fixed threshold: keep ``|r_i - 1| < delta``. Its conclusion asks for
criteria that "fully leverage the distributional information of ratio deviation"; these are
three. Each is passed where the fixed threshold goes, as ``delta`` of
:class:`~torchrl_sd.SDClipPPOLoss` or :class:`~torchrl_sd.SDESPOLoss`
(``SDClipPPOLoss(actor, critic, delta=QuantileThreshold(0.9))``), respects the loss's ``side``,
and is a module, so a stateful one is saved and restored with the loss's ``state_dict``. The
equations are the pure functions of :mod:`torchrl_sd.masks`; none is in the paper, whose
indicator (eq. ``dropout_indicator``) is the fixed threshold.
"""

from __future__ import annotations

from typing import Literal

import torch

from torchrl_sd.checks import check_adaptation_band, check_choice, check_fraction, check_positive
from torchrl_sd.masks import (
    Side,
    adapted_threshold,
    kl_quantile_dropout_mask,
    quantile_dropout_mask,
    ratio_deviation,
    variance_target_dropout_mask,
)
from torchrl_sd.stats import masked_mean, masked_variance

Measure = Literal["kept_fraction", "surrogate_variance"]
MEASURES: tuple[str, ...] = ("kept_fraction", "surrogate_variance")


class DropoutCriterion(torch.nn.Module):
    """A rule that chooses, on each minibatch, which samples a sample-dropout loss keeps.

    Subclasses implement :meth:`forward`; the loss calls it without gradient, before the
    optimizer step, and ANDs the result with TorchRL's validity masks. ``needs_advantage``
    tells the loss whether to pass the advantage (standardised over the valid samples when the
    loss standardises advantages).
    """

    needs_advantage: bool = False
    #: whether :meth:`kl_mask` is defined: the criterion applies to SD-TRPO's per-state KL
    applies_to_kl: bool = False

    def kl_mask(
        self, kl: torch.Tensor, valid: torch.Tensor | None, *, adapt: bool = True
    ) -> torch.Tensor:
        """The mask of kept states from the per-state ``KL(pi_old || pi)``, for SD-TRPO.

        ``adapt=False`` reads the criterion without moving its state (a criterion that adapts
        moves only with the update's own mask).
        """
        raise NotImplementedError(f"{type(self).__name__} does not apply to a per-state KL.")

    def forward(
        self,
        log_ratio: torch.Tensor,
        advantage: torch.Tensor | None,
        valid: torch.Tensor | None,
        side: Side,
    ) -> torch.Tensor:
        """The boolean mask of kept samples, shaped like ``log_ratio``."""
        raise NotImplementedError


class QuantileThreshold(DropoutCriterion):
    """Keep the share ``q`` of each minibatch with the smallest ratio deviation.

    The threshold is the ``ceil(q n)``-th smallest deviation of the ``n`` valid samples
    (:func:`~torchrl_sd.masks.quantile_dropout_mask`), so about ``1 - q`` of every minibatch is
    dropped whatever the scale of the ratios.

    Args:
        q: the kept share, in ``(0, 1]``.

    Examples:
        >>> import torch
        >>> criterion = QuantileThreshold(0.5)
        >>> criterion(torch.tensor([1.0, 1.1, 0.7, 2.0]).log(), None, None, "both")
        tensor([ True,  True, False, False])
    """

    applies_to_kl = True

    def __init__(self, q: float) -> None:
        check_fraction("q", q)
        super().__init__()
        self.q = q

    def kl_mask(
        self, kl: torch.Tensor, valid: torch.Tensor | None, *, adapt: bool = True
    ) -> torch.Tensor:
        """The ``q`` valid states with the smallest KL (:func:`~torchrl_sd.masks.kl_quantile_dropout_mask`)."""
        return kl_quantile_dropout_mask(kl, self.q, valid)

    def forward(
        self,
        log_ratio: torch.Tensor,
        advantage: torch.Tensor | None,
        valid: torch.Tensor | None,
        side: Side,
    ) -> torch.Tensor:
        """The mask of the ``q`` least deviating valid samples."""
        return quantile_dropout_mask(log_ratio, self.q, side, valid)

    def extra_repr(self) -> str:
        return f"q={self.q}"


class VarianceTargetThreshold(DropoutCriterion):
    """Drop the fewest, most deviating samples that bring the surrogate's variance to ``target``.

    The variance is ``mean_K((r A)^2) - mean_K(r A)^2`` over the kept set ``K``
    (:func:`~torchrl_sd.masks.variance_target_dropout_mask`), with the advantages the loss
    uses; with standardised advantages ``target=1`` is the variance of the on-policy estimate.

    Args:
        target: the largest accepted variance, > 0.

    Examples:
        >>> import torch
        >>> criterion = VarianceTargetThreshold(1.1)
        >>> log_ratio = torch.tensor([1.0, 1.2, 0.9, 3.0]).log()
        >>> criterion(log_ratio, torch.tensor([1.0, -1.0, 1.0, 1.0]), None, "both")
        tensor([ True,  True,  True, False])
    """

    needs_advantage = True

    def __init__(self, target: float) -> None:
        check_positive("target", target)
        super().__init__()
        self.target = target

    def forward(
        self,
        log_ratio: torch.Tensor,
        advantage: torch.Tensor | None,
        valid: torch.Tensor | None,
        side: Side,
    ) -> torch.Tensor:
        """The mask of the longest least-deviating prefix within the variance target."""
        if advantage is None:
            raise ValueError("VarianceTargetThreshold needs the advantage, got None.")
        return variance_target_dropout_mask(log_ratio, advantage, self.target, side, valid)

    def extra_repr(self) -> str:
        return f"target={self.target}"


class AdaptiveThreshold(DropoutCriterion):
    """A fixed-form threshold ``delta`` steered across minibatches toward a target.

    Each minibatch is masked with the current ``delta`` (the paper's indicator,
    :func:`~torchrl_sd.masks.ratio_dropout_mask`), then ``delta`` is updated for the next one by :func:`~torchrl_sd.masks.adapted_threshold`,
    the band rule of PPO's adaptive KL coefficient, from the measure on this minibatch:

    * ``measure="kept_fraction"``: the dropped share ``1 - kept`` is steered to ``1 - target``
      (a larger ``delta`` drops less);
    * ``measure="surrogate_variance"``: the variance of ``r A`` over the kept samples is steered
      to ``target`` (a larger ``delta`` keeps more deviating samples, so more variance).

    ``delta`` is a buffer: it is saved and restored with the loss's ``state_dict``, so a resumed
    run continues with the threshold it had reached. Every call counts as a minibatch, including
    a call through the loss's ``dropout_mask`` or :class:`~torchrl_sd.SampleDropoutTransform`.

    Args:
        initial: the first minibatch's threshold, > 0.
        target: the target kept fraction, in ``(0, 1)``, or the target variance, > 0.

    Keyword Args:
        measure: ``"kept_fraction"`` (default) or ``"surrogate_variance"``.
        factor: the multiplicative step, > 1 (default 1.5, as PPO's adaptive KL).
        tolerance: the band left alone around the target, >= 1 (default 1.5).

    Examples:
        >>> import torch
        >>> criterion = AdaptiveThreshold(0.5, target=0.9)
        >>> mask = criterion(torch.tensor([0.0, 0.1, 0.9, -0.9]), None, None, "both")
        >>> mask, criterion.delta  # half dropped, far above 10%: delta grows
        (tensor([ True,  True, False, False]), tensor(0.7500))
    """

    delta: torch.Tensor

    def __init__(
        self,
        initial: float,
        target: float,
        *,
        measure: Measure = "kept_fraction",
        factor: float = 1.5,
        tolerance: float = 1.5,
    ) -> None:
        check_positive("initial", initial)
        check_choice("measure", measure, MEASURES)
        if measure == "kept_fraction":
            check_fraction("target", target, include_one=False)
        else:
            check_positive("target", target)
        check_adaptation_band(factor, tolerance)
        super().__init__()
        self.target = target
        self.measure = measure
        self.factor = factor
        self.tolerance = tolerance
        self.needs_advantage = measure == "surrogate_variance"
        # on SD-TRPO's per-state KL (``KL_i < delta``) only the kept fraction is measured
        self.applies_to_kl = measure == "kept_fraction"
        self.register_buffer("delta", torch.tensor(float(initial)))

    @torch.no_grad()
    def forward(
        self,
        log_ratio: torch.Tensor,
        advantage: torch.Tensor | None,
        valid: torch.Tensor | None,
        side: Side,
    ) -> torch.Tensor:
        """The mask with the current ``delta``; then ``delta`` moves for the next minibatch."""
        # the paper's indicator with a tensor threshold: no host synchronisation in a graph
        kept = ratio_deviation(log_ratio, side) < self.delta.to(log_ratio.dtype)
        if self.measure == "kept_fraction":
            self._steer_kept_fraction(kept, valid)
            return kept
        if advantage is None:
            raise ValueError("measure='surrogate_variance' needs the advantage, got None.")
        surrogate = log_ratio.exp() * advantage
        in_scope = kept if valid is None else kept & valid
        self._steer(masked_variance(surrogate, in_scope.expand_as(surrogate)), self.target, False)
        return kept

    @torch.no_grad()
    def kl_mask(
        self, kl: torch.Tensor, valid: torch.Tensor | None, *, adapt: bool = True
    ) -> torch.Tensor:
        """``KL_i < delta`` (the paper's SD-TRPO indicator); then, with ``adapt``, ``delta`` moves."""
        if not self.applies_to_kl:
            raise NotImplementedError(
                f"AdaptiveThreshold(measure={self.measure!r}) does not apply to a per-state KL; "
                "measure='kept_fraction' does."
            )
        kept = kl.detach() < self.delta.to(kl.dtype)
        if adapt:
            self._steer_kept_fraction(kept, valid)
        return kept

    def _steer_kept_fraction(self, kept: torch.Tensor, valid: torch.Tensor | None) -> None:
        """Steer the dropped share ``1 - kept`` of the valid samples toward ``1 - target``."""
        in_scope = kept if valid is None else kept & valid
        dropped = 1 - masked_mean(in_scope.to(self.delta.dtype), valid)
        self._steer(dropped, 1 - self.target, True)

    def _steer(self, measured: torch.Tensor, target: float, loosen_when_above: bool) -> None:
        self.delta.copy_(
            adapted_threshold(
                self.delta,
                measured.to(self.delta.dtype),
                target,
                loosen_when_above=loosen_when_above,
                factor=self.factor,
                tolerance=self.tolerance,
            )
        )

    def extra_repr(self) -> str:
        return f"target={self.target}, measure={self.measure!r}, factor={self.factor}"
