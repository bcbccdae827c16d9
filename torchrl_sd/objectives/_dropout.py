"""What the three sample-dropout losses share: the mask, the masked reductions, the diagnostics.

The forward pass here is TorchRL's PPO forward with the dropout mask threaded through it (see
docs/theory.md). It composes the parent loss's own building blocks (``_log_weight``,
``loss_critic``, ``_get_entropy``, ``_reduce_loss``, the value estimator) and differs from it only
in what the paper changes: which samples the objective, the critic loss and the advantage
statistics are taken over.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from tensordict.nn import dispatch
from torchrl.objectives.ppo import _check_advantage_broadcast
from torchrl.objectives.utils import _sum_td_features

from torchrl_sd.masks import (
    ON_EMPTY,
    SIDES,
    OnEmpty,
    Side,
    apply_on_empty,
    check_choice,
    check_threshold,
    ratio_dropout_mask,
)
from torchrl_sd.stats import dropout_diagnostics, masked_mean, masked_standardize

DIAGNOSTIC_KEYS: tuple[str, ...] = (
    "kept_fraction",
    "surrogate_variance",
    "ratio_max",
    "ratio_min",
    "ratio_mean_bias",
    "ratio_deviation",
    "kl_approx",
    "ESS",
)


class SampleDropoutLossMixin:
    """Sample dropout for a TorchRL PPO-family loss; mixed in before the TorchRL parent class.

    Subclasses set :attr:`threshold_name` (``"delta"`` or ``"rho"``), implement
    :meth:`_computed_dropout_mask` and, when the surrogate is not ``r * A``, :meth:`_surrogate`.
    """

    threshold_name: str = "delta"
    surrogate_diagnostic_keys: tuple[str, ...] = ()

    def _init_sample_dropout(
        self, threshold: float | None, critic_dropout: bool, on_empty: OnEmpty
    ) -> None:
        check_threshold(self.threshold_name, threshold)
        check_choice("on_empty", on_empty, ON_EMPTY)
        if not isinstance(critic_dropout, bool):
            raise ValueError(f"critic_dropout must be a bool, got {critic_dropout!r}.")
        self.critic_dropout = critic_dropout
        self.on_empty = on_empty

    @property
    def dropout_threshold(self) -> float | None:
        """The threshold (``delta`` or ``rho``); ``None`` disables sample dropout."""
        return getattr(self, self.threshold_name)

    @property
    def out_keys(self) -> list[str]:
        """The entries of the output: the losses, then the diagnostics."""
        if self._out_keys is None:
            keys = ["loss_objective"]
            if self.entropy_bonus:
                keys.extend(["entropy", "loss_entropy"])
            if self._has_critic:
                keys.append("loss_critic")
            if self.clip_value:
                keys.append("value_clip_fraction")
            keys.extend(self.surrogate_diagnostic_keys)
            keys.extend(DIAGNOSTIC_KEYS)
            self._out_keys = keys
        return self._out_keys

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

    def _computed_dropout_mask(self, log_weight: torch.Tensor) -> torch.Tensor | None:
        """The dropout indicator of this loss from the log-ratio, or ``None`` (keep every sample)."""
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
            keep = self._computed_dropout_mask(log_weight)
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
        log_weight, _, _, _ = self._log_weight(tensordict, adv_shape=tensordict.batch_size)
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

    def _sanitize_value_target(
        self, tensordict: TensorDictBase, in_use: torch.Tensor | None
    ) -> None:
        """Zero the value targets of the samples out of the critic loss (see ``forward``)."""
        target = tensordict.get(self.tensor_keys.value_target, default=None)
        if in_use is None or target is None:
            return
        tensordict.set(
            self.tensor_keys.value_target,
            torch.where(self._expand_loss_mask(in_use, target), target, 0),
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

    def _standardize_advantage(
        self, advantage: torch.Tensor, tensordict: TensorDictBase
    ) -> torch.Tensor:
        """Standardise over the kept samples when dropout is on (as in the authors' release)."""
        keep = tensordict.get(self.tensor_keys.sample_dropout_mask, default=None)
        if self.dropout_threshold is None or keep is None:
            return super()._standardize_advantage(advantage, tensordict)
        kept = self._expand_loss_mask(keep.bool(), advantage)
        return masked_standardize(
            advantage, kept, exclude_dims=tuple(self.normalize_advantage_exclude_dims)
        )

    # -- the objective ----------------------------------------------------------------------

    def _surrogate(
        self,
        log_weight: torch.Tensor,
        log_is_weight: torch.Tensor | None,
        advantage: torch.Tensor,
        kept: torch.Tensor | None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Per-sample surrogate ``r * A`` to maximise, and extra per-sample diagnostics.

        The diagnostics are averaged over the kept samples (``kept``, ``None``: every sample).
        """
        log_behaviour_weight = log_weight if log_is_weight is None else log_weight + log_is_weight
        return log_behaviour_weight.exp() * advantage, {}

    def _reduce_kept(
        self, loss: torch.Tensor, tensordict: TensorDictBase, kept: torch.Tensor | None
    ) -> torch.Tensor:
        """TorchRL's reduction of ``loss`` over valid samples, restricted to ``kept`` if given."""
        if kept is None:
            return self._reduce_loss(loss, tensordict).squeeze(-1)
        if self.reduction == "none":
            # keep the per-sample shape aligned with the input batch, dropped samples at zero
            return self._reduce_loss(torch.where(kept, loss, 0), tensordict).squeeze(-1)
        return self._reduce_loss(loss, tensordict, mask=kept).squeeze(-1)

    @torch.no_grad()
    def ratio_statistics(self, tensordict: TensorDictBase) -> TensorDict:
        """Ratio diagnostics of the current policy on ``tensordict``, without gradient.

        Call it after an optimizer step to measure the step (ESPO's ratio deviation, the
        paper's ratio range). The range is taken over the samples marked by a dropout mask
        present in ``tensordict`` (for example written by
        :class:`~torchrl_sd.SampleDropoutTransform`), otherwise over every valid sample.

        Returns:
            A TensorDict with ``kept_fraction``, ``ratio_max``, ``ratio_min``,
            ``ratio_mean_bias``, ``ratio_deviation`` and ``ESS``
            (see :func:`~torchrl_sd.stats.dropout_diagnostics`).
        """
        log_weight, _, _, log_is_weight = self._log_weight(
            tensordict, adv_shape=tensordict.batch_size
        )
        if log_is_weight is not None:
            log_weight = log_weight + log_is_weight
        valid = self._validity_mask(tensordict, log_weight)
        kept = None
        keep = tensordict.get(self.tensor_keys.sample_dropout_mask, default=None)
        if keep is not None:
            kept = self._expand_loss_mask(keep.bool(), log_weight)
            kept = kept if valid is None else kept & valid
        return TensorDict(dropout_diagnostics(log_weight, valid, kept))

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The losses over the kept samples and the diagnostics listed in docs/theory.md."""
        tensordict = tensordict.clone(False)
        self._check_input_keys(tensordict)
        advantage, update_norm = self._advantage(tensordict)
        log_weight, dist, kl_approx, log_is_weight = self._log_weight(
            tensordict, adv_shape=advantage.shape[:-1]
        )
        valid = self._validity_mask(tensordict, log_weight)
        kept = self._kept_mask(tensordict, log_weight, valid)
        if kept is not None:
            tensordict.set(self.tensor_keys.sample_dropout_mask, kept.squeeze(-1))
        advantage = self._maybe_normalize_advantage(advantage, tensordict, update_norm=update_norm)
        _check_advantage_broadcast(advantage, log_weight)

        kept_or_valid = valid if kept is None else kept
        if kept_or_valid is not None:
            # Samples out of the loss leave the graph: an overflowing ratio (the very samples
            # dropout removes) times a zero selector would be NaN in the backward pass.
            advantage = torch.where(kept_or_valid, advantage, 0)
            surrogate_log_weight = torch.where(kept_or_valid, log_weight, 0)
        else:
            surrogate_log_weight = log_weight
        gain, surrogate_diagnostics = self._surrogate(
            surrogate_log_weight, log_is_weight, advantage, kept_or_valid
        )
        td_out = TensorDict({"loss_objective": self._reduce_kept(-gain, tensordict, kept)})

        if self.entropy_bonus:
            entropy = self._get_entropy(dist, adv_shape=advantage.shape[:-1])
            if is_tensor_collection(entropy):
                td_out.set("composite_entropy", entropy.detach())
                total_entropy = _sum_td_features(entropy)
            else:
                total_entropy = entropy
            td_out.set("entropy", masked_mean(total_entropy.detach(), valid))
            loss_entropy = self._reduce_kept(self._weighted_loss_entropy(entropy), tensordict, None)
            if kept is not None and self.on_empty == "skip":
                # a minibatch that keeps nothing contributes nothing, entropy bonus included
                loss_entropy = torch.where(kept.any(), loss_entropy, torch.zeros_like(loss_entropy))
            td_out.set("loss_entropy", loss_entropy)
        if self._has_critic:
            critic_kept = kept if self.critic_dropout else None
            self._sanitize_value_target(tensordict, valid if critic_kept is None else critic_kept)
            loss_critic, value_clip_fraction, explained_variance = self.loss_critic(tensordict)
            td_out.set("loss_critic", self._reduce_kept(loss_critic, tensordict, critic_kept))
            if value_clip_fraction is not None:
                td_out.set("value_clip_fraction", value_clip_fraction)
            if explained_variance is not None:
                td_out.set("explained_variance", explained_variance)

        log_behaviour_weight = log_weight if log_is_weight is None else log_weight + log_is_weight
        td_out.update(
            dropout_diagnostics(
                log_behaviour_weight.detach(),
                valid,
                kept,
                over_valid={"kl_approx": kl_approx.detach()},
                over_kept=surrogate_diagnostics,
                surrogate=gain.detach(),
            )
        )
        self._clear_weakrefs(
            tensordict,
            td_out,
            "actor_network_params",
            "critic_network_params",
            "target_actor_network_params",
            "target_critic_network_params",
        )
        return td_out


class RatioDropoutLossMixin(SampleDropoutLossMixin):
    """The ratio indicator of SD-PPO and SD-ESPO: ``delta`` and ``side`` before the parent's args."""

    def __init__(
        self,
        actor_network: Any = None,
        critic_network: Any = None,
        *,
        delta: float | None,
        side: Side,
        critic_dropout: bool,
        on_empty: OnEmpty,
        **kwargs: Any,
    ) -> None:
        check_choice("side", side, SIDES)
        self.delta = delta
        self.side = side
        self._init_sample_dropout(delta, critic_dropout, on_empty)
        super().__init__(actor_network, critic_network, **kwargs)

    def _computed_dropout_mask(self, log_weight: torch.Tensor) -> torch.Tensor:
        return ratio_dropout_mask(log_weight, self.delta, self.side)
