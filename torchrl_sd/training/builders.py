"""From a checked recipe configuration to the loss module and the advantage estimator.

The functions take any mapping with attribute access (an OmegaConf ``DictConfig`` from the
recipes, or a ``types.SimpleNamespace``), so a user can build the same objects in their own
pipeline; check the configuration first with
:func:`~torchrl_sd.training.validation.validate_config`.
"""

from __future__ import annotations

import threading
from typing import Any

import torch
from tensordict import NestedKey
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import LossModule
from torchrl.objectives.value import GAE

from torchrl_sd.criteria import (
    AdaptiveThreshold,
    DropoutCriterion,
    QuantileThreshold,
    VarianceTargetThreshold,
)
from torchrl_sd.objectives.espo import SDESPOLoss
from torchrl_sd.objectives.ppo import SDClipPPOLoss
from torchrl_sd.objectives.trpo import SDTRPOLoss
from torchrl_sd.transforms import SampleDropoutTransform

#: The minibatch steps a run must plan for ``compile=auto`` to compile them: compiling costs
#: about as much as this many eager steps lose to compiled ones with torch's cache warm (about
#: 2,500 at minibatch 512 and 3,300 at minibatch 64, docs/performance.md), about five times as
#: many with it empty.
COMPILE_BREAK_EVEN_STEPS = 2500


