"""Sample dropout for TorchRL's multi-agent PPO losses (MAPPO and IPPO)."""

from __future__ import annotations

from typing import Any

from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torchrl.objectives.multiagent import IPPOLoss, MAPPOLoss

from torchrl_sd.criteria import DropoutCriterion
from torchrl_sd.masks import OnEmpty, Side
from torchrl_sd.objectives._dropout import RatioDropoutLossMixin

_MULTI_AGENT_DOC = r"""

    The mask is per agent and per sample: with the log-probability under
    ``("agents", "action_log_prob")`` of shape ``[*B, n_agents]``, ``m`` has that shape, and an
    agent's sample is dropped when that agent's ratio ``r_{i,k}`` left the band, whatever the
    other agents' ratios are (IPPO and MAPPO factorise the policy per agent, and so does the
    ratio). With ``k`` the agent and the clipped gain ``g_{i,k}`` of
    :class:`~torchrl_sd.SDClipPPOLoss`,

    .. math::

        L_\pi = -\frac{\sum_{i,k} m_{i,k}\, g_{i,k}}{\max(\sum_{i,k} m_{i,k}, 1)}, \qquad
        L_V = c_V \frac{\sum_{i,k} m_{i,k}\, \ell(V_k(s_i), R_{i,k})}{\max(\sum_{i,k} m_{i,k}, 1)}

    and, with the parent's default ``normalize_advantage=True`` and
    ``normalize_advantage_exclude_dims=(-2,)``, each agent's advantages are standardised with
    the mean and std of that agent's kept samples. TorchRL's validity masks (shape ``[*B]``)
    broadcast over the agents. A criterion of :mod:`torchrl_sd.criteria` reads the ratios of
    every agent and sample of the minibatch together. A value normaliser (``value_norm``) is
    updated with every value target, as without dropout: the targets are data, the mask only
    chooses which samples the critic loss averages.

    Args:
        actor_network: the per-agent policy, a probabilistic TensorDict module.
        critic_network: the value network, returning one value per agent.

    Keyword Args:
        delta: the dropout threshold (default 1.0, SD-PPO's), ``None`` to disable dropout, or a
            criterion of :mod:`torchrl_sd.criteria`.
        side: ``"both"`` (``|r-1| < delta``), ``"left"`` (``1-r < delta``) or ``"right"``
            (``r-1 < delta``).
        critic_dropout: mask the critic loss too (default ``True``).
        on_empty: ``"keep_all"`` (default) or ``"skip"``, as in :class:`~torchrl_sd.SDClipPPOLoss`;
            "nothing kept" is over every agent and sample of the minibatch.
        **kwargs: forwarded to the TorchRL parent (``value_norm``, ``clip_epsilon``,
            ``entropy_coeff``, ``normalize_advantage``, ...).

    The output holds every entry of the parent and the diagnostics of
    :class:`~torchrl_sd.SDClipPPOLoss`, over every agent and sample;
    :meth:`~torchrl_sd.SDClipPPOLoss.dropout_mask` returns the ``[*B, n_agents]`` mask.
    ``delta=None`` gives exactly the parent.
"""


class SDMAPPOLoss(RatioDropoutLossMixin, MAPPOLoss):
    __doc__ = (
        r"""MAPPO (centralised critic) with sample dropout: a drop-in for :class:`~torchrl.objectives.multiagent.MAPPOLoss`."""
        + _MULTI_AGENT_DOC
        + r"""
    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MultiAgentMLP, OneHotCategorical, ProbabilisticActor
        >>> from torchrl_sd import SDMAPPOLoss
        >>> n_agents, n_obs, batch = 3, 4, 8
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(torch.nn.Linear(n_obs, 5), in_keys=[("agents", "observation")],
        ...                      out_keys=[("agents", "logits")]),
        ...     in_keys=[("agents", "logits")], out_keys=[("agents", "action")],
        ...     distribution_class=OneHotCategorical, return_log_prob=True,
        ...     log_prob_key=("agents", "action_log_prob"))
        >>> critic = TensorDictModule(  # centralised: each agent's value from every observation
        ...     MultiAgentMLP(n_agent_inputs=n_obs, n_agent_outputs=1, n_agents=n_agents,
        ...                   centralized=True, share_params=True, depth=1, num_cells=8),
        ...     in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")])
        >>> loss = SDMAPPOLoss(actor, critic, delta=0.5)
        >>> loss.set_keys(action=("agents", "action"), sample_log_prob=("agents", "action_log_prob"),
        ...               advantage=("agents", "advantage"), value=("agents", "state_value"),
        ...               value_target=("agents", "value_target"))
        >>> data = TensorDict(
        ...     {"agents": TensorDict({"observation": torch.randn(batch, n_agents, n_obs)},
        ...                           batch_size=[batch, n_agents])}, batch_size=[batch])
        >>> with torch.no_grad():
        ...     data = actor(data)
        >>> data["agents", "advantage"] = torch.randn(batch, n_agents, 1)
        >>> data["agents", "value_target"] = torch.randn(batch, n_agents, 1)
        >>> out = loss(data)
        >>> loss.dropout_mask(data).shape  # one entry per sample and agent
        torch.Size([8, 3])
        >>> float(out["kept_fraction"])
        1.0
    """
    )

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential | None = None,
        critic_network: TensorDictModule | None = None,
        *,
        delta: float | DropoutCriterion | None = 1.0,
        side: Side = "both",
        critic_dropout: bool = True,
        on_empty: OnEmpty = "keep_all",
        **kwargs: Any,
    ) -> None:
        super().__init__(
            actor_network,
            critic_network,
            delta=delta,
            side=side,
            critic_dropout=critic_dropout,
            on_empty=on_empty,
            **kwargs,
        )


class SDIPPOLoss(RatioDropoutLossMixin, IPPOLoss):
    __doc__ = (
        r"""IPPO (one critic per agent) with sample dropout: a drop-in for :class:`~torchrl.objectives.multiagent.IPPOLoss`."""
        + _MULTI_AGENT_DOC
        + r"""
    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import OneHotCategorical, ProbabilisticActor
        >>> from torchrl_sd import SDIPPOLoss
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(torch.nn.Linear(4, 5), in_keys=[("agents", "observation")],
        ...                      out_keys=[("agents", "logits")]),
        ...     in_keys=[("agents", "logits")], out_keys=[("agents", "action")],
        ...     distribution_class=OneHotCategorical, return_log_prob=True,
        ...     log_prob_key=("agents", "action_log_prob"))
        >>> critic = TensorDictModule(torch.nn.Linear(4, 1), in_keys=[("agents", "observation")],
        ...                           out_keys=[("agents", "state_value")])
        >>> loss = SDIPPOLoss(actor, critic, delta=0.5, on_empty="skip")
        >>> float(loss.delta), loss.on_empty
        (0.5, 'skip')
    """
    )

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential | None = None,
        critic_network: TensorDictModule | None = None,
        *,
        delta: float | DropoutCriterion | None = 1.0,
        side: Side = "both",
        critic_dropout: bool = True,
        on_empty: OnEmpty = "keep_all",
        **kwargs: Any,
    ) -> None:
        super().__init__(
            actor_network,
            critic_network,
            delta=delta,
            side=side,
            critic_dropout=critic_dropout,
            on_empty=on_empty,
            **kwargs,
        )
