"""What the sample-dropout losses share: the mask, its hooks into TorchRL's forward, the diagnostics.

The forward pass is TorchRL's own (``ClipPPOLoss.forward`` or ``PPOLoss.forward``). The mixin
computes the dropout mask first (the indicator of the paper's eq. ``dropout_indicator``), hands
it to that forward through the input tensordict and overrides the few hooks the forward calls
where the paper differs from PPO (eq. ``obj_cd_ppo``, Algorithm 1): the advantage statistics,
the log-ratio of dropped samples, and which samples each loss term is averaged over.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss, PPOLoss
from torchrl.objectives.ppo import _broadcast_advantage_to_log_weight

from torchrl_sd.checks import check_bool, check_choice, check_keywords, check_threshold
from torchrl_sd.criteria import DropoutCriterion
from torchrl_sd.masks import (
    ON_EMPTY,
    SIDES,
    OnEmpty,
    Side,
    apply_on_empty,
    ratio_dropout_mask,
)
from torchrl_sd.stats import (
    dropout_diagnostics,
    masked_standardize,
    masked_surrogate_terms,
)

#: The diagnostics of sample dropout. A ``kept_`` name is over the kept samples; the others
#: (and every TorchRL statistic) are over every valid sample, whether or not dropout is on.
DIAGNOSTIC_KEYS: tuple[str, ...] = (
    "kept_fraction",
    "kept_surrogate_variance",
    "kept_ratio_max",
    "kept_ratio_min",
    "kept_ESS",
    "ratio_mean_bias",
    "ratio_deviation",
)
#: The kept samples' share of clipped ratios, from the losses with a clipped surrogate.
KEPT_CLIP_FRACTION = "kept_clip_fraction"
#: Former names of three diagnostics, still written beside the new ones for one minor version.
DIAGNOSTIC_ALIASES: dict[str, str] = {
    "surrogate_variance": "kept_surrogate_variance",
    "ratio_max": "kept_ratio_max",
    "ratio_min": "kept_ratio_min",
}
#: TorchRL's statistics, always with TorchRL's meaning (computed as TorchRL computes them, on
#: every sample's ratio); the losses add those of :data:`ADDED_STATISTIC_KEYS` the parent lacks.
TORCHRL_STATISTIC_KEYS: tuple[str, ...] = (
    "kl_approx",
    "ESS",
    "clip_fraction",
    "max_ratio",
    "mean_ratio",
)
ADDED_STATISTIC_KEYS: tuple[str, ...] = ("kl_approx", "ESS")
# Where the forward hands the kept samples to TorchRL's forward, in its private copy of the
# input. Not the user-facing ``sample_dropout_mask`` key: the hooks below must act only inside
# the forward, not on a mask the input carries (``SDTRPOLoss.update_actor`` reads that one).
_KEPT = "_sample_dropout_kept"
# The names that :func:`dropout_diagnostics` gives its kept-sample statistics, and the losses'.
_KEPT_NAMES = {
    "ratio_max": "kept_ratio_max",
    "ratio_min": "kept_ratio_min",
    "ESS": "kept_ESS",
    "surrogate_variance": "kept_surrogate_variance",
}


def loss_diagnostics(statistics: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The output names of :func:`~torchrl_sd.stats.dropout_diagnostics`'s statistics, aliases included.

    ``ratio_max``, ``ratio_min``, ``ESS`` and ``surrogate_variance`` are over the kept samples:
    they become ``kept_ratio_max``, ``kept_ratio_min``, ``kept_ESS`` and
    ``kept_surrogate_variance``; the former names of :data:`DIAGNOSTIC_ALIASES` are added.
    """
    out = {_KEPT_NAMES.get(key, key): value for key, value in statistics.items()}
    out.update({alias: out[name] for alias, name in DIAGNOSTIC_ALIASES.items() if name in out})
    return out


def accepted_keywords(cls: type) -> frozenset[str]:
    """Every keyword the constructors of ``cls`` and of its TorchRL parents take by name.

    Read from the signatures (``inspect.signature``), so that an argument a TorchRL release adds
    is accepted without a change here.
    """
    names = set()
    for base in cls.__mro__:
        init = base.__dict__.get("__init__")
        if init is None or base.__module__.startswith("torch.nn") or base is object:
            continue
        for parameter in inspect.signature(init).parameters.values():
            if parameter.kind in (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY):
                names.add(parameter.name)
    names.discard("self")
    return frozenset(names)