def planned_minibatch_steps(cfg: Any) -> int:
    """The Adam minibatch steps a run of ``cfg`` takes at most, over all its iterations.

    PPO and ESPO: ``epochs * frames_per_batch / minibatch_size`` an iteration (ESPO's early stop
    may take fewer); TRPO: ``critic_steps`` (its natural-gradient step is not compiled). The
    iterations are the whole batches of ``total_frames``, the recipe's budget, so a resumed run
    plans as it did when it started.
    """
    algo = cfg.algo
    iterations = cfg.total_frames // algo.frames_per_batch
    if algo.family == "trpo":
        return iterations * algo.critic_steps
    return iterations * algo.epochs * (algo.frames_per_batch // algo.minibatch_size)


def start_vector_isa_probe() -> threading.Thread:
    """Run Inductor's probe of the CPU's vector instructions in a background thread, now.

    Before its first CPU kernel each process probes which vector instruction sets build and
    load, one child process per candidate (about 1.3 s on an idle 2-core machine,
    docs/performance.md). The probe waits on those children without the GIL, so started before
    the env is built it overlaps with building, the first collection and Dynamo's tracing of the
    step; Inductor then finds the answer in the probe's cache. The answer is the same whichever
    thread computes it (a thread that asks before this one has finished probes again).
    """
    from torch._inductor.cpu_vec_isa import valid_vec_isa_list

    thread = threading.Thread(target=valid_vec_isa_list, name="vector-isa-probe", daemon=True)
    thread.start()
    return thread


def compiles_minibatch_step(cfg: Any, *, compiler_available: bool = True) -> bool:
    """Whether the recipe compiles its minibatch step: ``cfg.compile``, or for ``"auto"``
    whether the run plans :data:`COMPILE_BREAK_EVEN_STEPS` steps or more (and, with
    ``compiler_available=False``, no C++ compiler for the CPU backend: never)."""
    if cfg.compile != "auto":
        return bool(cfg.compile)
    return compiler_available and planned_minibatch_steps(cfg) >= COMPILE_BREAK_EVEN_STEPS


def make_dropout_threshold(dropout: Any, fixed: float | None) -> float | DropoutCriterion | None:
    """The ``delta`` (PPO, ESPO) or ``rho`` (TRPO) of a loss from ``algo.dropout``.

    ``criterion=fixed`` is the paper's threshold ``fixed`` (``dropout.delta`` or ``dropout.rho``;
    ``None``: no dropout); the others are the criteria of :mod:`torchrl_sd.criteria`, with
    ``fixed`` as the adaptive criterion's starting threshold.
    """
    if dropout.criterion == "quantile":
        return QuantileThreshold(dropout.quantile)
    if dropout.criterion == "variance":
        return VarianceTargetThreshold(dropout.variance_target)
    if dropout.criterion == "adaptive":
        return AdaptiveThreshold(fixed, target=dropout.adaptive_target)
    return fixed


def make_loss(algo: Any, actor: ProbabilisticActor, critic: TensorDictModule) -> LossModule:
    """The loss of ``algo.family`` with the paper's settings from ``algo`` (see ``conf/algo``)."""
    dropout = algo.dropout
    if algo.family == "trpo":
        return SDTRPOLoss(
            actor,
            critic,
            rho=make_dropout_threshold(dropout, dropout.rho),
            max_kl=algo.max_kl,
            cg_iterations=algo.cg_iterations,
            cg_damping=algo.cg_damping,
            line_search_steps=algo.line_search_steps,
            backtrack_coeff=algo.backtrack_coeff,
            critic_dropout=dropout.critic_dropout,
            on_empty=dropout.on_empty,
            normalize_advantage=algo.normalize_advantage,
            functional=False,
        )
    common = dict(
        delta=make_dropout_threshold(dropout, dropout.delta),
        side=dropout.side,
        critic_dropout=dropout.critic_dropout,
        on_empty=dropout.on_empty,
        critic_coeff=algo.critic_coeff,
        entropy_coeff=algo.entropy_coeff,
        loss_critic_type="l2",
        normalize_advantage=algo.normalize_advantage,
        # no target parameters are needed: skip swapping functional parameters in every call
        functional=False,
    )
    if algo.family == "espo":
        return SDESPOLoss(actor, critic, **common)
    return SDClipPPOLoss(actor, critic, clip_epsilon=algo.clip_epsilon, **common)


def make_advantage(algo: Any, critic: TensorDictModule) -> GAE:
    """GAE(``algo.gamma``, ``algo.lmbda``) with ``critic``; truncated episodes are bootstrapped.

    Vectorised: TorchRL's default (``vectorized=None``) runs the backward recursion as a Python
    loop over the time steps, about 7 times slower on a 2,048-step batch, to the same values up
    to float32 rounding.
    """
    return GAE(
        gamma=algo.gamma,
        lmbda=algo.lmbda,
        value_network=critic,
        average_gae=False,
        vectorized=True,
    )


def minibatch_keys(loss: LossModule) -> list[NestedKey]:
    """The entries a minibatch step of ``loss`` reads, once the batch has its advantages.

    A collected batch carries more (next observations, rewards, episode statistics). Storing
    only these in the replay buffer makes each ``sample()`` and each compiled step cheaper,
    and changes nothing else: select them with ``batch.select(*keys, strict=False)``, as the
    optional precomputed dropout mask may be absent.
    """
    keys = loss.tensor_keys
    wanted = [
        *loss.actor_network.in_keys,
        *loss.critic_network.in_keys,
        keys.action,
        keys.sample_log_prob,
        keys.advantage,
        keys.value_target,
        keys.sample_dropout_mask,
    ]
    return list(dict.fromkeys(wanted))


def make_replay_buffer(
    algo: Any, loss: LossModule, *, dropout_mask: str = "loss", device: torch.device | str = "cpu"
) -> ReplayBuffer:
    """The buffer of one batch, sampled in ``algo.minibatch_size`` minibatches without replacement.

    A plain :class:`~torchrl.data.ReplayBuffer`: ``TensorDictReplayBuffer``'s priority
    bookkeeping (``"index"``) is not needed. With ``dropout_mask="buffer"`` its transform, a
    :class:`~torchrl_sd.SampleDropoutTransform` of ``loss``, writes the dropout mask as each
    minibatch is sampled, with the parameters before the step on it, as the loss would; the
    loss then uses that mask. With ``"loss"`` the loss computes it.

    Examples:
        >>> from types import SimpleNamespace
        >>> from torchrl_sd.training.agents import make_agent
        >>> from torchrl_sd.training.envs import make_env
        >>> env = make_env("mujoco", "Hopper-v5", seed=0)
        >>> actor, critic = make_agent(env)
        >>> loss = SDClipPPOLoss(actor, critic, delta=1.0)
        >>> algo = SimpleNamespace(frames_per_batch=2048, minibatch_size=512)
        >>> make_replay_buffer(algo, loss, dropout_mask="buffer").batch_size
        512
    """
    if dropout_mask not in ("loss", "buffer"):
        raise ValueError(f"dropout_mask must be 'loss' or 'buffer', got {dropout_mask!r}.")
    return ReplayBuffer(
        storage=LazyTensorStorage(algo.frames_per_batch, device=device),
        sampler=SamplerWithoutReplacement(),
        batch_size=algo.minibatch_size,
        transform=SampleDropoutTransform(loss) if dropout_mask == "buffer" else None,
    )
