"""TRPO and SD-TRPO: the natural-gradient trust-region update with KL-based sample dropout."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torchrl.objectives import PPOLoss

from torchrl_sd.checks import check_fraction, check_positive, check_positive_int
from torchrl_sd.criteria import DropoutCriterion
from torchrl_sd.masks import OnEmpty, apply_on_empty, kl_dropout_mask
from torchrl_sd.natural_gradient import (
    assign_flat_parameters,
    conjugate_gradient,
    flat_grad,
    flat_parameters,
    trust_region_step,
)
from torchrl_sd.objectives._dropout import SampleDropoutLossMixin, loss_diagnostics
from torchrl_sd.stats import (
    dropout_diagnostics,
    masked_mean,
    masked_standardize,
    masked_surrogate_terms,
    per_sample_kl,
)


class SDTRPOLoss(SampleDropoutLossMixin, PPOLoss):
    r"""TRPO with KL-based sample dropout (SD-TRPO, Lin et al.); ``rho=None`` is plain TRPO.

    The actor is updated by :meth:`update_actor`, one natural-gradient step per batch that
    maximises the surrogate over the kept samples under a KL trust region,

    .. math::

        \max_\theta \frac{\sum_i m_i r_i(\theta) A_i}{\max(\sum_i m_i, 1)}
        \quad \text{s.t.} \quad
        \overline{KL}(\pi_{old} \| \pi_\theta) \le \text{max\_kl},
        \qquad m_i = 1[KL(\pi_{old}(\cdot|s_i) \| \pi_{\tilde\theta}(\cdot|s_i)) < \rho]

    where :math:`\tilde\theta` is the full natural-gradient step computed on every sample
    (the paper's eq. ``obj_cd_trpo`` and ``kl_based_dropout_indicator``: step on all samples,
    per-sample KL to that trial policy, mask, then the masked gradient, conjugate gradient again
    and the line search on the masked surrogate; the authors' release,
    https://github.com/LinZichuan/sdpo, computed this mask but never applied it). The step is found by
    ``cg_iterations`` of conjugate gradient on Fisher-vector products of the mean KL (plus
    ``cg_damping * v``), scaled to ``s = x sqrt(2 max_kl / x.F.x)``, and backtracked by
    ``backtrack_coeff`` up to ``line_search_steps`` times until the mean KL is at most
    ``kl_tolerance * max_kl`` and the surrogate improved; otherwise the parameters are restored.

    :meth:`forward` returns, like every TorchRL loss, ``loss_objective`` (the negative
    surrogate), ``loss_critic`` (unmasked: train the critic with ordinary gradient steps on it)
    and the diagnostics of :class:`~torchrl_sd.SDClipPPOLoss`, masked with the estimator
    ``(r - 1) - log r < rho`` against the behaviour policy. That is not the mask of the update:
    log the actor's diagnostics from :meth:`update_actor`, which returns them over its own mask,
    after its step. Train the critic on parameters of its own: gradient steps on a torso shared
    with the actor would move the policy after the trust-region step.

    Args:
        actor_network: the policy, a probabilistic TensorDict module.
        critic_network: the value network.

    Keyword Args:
        rho: the KL dropout threshold (default 0.01, the release's ``rho = max_kl``); ``None``
            disables dropout. A criterion that applies to a per-state KL (beyond the paper:
            :class:`~torchrl_sd.QuantileThreshold`, which keeps the share ``q`` of the states
            with the smallest trial KL, or :class:`~torchrl_sd.AdaptiveThreshold` with
            ``measure="kept_fraction"``, whose ``delta`` is ``rho`` steered toward a kept
            fraction, once per update) replaces the fixed ``rho``.
        max_kl: the trust-region radius (default 0.01, the release's MuJoCo setting).
        cg_iterations: conjugate-gradient iterations (default 10).
        cg_damping: Fisher damping (default 0.1).
        line_search_steps: maximum backtracking steps (default 10).
        backtrack_coeff: step shrink factor per backtrack (default 0.5, the release's halvings;
            the paper's table says 0.8).
        kl_tolerance: accept a step whose mean KL is at most ``kl_tolerance * max_kl`` (1.5).
        critic_dropout: mask the critic loss with a mask present in the input (default False).
        on_empty: ``"keep_all"`` (default) or ``"skip"`` (no step) when every sample is dropped.
        normalize_advantage: standardise the advantages over the samples in use (default True).
        entropy_bonus: add an entropy term to ``forward`` (default False; TRPO uses none).
        loss_critic_type: the critic distance (default ``"l2"``).
        **kwargs: forwarded to :class:`~torchrl.objectives.PPOLoss`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
        >>> from torchrl_sd import SDTRPOLoss
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(
        ...         torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...         in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True)
        >>> critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"])
        >>> with torch.no_grad():
        ...     data = actor(TensorDict({"observation": torch.randn(64, 3)}, batch_size=[64]))
        >>> data["advantage"] = torch.randn(64, 1)
        >>> data["value_target"] = torch.randn(64, 1)
        >>> loss = SDTRPOLoss(actor, critic, rho=0.01, max_kl=0.01)
        >>> info = loss.update_actor(data)
        >>> bool(info["step_accepted"]) and float(info["kl"]) <= 1.5 * 0.01
        True
        >>> loss(data)["loss_critic"].backward()  # then step the critic's optimizer
    """

    threshold_name = "rho"
    _keyword_hints = {"delta": "rho"}

    def _check_criterion(self, criterion: DropoutCriterion) -> None:
        if not criterion.applies_to_kl:
            raise ValueError(
                f"rho={criterion!r} does not apply to SD-TRPO's per-state KL: give a number, a "
                "QuantileThreshold or an AdaptiveThreshold with measure='kept_fraction'."
            )

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential | None = None,
        critic_network: TensorDictModule | None = None,
        *,
        rho: float | DropoutCriterion | None = 0.01,
        max_kl: float = 0.01,
        cg_iterations: int = 10,
        cg_damping: float = 0.1,
        line_search_steps: int = 10,
        backtrack_coeff: float = 0.5,
        kl_tolerance: float = 1.5,
        critic_dropout: bool = False,
        on_empty: OnEmpty = "keep_all",
        normalize_advantage: bool = True,
        entropy_bonus: bool = False,
        loss_critic_type: str = "l2",
        **kwargs: Any,
    ) -> None:
        self._check_constructor_keywords(kwargs)
        check_positive("max_kl", max_kl)
        check_positive("cg_damping", cg_damping)
        check_positive("kl_tolerance", kl_tolerance)
        check_fraction("backtrack_coeff", backtrack_coeff, include_one=False)
        check_positive_int("cg_iterations", cg_iterations)
        check_positive_int("line_search_steps", line_search_steps)
        self.max_kl = max_kl
        self.cg_iterations = cg_iterations
        self.cg_damping = cg_damping
        self.line_search_steps = line_search_steps
        self.backtrack_coeff = backtrack_coeff
        self.kl_tolerance = kl_tolerance
        self._init_sample_dropout(rho, critic_dropout, on_empty)
        super().__init__(
            actor_network,
            critic_network,
            normalize_advantage=normalize_advantage,
            entropy_bonus=entropy_bonus,
            loss_critic_type=loss_critic_type,
            **kwargs,
        )
        self.rho = rho

    def _kl_mask(
        self, kl: torch.Tensor, valid: torch.Tensor | None, *, adapt: bool
    ) -> torch.Tensor:
        """The states kept by ``rho`` (a number: ``KL_i < rho``, or a criterion) from their KL."""
        if isinstance(self.rho, DropoutCriterion):
            return self.rho.kl_mask(kl, valid, adapt=adapt)
        return kl_dropout_mask(kl, self.rho)

    def _computed_dropout_mask(
        self, log_weight: torch.Tensor, tensordict: TensorDictBase, valid: torch.Tensor | None
    ) -> torch.Tensor:
        """In :meth:`forward`: KL to the behaviour policy by the ``(r-1) - log r`` estimator.

        An adaptive criterion is read, not moved: it moves with the update's own mask.
        """
        log_ratio = log_weight.detach()
        return self._kl_mask(log_ratio.exp() - 1 - log_ratio, valid, adapt=False)

    def _actor_parameters(self) -> list[torch.Tensor]:
        if self.functional:
            return list(self.actor_network_params.values(True, True))
        return list(self.actor_network.parameters())

    def _trust_region_batch(self, tensordict: TensorDictBase) -> _TrustRegionBatch:
        """The batch with its advantages and the current (= old) policy, without gradient."""
        advantage, _ = self._advantage(tensordict)
        with torch.no_grad():
            log_weight, old_dist, _, _ = self._log_weight(
                tensordict, adv_shape=advantage.shape[:-1]
            )
        valid = self._validity_mask(tensordict, log_weight)
        return _TrustRegionBatch(tensordict, advantage, old_dist, log_weight, valid)

    def _per_sample_surrogate(
        self,
        batch: _TrustRegionBatch,
        in_use: torch.Tensor | None,
        log_weight: torch.Tensor,
        log_is_weight: torch.Tensor | None,
    ) -> torch.Tensor:
        """``r_i A_i`` with the advantages standardised over ``in_use``, 0 outside it."""
        advantage = batch.advantage
        if self.normalize_advantage:
            advantage = masked_standardize(
                advantage, in_use, exclude_dims=tuple(self.normalize_advantage_exclude_dims)
            )
        return masked_surrogate_terms(log_weight, advantage, in_use, log_is_weight=log_is_weight)

    def _policy_terms(
        self, batch: _TrustRegionBatch, kept: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Surrogate over ``kept``, mean KL over the valid samples and per-sample KL, at θ."""
        log_weight, dist, _, log_is_weight = self._log_weight(
            batch.tensordict, adv_shape=batch.advantage.shape[:-1]
        )
        in_use = batch.valid if kept is None else kept
        gain = self._per_sample_surrogate(batch, in_use, log_weight, log_is_weight)
        kl = per_sample_kl(batch.old_dist, dist, log_weight.squeeze(-1)).unsqueeze(-1)
        return masked_mean(gain, in_use), masked_mean(kl, batch.valid), kl

    @torch.no_grad()
    def _update_diagnostics(
        self, batch: _TrustRegionBatch, kept: torch.Tensor | None
    ) -> dict[str, torch.Tensor]:
        """The actor's diagnostics at the current parameters, over the samples the update used.

        Called once the line search has settled the parameters, so the ratios are those after
        the step (the old ones when it was rejected); see :meth:`update_actor`.
        """
        log_weight, _, kl_approx, log_is_weight = self._log_weight(
            batch.tensordict, adv_shape=batch.advantage.shape[:-1]
        )
        in_use = batch.in_use(kept)
        gain = self._per_sample_surrogate(batch, in_use, log_weight, log_is_weight)
        log_behaviour_weight = log_weight if log_is_weight is None else log_weight + log_is_weight
        diagnostics = dropout_diagnostics(
            log_behaviour_weight,
            batch.valid,
            in_use,
            over_valid={"kl_approx": kl_approx},
            surrogate=gain,
        )
        return {"loss_objective": -masked_mean(gain, in_use), **loss_diagnostics(diagnostics)}

    def _natural_gradient_step(
        self, batch: _TrustRegionBatch, kept: torch.Tensor | None, params: list[torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The trust-region step ``s`` on the surrogate over ``kept``, ``g.s``, and the surrogate."""
        surrogate, mean_kl, _ = self._policy_terms(batch, kept)
        gradient = flat_grad(surrogate, params, retain_graph=True)
        kl_gradient = flat_grad(mean_kl, params, create_graph=True)

        def fisher_vector_product(vector: torch.Tensor) -> torch.Tensor:
            hessian_vector = flat_grad(kl_gradient @ vector, params, retain_graph=True)
            return hessian_vector + self.cg_damping * vector

        direction = conjugate_gradient(
            fisher_vector_product, gradient, iterations=self.cg_iterations
        )
        step = trust_region_step(direction, fisher_vector_product(direction), self.max_kl)
        return step, gradient @ step, surrogate.detach()

    def _kept_samples(
        self, batch: _TrustRegionBatch, params: list[torch.Tensor]
    ) -> torch.Tensor | None:
        """The samples the update optimises: ``None`` (every valid one) without dropout.

        With dropout, a mask present in the input, or steps (1)-(3) of SD-TRPO: the full step
        on every sample, ``KL(pi_old || pi_trial) < rho`` per sample, the parameters restored.
        """
        if self.dropout_threshold is None:
            return None
        keep = batch.tensordict.get(self.tensor_keys.sample_dropout_mask, default=None)
        if keep is not None:
            keep = self._expand_loss_mask(keep.bool(), batch.log_weight)
        else:
            old_params = flat_parameters(params)
            step, _, _ = self._natural_gradient_step(batch, None, params)
            assign_flat_parameters(params, old_params + step)
            with torch.no_grad():
                _, _, trial_kl = self._policy_terms(batch, None)
            assign_flat_parameters(params, old_params)
            keep = self._kl_mask(trial_kl, batch.valid, adapt=True)
        return apply_on_empty(keep, batch.valid, self.on_empty)

    def dropout_mask(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The KL mask :meth:`update_actor` would use on ``tensordict`` with the current parameters.

        That is the trial-step mask of SD-TRPO (or a mask already present in the input),
        with ``on_empty`` applied; every valid sample when ``rho`` is ``None``.
        """
        with torch.enable_grad():
            batch = self._trust_region_batch(tensordict.clone(False))
            kept = self._kept_samples(batch, self._actor_parameters())
        return batch.in_use(kept).squeeze(-1)

    def update_actor(self, tensordict: TensorDictBase) -> TensorDict:
        """Perform one (SD-)TRPO update of the actor parameters in place.

        The parameters before the call are the old policy ``pi_old``; the stored log-probs are
        used for the ratio, the distribution under the current parameters for the KL.

        Args:
            tensordict: the whole batch, with the advantage (computed by the value estimator
                when missing), the actions and their log-probs under the behaviour policy.

        Returns:
            A TensorDict of diagnostics: ``kl`` (mean KL of the final policy),
            ``line_search_steps`` (trial steps evaluated), ``step_accepted``,
            ``surrogate_improvement``, ``expected_improvement``, the ``sample_dropout_mask``
            used (shaped like the batch), and the actor's diagnostics of :meth:`forward` taken
            from this update: over the samples the update optimised (its KL mask, not the
            ``(r - 1) - log r`` estimator of :meth:`forward`) and with the final parameters,
            after the accepted step (before it, when the step was rejected):
            ``loss_objective`` (the negative surrogate), ``kept_fraction``, and
            ``kept_surrogate_variance``, ``kept_ratio_max``, ``kept_ratio_min`` and ``kept_ESS``
            over the kept samples, ``ratio_mean_bias``, ``ratio_deviation`` and ``kl_approx``
            over the valid ones (see :func:`~torchrl_sd.stats.dropout_diagnostics`), and the
            former names ``surrogate_variance``, ``ratio_max`` and ``ratio_min``.
        """
        batch = self._trust_region_batch(tensordict.clone(False))
        params = self._actor_parameters()
        old_params = flat_parameters(params)
        kept = self._kept_samples(batch, params)
        step, expected_improvement, old_surrogate = self._natural_gradient_step(batch, kept, params)
        accepted, trials, kl, improvement = self._line_search(
            batch, kept, params, old_params, step, old_surrogate
        )
        return TensorDict(
            {
                "kl": kl,
                "line_search_steps": torch.tensor(trials),
                "step_accepted": torch.tensor(accepted),
                "surrogate_improvement": improvement,
                "expected_improvement": expected_improvement.detach(),
                "sample_dropout_mask": batch.in_use(kept).squeeze(-1),
                **self._update_diagnostics(batch, kept),
            }
        )

    @torch.no_grad()
    def _line_search(
        self,
        batch: _TrustRegionBatch,
        kept: torch.Tensor | None,
        params: list[torch.Tensor],
        old_params: torch.Tensor,
        step: torch.Tensor,
        old_surrogate: torch.Tensor,
    ) -> tuple[bool, int, torch.Tensor, torch.Tensor]:
        """Backtrack along ``step``; keep the first point inside the KL bound that improves."""
        fraction = 1.0
        for trial in range(1, self.line_search_steps + 1):
            assign_flat_parameters(params, old_params + fraction * step)
            surrogate, mean_kl, _ = self._policy_terms(batch, kept)
            improvement = surrogate - old_surrogate
            within_region = bool(mean_kl.isfinite()) and mean_kl <= self.kl_tolerance * self.max_kl
            if within_region and improvement > 0:
                return True, trial, mean_kl, improvement
            fraction *= self.backtrack_coeff
        assign_flat_parameters(params, old_params)
        return (
            False,
            self.line_search_steps,
            torch.zeros_like(mean_kl),
            torch.zeros_like(improvement),
        )


@dataclass
class _TrustRegionBatch:
    """What one TRPO update works on: the batch, its advantages and the old policy."""

    tensordict: TensorDictBase
    advantage: torch.Tensor
    old_dist: torch.distributions.Distribution
    log_weight: torch.Tensor
    valid: torch.Tensor | None

    def in_use(self, kept: torch.Tensor | None) -> torch.Tensor:
        """``kept``, or every valid sample when it is ``None``."""
        if kept is not None:
            return kept
        if self.valid is not None:
            return self.valid
        return torch.ones_like(self.log_weight, dtype=torch.bool)