class DropoutThresholdMixin:
    """The dropout threshold (``delta`` or ``rho``) handled as TorchRL handles ``clip_epsilon``.

    A number (a float or a one-element tensor) is stored as a buffer under the threshold's name,
    so that it is saved in ``state_dict`` and can be annealed in place (``loss.delta = 0.3`` or
    ``loss.delta.fill_(0.3)``, compiled graphs included); a
    :class:`~torchrl_sd.criteria.DropoutCriterion` is a submodule; ``None`` disables dropout.
    Each assignment is checked with the message of the constructor, and a number and a
    criterion can replace one another.
    """

    threshold_name: str = "delta"
    _schedulable_buffers = frozenset({"delta", "rho"})

    def _check_criterion(self, criterion: DropoutCriterion) -> None:
        """Raise when ``criterion`` does not apply to this loss (every criterion does by default)."""

    def _check_dropout_threshold(self, value: Any) -> None:
        if isinstance(value, DropoutCriterion):
            self._check_criterion(value)
        else:
            check_threshold(self.threshold_name, value)

    def __setattr__(self, name: str, value: Any) -> None:
        if name != self.threshold_name or "_buffers" not in self.__dict__:
            super().__setattr__(name, value)
            return
        self._check_dropout_threshold(value)
        current = self._buffers.get(name)
        numeric = value is not None and not isinstance(value, DropoutCriterion)
        if numeric and current is not None:
            with torch.no_grad():  # in place: the buffer a compiled graph reads
                current.copy_(torch.as_tensor(value).reshape(()))
            return
        self._buffers.pop(name, None)
        self._modules.pop(name, None)
        if isinstance(value, DropoutCriterion):
            super().__setattr__(name, value)  # a submodule: its state follows the loss
        elif value is None:
            self.register_buffer(name, None)
        else:
            device = next(iter(self.parameters()), torch.empty(0)).device
            number = torch.as_tensor(value, dtype=torch.get_default_dtype(), device=device)
            self.register_buffer(name, number.detach().clone().reshape(()))

    @property
    def dropout_threshold(self) -> torch.Tensor | DropoutCriterion | None:
        """The threshold (``delta`` or ``rho``) or criterion; ``None`` disables sample dropout."""
        return getattr(self, self.threshold_name)


@dataclass
class SampleDropoutKeys(PPOLoss._AcceptedKeys):
    """The keys of :class:`~torchrl.objectives.PPOLoss` (and its subclasses), plus the mask.

    Attributes:
        sample_dropout_mask (NestedKey): where a precomputed dropout mask is read from
            (written by :class:`~torchrl_sd.SampleDropoutTransform`, for example). Defaults to
            ``"sample_dropout_mask"``.
    """

    sample_dropout_mask: NestedKey = "sample_dropout_mask"


class SampleDropoutLossMixin(DropoutThresholdMixin):
    """Sample dropout for a TorchRL PPO-family loss; mixed in before the TorchRL parent class.

    Subclasses set :attr:`threshold_name` (``"delta"`` or ``"rho"``) and implement
    :meth:`_computed_dropout_mask`, the one place where a dropout criterion is defined.
    """

    # KLPENPPOLoss's forward reads the behaviour policy's distribution parameters from the
    # input after the actor's pass: that pass must then leave the input as it found it
    _actor_pass_on_copy: bool = False
    # TorchRL's per-sample ``loss_objective`` is minus the surrogate (ClipPPOLoss, PPOLoss);
    # KLPENPPOLoss's adds the KL penalty
    _objective_is_surrogate: bool = True
    # what TorchRL's forward computed, recorded by the hooks during :meth:`forward` only, and
    # the actor's pass that :meth:`forward` made for the mask, handed to TorchRL's forward
    _forward_record: dict[str, Any] | None = None
    # the diagnostics of sample dropout in every output (see ``diagnostics`` of the losses)
    diagnostics: bool = True
    # names another loss of the package gives the same thing, for the unknown-keyword message
    _keyword_hints: dict[str, str] = {}
    # one definition for the three losses; TorchRL builds ``tensor_keys`` from ``_AcceptedKeys``
    _AcceptedKeys = SampleDropoutKeys
    default_keys = SampleDropoutKeys
    tensor_keys: SampleDropoutKeys

    def _check_constructor_keywords(self, kwargs: dict[str, Any]) -> None:
        """Refuse a keyword neither this class nor its TorchRL parent takes (TorchRL ignores it)."""
        check_keywords(
            type(self).__name__, kwargs, accepted_keywords(type(self)), self._keyword_hints
        )

    def _init_sample_dropout(
        self, threshold: Any, critic_dropout: bool, on_empty: OnEmpty, diagnostics: bool = True
    ) -> None:
        """Check the threshold and the options; ``self.<threshold_name>`` is set after TorchRL's init."""
        self._check_dropout_threshold(threshold)
        check_choice("on_empty", on_empty, ON_EMPTY)
        check_bool("critic_dropout", critic_dropout)
        check_bool("diagnostics", diagnostics)
        self.critic_dropout = critic_dropout
        self.on_empty = on_empty
        self.diagnostics = diagnostics

    def _diagnostic_names(self) -> tuple[str, ...]:
        clipped = self._clip_bounds_or_none() is not None
        return DIAGNOSTIC_KEYS + ((KEPT_CLIP_FRACTION,) if clipped else ())

    @property
    def out_keys(self) -> list[str]:
        """TorchRL's output entries, then (with ``diagnostics``) those of sample dropout and their aliases."""
        if self._out_keys is None:
            keys = list(super().out_keys)
            if self._has_critic and "loss_critic" not in keys:
                keys.append("loss_critic")
            if self.diagnostics:
                keys.extend(key for key in ADDED_STATISTIC_KEYS if key not in keys)
                keys.extend(self._diagnostic_names())
                keys.extend(DIAGNOSTIC_ALIASES)
            self._out_keys = keys
        return self._out_keys

    @property
    def diagnostic_keys(self) -> tuple[str, ...]:
        """Every statistic the forward outputs besides the loss terms, each under one name.

        TorchRL's statistics (``entropy``, ``kl_approx``, ``clip_fraction``, ``ESS``, ...) and
        this package's diagnostics, without the former names of :data:`DIAGNOSTIC_ALIASES`;
        log them all with ``out.select(*loss.diagnostic_keys)``.
        """
        skipped = {*DIAGNOSTIC_ALIASES, "kl"}  # KLPENPPOLoss's ``kl`` is per sample
        return tuple(
            key for key in self.out_keys if not key.startswith("loss_") and key not in skipped
        )

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        self._out_keys = values

    # -- masks ------------------------------------------------------------------------------

    def _validity_mask(self, tensordict: TensorDictBase, like: torch.Tensor) -> torch.Tensor | None:
        """The AND of TorchRL's own validity masks present in ``tensordict``, shaped like ``like``."""
        valid = None
        for key in self._loss_mask_keys():
            mask = tensordict.get(key, default=None)
            if mask is not None:
                mask = self._expand_loss_mask(mask.bool(), like)
                valid = mask if valid is None else valid & mask
        return valid

    def _computed_dropout_mask(
        self, log_weight: torch.Tensor, tensordict: TensorDictBase, valid: torch.Tensor | None
    ) -> torch.Tensor | None:
        """The dropout indicator of this loss, or ``None`` (keep every sample).

        The one place where a loss defines its dropout criterion; it runs without gradient,
        from the log-ratio, the input (for a criterion that reads the advantage) and the valid
        samples.
        """
        raise NotImplementedError

    def _kept_mask(
        self, tensordict: TensorDictBase, log_weight: torch.Tensor, valid: torch.Tensor | None
    ) -> torch.Tensor | None:
        """Valid samples that pass dropout, shaped like ``log_weight``; ``None`` when dropout is off.

        A mask already in ``tensordict`` under the ``sample_dropout_mask`` key is used as is.
        """
        if self.dropout_threshold is None:
            return None
        keep = tensordict.get(self.tensor_keys.sample_dropout_mask, default=None)
        if keep is None:
            keep = self._computed_dropout_mask(log_weight, tensordict, valid)
            if keep is None:
                return None
        else:
            keep = self._expand_loss_mask(keep.bool(), log_weight)
        return apply_on_empty(keep, valid, self.on_empty)

    @torch.no_grad()
    def dropout_mask(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The boolean mask of kept samples that this loss would use on ``tensordict``.

        It is computed with the current parameters, ANDed with TorchRL's validity masks, with
        ``on_empty`` applied, and shaped like the log-probability (the tensordict's batch shape).
        Without dropout (threshold ``None``) every valid sample is kept.
        """
        # on a copy: the actor writes its current distribution parameters, and the input's
        # are the behaviour policy's (KLPENPPOLoss's KL reads them)
        log_weight, _, _, _ = self._log_weight(tensordict.copy(), adv_shape=tensordict.batch_size)
        valid = self._validity_mask(tensordict, log_weight)
        kept = self._kept_mask(tensordict, log_weight, valid)
        if kept is None:
            kept = torch.ones_like(log_weight, dtype=torch.bool) if valid is None else valid
        return kept.squeeze(-1)

    def _check_input_keys(self, tensordict: TensorDictBase) -> None:
        """Raise ``KeyError`` naming the first missing action or log-probability entry."""
        for name in ("action", "sample_log_prob"):
            keys = getattr(self.tensor_keys, name)
            for key in keys if isinstance(keys, list) else [keys]:
                if tensordict.get(key, default=None) is None:
                    raise KeyError(
                        f"The {name} key {key!r} is missing from the input tensordict "
                        f"(set it with loss.set_keys({name}=...))."
                    )

    # -- advantages -------------------------------------------------------------------------

    def _advantage(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, bool]:
        """The advantage from ``tensordict``, running the value estimator when it is missing."""
        advantage = tensordict.get(self.tensor_keys.advantage, None)
        if advantage is not None:
            return advantage, False
        if self.critic_network is None:
            raise KeyError(
                f"The advantage key {self.tensor_keys.advantage!r} is missing from the input and "
                "there is no critic to estimate it."
            )
        self.value_estimator(
            tensordict,
            params=self._cached_critic_network_params_detached,
            target_params=self.target_critic_network_params,
        )
        return tensordict.get(self.tensor_keys.advantage), True

    # -- hooks of TorchRL's forward ---------------------------------------------------------
    # Each acts only on the forward's private copy of the input, which carries the kept samples
    # under ``_KEPT`` when dropout is on; without dropout they are TorchRL's own.

    def _maybe_normalize_advantage(
        self, advantage: torch.Tensor, tensordict: TensorDictBase, *, update_norm: bool
    ) -> torch.Tensor:
        """TorchRL's advantage normalisation; in :meth:`forward`, its result recorded."""
        advantage = super()._maybe_normalize_advantage(
            advantage, tensordict, update_norm=update_norm
        )
        if self._forward_record is not None:
            self._forward_record["advantage"] = advantage
        return advantage

    def _standardize_advantage(
        self, advantage: torch.Tensor, tensordict: TensorDictBase
    ) -> torch.Tensor:
        """Standardise over the kept samples when dropout is on (as the authors' release does)."""
        kept = tensordict.get(_KEPT, default=None)
        if kept is None:
            return super()._standardize_advantage(advantage, tensordict)
        if kept.ndim > advantage.ndim:
            raise ValueError(
                "normalize_advantage with sample dropout needs one advantage per log-ratio: the "
                f"mask has shape {tuple(kept.shape)}, the advantage {tuple(advantage.shape)} "
                "(per-token log-ratios). Standardise the advantages beforehand and pass "
                "normalize_advantage=False."
            )
        return masked_standardize(
            advantage,
            self._expand_loss_mask(kept, advantage),
            exclude_dims=tuple(self.normalize_advantage_exclude_dims),
        )

    def _log_weight(
        self, tensordict: TensorDictBase, adv_shape: torch.Size
    ) -> tuple[torch.Tensor, Any, torch.Tensor, torch.Tensor | None]:
        """TorchRL's log-ratio, with the log-ratio of dropped samples selected to 0.

        Selected before TorchRL's forward exponentiates it: an overflowing ratio (the very
        samples dropout removes) would otherwise be NaN in the backward pass of the masked mean.
        """
        record = self._forward_record
        actor_pass = None if record is None else record.pop("actor_pass", None)
        if actor_pass is None:
            log_weight, dist, kl_approx, log_is_weight = super()._log_weight(tensordict, adv_shape)
            if record is not None:
                record.update(
                    log_weight=log_weight.detach(),
                    kl_approx=kl_approx.detach(),
                    log_is_weight=None if log_is_weight is None else log_is_weight.detach(),
                )
        else:
            # the pass :meth:`forward` made for the mask, its distribution included
            log_weight, dist, kl_approx, log_is_weight = actor_pass
        kept = tensordict.get(_KEPT, default=None)
        if kept is not None:
            log_weight = torch.where(self._expand_loss_mask(kept, log_weight), log_weight, 0)
        return log_weight, dist, kl_approx, log_is_weight

    def loss_critic(self, tensordict: TensorDictBase) -> tuple[torch.Tensor | None, ...]:
        """TorchRL's critic loss; with dropout on, non-finite targets outside it set to 0.

        The samples outside (dropped with ``critic_dropout``, or invalid) are selected out of
        the mean afterwards; a non-finite target there would still be NaN in the backward pass.
        Finite targets are left as they are: what reads every target (the running statistics
        of a value normaliser, ``explained_variance``) sees the data, not the mask.
        """
        kept = tensordict.get(_KEPT, default=None)
        target = tensordict.get(self.tensor_keys.value_target, default=None)
        if kept is not None and target is not None:
            in_use = kept if self.critic_dropout else self._validity_mask(tensordict, kept)
            if in_use is not None:
                safe = self._expand_loss_mask(in_use, target) | target.isfinite()
                tensordict.set(self.tensor_keys.value_target, torch.where(safe, target, 0))
        return super().loss_critic(tensordict)

    def _reduce_loss(
        self,
        loss: torch.Tensor,
        tensordict: TensorDictBase | None = None,
        *,
        mask: torch.Tensor | None = None,
        reduction: str | None = None,
        weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """TorchRL's reduction; per sample when :meth:`forward` reduces the terms itself.

        TorchRL's forward reduces every ``loss_*`` term over the same samples; under dropout the
        objective (and the critic with ``critic_dropout``) is averaged over the kept samples and
        the rest over the valid ones, so :meth:`forward` reduces each term itself. Without
        dropout it does so too when the diagnostics read the per-sample objective (minus the
        surrogate), with TorchRL's own reduction.
        """
        record = self._forward_record
        deferred = (
            record is not None
            and record.get("per_sample_losses", False)
            and tensordict is not None
            and mask is None
            and reduction is None
            and weights is None
        )
        if deferred:
            return loss
        return super()._reduce_loss(
            loss, tensordict, mask=mask, reduction=reduction, weights=weights
        )

    def _reduce_over(
        self, loss: torch.Tensor, tensordict: TensorDictBase, kept: torch.Tensor | None
    ) -> torch.Tensor:
        """TorchRL's reduction of ``loss`` over valid samples, restricted to ``kept`` if given."""
        if kept is None:
            return super()._reduce_loss(loss, tensordict, reduction=self.reduction)
        kept = self._expand_loss_mask(kept, loss)
        if self.reduction == "none":
            # keep the per-sample shape aligned with the input batch, dropped samples at zero
            return super()._reduce_loss(
                torch.where(kept, loss, 0), tensordict, reduction=self.reduction
            )
        return super()._reduce_loss(loss, tensordict, mask=kept, reduction=self.reduction)

    # -- diagnostics ------------------------------------------------------------------------

    def _clip_bounds_or_none(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The log-ratio bounds of the clipped surrogate, ``None`` for the plain ``r * A``.

        A :class:`~torchrl.objectives.ClipPPOLoss` (``MAPPOLoss`` and ``IPPOLoss`` included)
        clips at ``(log(1 - eps_low), log(1 + eps_high))``.
        """
        return self._clip_bounds if isinstance(self, ClipPPOLoss) else None

    @torch.no_grad()
    def _surrogate_terms(
        self,
        advantage: torch.Tensor,
        log_weight: torch.Tensor,
        log_is_weight: torch.Tensor | None,
        in_use: torch.Tensor | None,
        clip_bounds: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> torch.Tensor:
        """The per-sample surrogate of :func:`~torchrl_sd.stats.masked_surrogate_terms`.

        ``advantage`` is the one the surrogate multiplies (normalised as the loss normalises it).
        """
        advantage = _broadcast_advantage_to_log_weight(advantage, log_weight)
        return masked_surrogate_terms(
            log_weight,
            advantage.expand_as(log_weight),
            in_use,
            clip_bounds=clip_bounds,
            log_is_weight=log_is_weight,
        )

    @torch.no_grad()
    def _statistics(
        self,
        log_weight: torch.Tensor,
        log_is_weight: torch.Tensor | None,
        kl_approx: torch.Tensor,
        valid: torch.Tensor | None,
        kept: torch.Tensor | None,
        *,
        torchrl_keys: list[str],
        surrogate: torch.Tensor | None,
        clip_bounds: tuple[torch.Tensor, torch.Tensor] | None,
        kept_ess: torch.Tensor | None,
        kept_clip_fraction: torch.Tensor | None,
    ) -> dict[str, torch.Tensor]:
        """TorchRL's statistics of ``torchrl_keys`` and, with ``diagnostics``, those of sample dropout.

        TorchRL's (of :data:`TORCHRL_STATISTIC_KEYS`) as TorchRL computes them, on every
        sample's ratio (the actor's pass, before the log-ratio of dropped samples is set to 0):
        ``ESS`` per feature over the batch dimension (of shape ``[T]`` for per-token
        log-ratios ``[B, T, 1]``), the ratio's extremes and mean over every entry. The
        diagnostics are every statistic of :data:`DIAGNOSTIC_KEYS` (and ``kept_clip_fraction``),
        aliases included, with ``surrogate`` the per-sample surrogate over the samples in use
        and ``kept_ess`` and ``kept_clip_fraction`` the kept samples' where TorchRL's forward
        computed them already. The ratio and the clipped samples are computed once for both.
        """
        log_behaviour_weight = log_weight if log_is_weight is None else log_weight + log_is_weight
        ratio = log_behaviour_weight.exp()
        clipped = None
        diagnostics_clip = self.diagnostics and kept_clip_fraction is None
        if clip_bounds is not None and (diagnostics_clip or "clip_fraction" in torchrl_keys):
            clipped = (log_weight.clamp(*clip_bounds) != log_weight).to(log_weight.dtype)
        statistics = {}
        if self.diagnostics:
            over_kept = (
                {KEPT_CLIP_FRACTION: clipped} if diagnostics_clip and clipped is not None else {}
            )
            given = {} if kept_clip_fraction is None else {KEPT_CLIP_FRACTION: kept_clip_fraction}
            diagnostics = dropout_diagnostics(
                log_behaviour_weight,
                valid,
                kept,
                over_kept=over_kept,
                surrogate=surrogate,
                ratio=ratio,
                ess=kept_ess,
                kept_means=given,
            )
            statistics.update(loss_diagnostics(diagnostics))
        if "ESS" in torchrl_keys:
            lw = log_behaviour_weight.squeeze(-1)
            ess = (2 * lw.logsumexp(0) - (2 * lw).logsumexp(0)).exp()
            statistics["ESS"] = ess / log_weight.shape[0]
        if "max_ratio" in torchrl_keys:
            statistics["max_ratio"] = ratio.max()
        if "mean_ratio" in torchrl_keys:
            statistics["mean_ratio"] = ratio.mean()
        if "clip_fraction" in torchrl_keys and clipped is not None:
            statistics["clip_fraction"] = clipped.mean()
        if "kl_approx" in torchrl_keys:
            statistics["kl_approx"] = kl_approx.mean()
        return statistics

    @torch.no_grad()
    def ratio_statistics(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Ratio diagnostics of the current policy on ``tensordict``, without gradient.

        Call it after an optimizer step to measure the step (ESPO's ratio deviation, the
        paper's ratio range, Section 5.3). The ``kept_`` statistics are over the samples marked
        by a dropout mask present in ``tensordict`` (for example written by
        :class:`~torchrl_sd.SampleDropoutTransform`), otherwise over every valid sample.

        Returns:
            A TensorDict with ``kept_fraction``, ``kept_ratio_max``, ``kept_ratio_min``,
            ``kept_ESS``, ``ratio_mean_bias`` and ``ratio_deviation`` (see
            :func:`~torchrl_sd.stats.dropout_diagnostics`), and the former names
            ``ratio_max`` and ``ratio_min``.
        """
        log_weight, _, _, log_is_weight = self._log_weight(
            tensordict.copy(), adv_shape=tensordict.batch_size
        )
        if log_is_weight is not None:
            log_weight = log_weight + log_is_weight
        valid = self._validity_mask(tensordict, log_weight)
        kept = None
        keep = tensordict.get(self.tensor_keys.sample_dropout_mask, default=None)
        if keep is not None:
            kept = self._expand_loss_mask(keep.bool(), log_weight)
            kept = kept if valid is None else kept & valid
        return TensorDict(loss_diagnostics(dropout_diagnostics(log_weight, valid, kept)))

    def _parent_forward(
        self, tensordict: TensorDictBase, kept: torch.Tensor | None
    ) -> TensorDictBase:
        """The TorchRL parent's forward on the private copy that carries ``kept``.

        The one place for what the parent's forward does besides its loss terms, and that the
        hooks cannot reach (``SDKLPENPPOLoss``: the update of the KL coefficient ``beta``).
        """
        return super().forward(tensordict)

    def _actor_pass(
        self, tensordict: TensorDictBase, adv_shape: torch.Size
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The actor's one pass of the forward: the detached log-ratio and IS weight, and the KL estimate.

        The pass writes into ``tensordict`` what the actor writes in TorchRL's forward (the
        distribution's parameters and, with a shared trunk such as TorchRL's
        ``ActorValueOperator``, the trunk's output that the critic reads); on a copy instead
        where the parent still needs the input as it was (``KLPENPPOLoss`` reads the behaviour
        policy's distribution parameters there). What it returns, the distribution and the
        log-ratio with its graph, is recorded for the parent's call of :meth:`_log_weight`,
        which uses it as it is: one actor pass and one distribution per forward.
        """
        actor_input = tensordict.copy() if self._actor_pass_on_copy else tensordict
        actor_pass = super()._log_weight(actor_input, adv_shape)
        self._forward_record["actor_pass"] = actor_pass
        log_weight, _, kl_approx, log_is_weight = actor_pass
        # copies, not detached views: AOTAutograd rejects a view of a tensor whose graph is
        # still in use when Dynamo breaks the forward into several graphs (OneHotCategorical);
        # the KL estimate is only read without gradient (:meth:`_statistics`), and seldom
        # (TorchRL's forward reports its own), so it is not copied
        detached = None if log_is_weight is None else log_is_weight.detach().clone()
        return log_weight.detach().clone(), kl_approx, detached

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """TorchRL's forward with the loss terms over the kept samples, and the diagnostics.

        Without dropout (threshold ``None``) TorchRL's forward runs as it is, its own actor pass
        included, and every output of the TorchRL parent class is there with its value; with
        dropout the loss terms are those of the paper's eq. ``obj_cd_ppo`` and TorchRL's
        statistics keep TorchRL's meaning and shape (every sample's ratio). With
        ``diagnostics`` on, the diagnostics of sample dropout (:data:`DIAGNOSTIC_KEYS`) and the
        TorchRL statistics the parent lacks (:data:`ADDED_STATISTIC_KEYS`) are added; without
        dropout and diagnostics the forward is the parent's own.
        """
        if self.dropout_threshold is None and not self.diagnostics:
            return self._parent_forward(tensordict, None)
        tensordict = tensordict.clone(False)
        self._check_input_keys(tensordict)
        advantage, estimated = self._advantage(tensordict)
        if estimated and self.advantage_norm is not None:
            # TorchRL's forward updates the return statistics when it estimates the advantage
            self._scale_advantage(advantage, tensordict, update=True)
        # what TorchRL's forward computes and the diagnostics read again (see
        # :meth:`_log_weight` and :meth:`_maybe_normalize_advantage`): the parent runs on a copy
        # of the input that this forward cannot read back
        record: dict[str, Any] = {}
        # once: TorchRL's ``_clip_bounds`` is a property that computes its two logarithms anew
        clip_bounds = self._clip_bounds_or_none()
        self._forward_record = record
        try:
            if self.dropout_threshold is None:
                kept = None
                # the diagnostics' clipped surrogate is minus TorchRL's per-sample objective:
                # its reductions are deferred, then made as TorchRL makes them (the unclipped
                # surrogate, two operations, is cheaper to compute again)
                per_sample = (
                    self.diagnostics
                    and self._objective_is_surrogate
                    and self.reduction != "none"
                    and clip_bounds is not None
                )
                record["per_sample_losses"] = per_sample
                td_out = self._parent_forward(tensordict, None)
                log_weight, kl_approx = record["log_weight"], record["kl_approx"]
                log_is_weight = record["log_is_weight"]
                valid = self._validity_mask(tensordict, log_weight)
                if per_sample:
                    self._reduce_deferred(td_out, tensordict, log_weight)
            else:
                log_weight, kl_approx, log_is_weight = self._actor_pass(
                    tensordict, advantage.shape[:-1]
                )
                valid = self._validity_mask(tensordict, log_weight)
                kept = self._kept_mask(tensordict, log_weight, valid)
                td_out = self._dropout_forward(tensordict, kept)
        finally:
            self._forward_record = None

        # the parent saw the dropped samples' log-ratio at 0: TorchRL's statistics of the ratio
        # are set again from the actor's pass (its ``kl_approx`` stands: :meth:`_log_weight`
        # hands it the pass's own, unmasked); without dropout the parent's own values stand,
        # and only those it lacks are computed
        torchrl_keys = [
            key
            for key in TORCHRL_STATISTIC_KEYS
            if (kept is not None and key in td_out.keys() and key != "kl_approx")
            or (self.diagnostics and key in ADDED_STATISTIC_KEYS and key not in td_out.keys())
        ]
        if not self.diagnostics and not torchrl_keys:
            return td_out
        surrogate = kept_ess = kept_clip_fraction = None
        if self.diagnostics:
            if kept is None and valid is None:
                # every sample kept: TorchRL's clipped fraction is the kept samples' (a count
                # over every entry, exact); with one log-ratio per sample, TorchRL's ESS (its
                # forward's, when it has one) is the kept samples', by the same operations
                if clip_bounds is not None:
                    kept_clip_fraction = td_out.get("clip_fraction", default=None)
                if log_weight.numel() == log_weight.shape[0]:
                    kept_ess = td_out.get("ESS", default=None)
            surrogate = record.get("surrogate")
            if surrogate is None:
                used_advantage = record.get("advantage")
                if used_advantage is None:
                    used_advantage = self._maybe_normalize_advantage(
                        advantage, tensordict, update_norm=False
                    )
                in_use = valid if kept is None else kept
                surrogate = self._surrogate_terms(
                    used_advantage, log_weight, log_is_weight, in_use, clip_bounds
                )
        td_out.update(
            self._statistics(
                log_weight,
                log_is_weight,
                kl_approx,
                valid,
                kept,
                torchrl_keys=torchrl_keys,
                surrogate=surrogate,
                clip_bounds=clip_bounds,
                kept_ess=kept_ess,
                kept_clip_fraction=kept_clip_fraction,
            )
        )
        return td_out

    def _reduce_deferred(
        self, td_out: TensorDictBase, tensordict: TensorDictBase, log_weight: torch.Tensor
    ) -> None:
        """TorchRL's reduction of each per-sample ``loss_*`` term; the objective's surrogate recorded.

        TorchRL's forward squeezes the last dimension of each term after its reduction; for the
        ``"mean"`` and ``"sum"`` reductions deferred here, that of the per-sample term (already
        done) gives the same scalar.
        """
        loss_objective = td_out["loss_objective"]
        if loss_objective.numel() == log_weight.numel():
            self._forward_record["surrogate"] = -loss_objective.detach().reshape(log_weight.shape)
        for key in [key for key in td_out.keys() if key.startswith("loss_")]:
            td_out.set(key, super()._reduce_loss(td_out[key], tensordict))

    def _dropout_forward(
        self, tensordict: TensorDictBase, kept: torch.Tensor | None
    ) -> TensorDictBase:
        """The parent's forward handed ``kept``, each loss term reduced over its own samples."""
        if kept is None:
            return self._parent_forward(tensordict, kept)
        tensordict.set(_KEPT, kept)
        self._forward_record["per_sample_losses"] = True
        td_out = self._parent_forward(tensordict, kept)
        loss_objective = td_out["loss_objective"]
        if (
            self.diagnostics
            and self._objective_is_surrogate
            and loss_objective.numel() == kept.numel()
        ):
            # per sample, minus the surrogate of :meth:`_surrogate_terms` on the kept samples
            # (the only ones the diagnostics read): the diagnostics reuse it
            self._forward_record["surrogate"] = -loss_objective.detach().reshape(kept.shape)
        td_out.set("loss_objective", self._reduce_over(loss_objective, tensordict, kept))
        if "loss_critic" in td_out.keys():
            critic_kept = kept if self.critic_dropout else None
            td_out.set(
                "loss_critic", self._reduce_over(td_out["loss_critic"], tensordict, critic_kept)
            )
        if "loss_entropy" in td_out.keys():
            loss_entropy = self._reduce_over(td_out["loss_entropy"], tensordict, None)
            if self.on_empty == "skip":
                # a minibatch that keeps nothing contributes nothing, entropy bonus included
                loss_entropy = torch.where(kept.any(), loss_entropy, 0)
            td_out.set("loss_entropy", loss_entropy)
        return td_out


class RatioDropoutLossMixin(SampleDropoutLossMixin):
    """The ratio indicator of SD-PPO and SD-ESPO: ``delta`` and ``side`` before the parent's args.

    ``delta`` is the paper's fixed threshold (eq. ``dropout_indicator``), ``None`` (no dropout)
    or a :class:`~torchrl_sd.criteria.DropoutCriterion` that chooses the kept samples of each
    minibatch from the ratio distribution (see :class:`DropoutThresholdMixin`).
    """

    _keyword_hints = {"rho": "delta"}

    def __init__(
        self,
        actor_network: Any = None,
        critic_network: Any = None,
        *,
        delta: float | DropoutCriterion | None,
        side: Side,
        critic_dropout: bool,
        on_empty: OnEmpty,
        diagnostics: bool = True,
        **kwargs: Any,
    ) -> None:
        self._check_constructor_keywords(kwargs)
        check_choice("side", side, SIDES)
        self.side = side
        self._init_sample_dropout(delta, critic_dropout, on_empty, diagnostics)
        super().__init__(actor_network, critic_network, **kwargs)
        self.delta = delta

    def _computed_dropout_mask(
        self, log_weight: torch.Tensor, tensordict: TensorDictBase, valid: torch.Tensor | None
    ) -> torch.Tensor:
        if not isinstance(self.delta, DropoutCriterion):
            return ratio_dropout_mask(log_weight, self.delta, self.side)
        advantage = None
        if self.delta.needs_advantage:
            # the advantage the surrogate multiplies, standardised over the valid samples (the
            # kept ones, which the loss standardises over, are what is being chosen)
            advantage = tensordict.get(self.tensor_keys.advantage).detach()
            if self.normalize_advantage:
                advantage = masked_standardize(
                    advantage,
                    None if valid is None else self._expand_loss_mask(valid, advantage),
                    exclude_dims=tuple(self.normalize_advantage_exclude_dims),
                )
        return self.delta(log_weight.detach(), advantage, valid, self.side)
