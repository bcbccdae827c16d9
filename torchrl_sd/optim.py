"""One optimizer step on a minibatch, eager or compiled into a single graph.

The minibatch step of PPO and ESPO (lines 10-11 of Algorithm 1) is the loss's forward pass, the
gradient of its summed loss terms, gradient-norm clipping and an Adam update. On a CPU with
small networks every one of these is a few dozen tiny kernels, and their per-call overhead, not
the arithmetic, sets the speed. :class:`MinibatchStep` runs the textbook loop, or (``compile=True``)
traces the whole step, loss, gradients (``torch.func.grad``), clipping and
``torch.optim.adam.adam`` (the functional form of :class:`torch.optim.Adam`), into one
``torch.compile`` graph.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch.optim.adam import adam as functional_adam
from torch.utils._pytree import tree_flatten, tree_unflatten
from torchrl.objectives import LossModule


class _Stateless(torch.nn.Module):
    """``loss`` as a plain module, for :func:`torch.func.functional_call`.

    ``functional_call`` walks ``named_parameters(remove_duplicate=False)``, an argument
    TorchRL's ``LossModule.named_parameters`` does not take; a plain parent has the standard walk.
    """

    def __init__(self, loss: LossModule) -> None:
        super().__init__()
        self.loss = loss

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.loss(tensordict)


def clip_by_total_norm(grads: list[torch.Tensor], max_norm: float) -> list[torch.Tensor]:
    """``grads`` scaled by ``min(1, max_norm / (||grads|| + 1e-6))``, as ``clip_grad_norm_``.

    Functional: the compiled step holds its gradients as values, not in ``.grad``.
    """
    total_norm = torch.nn.utils.get_total_norm(grads)
    scale = torch.clamp(max_norm / (total_norm + 1e-6), max=1.0)
    return [grad * scale for grad in grads]


class MinibatchStep:
    r"""Minimise the sum of ``loss``'s ``loss_*`` terms on a minibatch with one Adam step.

    ``step(minibatch)`` computes ``out = loss(minibatch)``, the gradient of
    :math:`\sum_k` ``out[k]`` over ``loss_keys`` with respect to the optimizer's parameters,
    clips it to ``max_grad_norm`` (the total norm, as ``torch.nn.utils.clip_grad_norm_``), takes
    one ``optimizer`` step and returns ``out`` detached.

    With ``compile=False`` that is ``backward()``, ``clip_grad_norm_`` and ``optimizer.step()``.
    With ``compile=True`` the same computation runs as one ``torch.compile`` graph: the gradient
    comes from :func:`torch.func.grad` over the loss and the update from
    ``torch.optim.adam.adam`` on the optimizer's own state (so ``optimizer.state_dict()`` and
    checkpoints work as usual). It matches the eager step to float rounding; the compiled graph
    is built on the first call (seconds on a CPU) and reused while the minibatch's keys, shapes
    and dtypes stay the same. A loss that Dynamo cannot trace whole (TorchRL's
    ``OneHotCategorical``, the Atari policy's, is one) falls back, with a warning, to its forward
    compiled alone and the eager backward, clipping and ``optimizer.step()``. The learning rate
    is read from ``optimizer.param_groups`` at every call, so schedules that assign
    ``group["lr"]`` work unchanged.

    Args:
        loss: a TorchRL loss module whose parameters include the optimizer's (built with
            ``functional=False`` when compiled, as the recipes build it).
        optimizer: a :class:`torch.optim.Adam` with one parameter group (any Adam setting but
            ``amsgrad`` and ``differentiable`` when compiled).

    Keyword Args:
        loss_keys: the output entries summed into the minimised loss; missing ones are skipped
            (``loss_entropy`` is absent without an entropy bonus).
        max_grad_norm: clip the gradients' total norm to this; ``None`` does not clip.
        compile: trace the step into one graph with ``torch.compile``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sd import SDClipPPOLoss
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(
        ...         torch.nn.Sequential(MLP(in_features=11, out_features=6), NormalParamExtractor()),
        ...         in_keys=["observation"], out_keys=["loc", "scale"],
        ...     ),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True,
        ... )
        >>> critic = ValueOperator(MLP(in_features=11, out_features=1), in_keys=["observation"])
        >>> loss = SDClipPPOLoss(actor, critic, delta=0.5, functional=False)
        >>> optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4)
        >>> step = MinibatchStep(loss, optimizer, max_grad_norm=0.5)
        >>> minibatch = TensorDict(
        ...     observation=torch.randn(64, 11), action=torch.randn(64, 3),
        ...     action_log_prob=torch.randn(64) - 3, advantage=torch.randn(64, 1),
        ...     value_target=torch.randn(64, 1), batch_size=[64],
        ... )
        >>> float(step(minibatch)["kept_fraction"]) <= 1.0
        True
    """

    def __init__(
        self,
        loss: LossModule,
        optimizer: torch.optim.Optimizer,
        *,
        loss_keys: Sequence[str] = ("loss_objective", "loss_critic", "loss_entropy"),
        max_grad_norm: float | None = None,
        compile: bool = False,
    ) -> None:
        if len(optimizer.param_groups) != 1:
            raise ValueError(
                f"MinibatchStep takes an optimizer with one parameter group, "
                f"got {len(optimizer.param_groups)}."
            )
        group = optimizer.param_groups[0]
        if compile:
            if loss.functional:
                raise ValueError(
                    "compile=True needs a loss built with functional=False: a functional "
                    "loss swaps its parameters in at every call, which torch.func cannot trace."
                )
            if type(optimizer) is not torch.optim.Adam:
                name = type(optimizer).__name__
                raise TypeError(f"compile=True traces torch.optim.Adam's update, got {name}.")
            for flag in ("amsgrad", "differentiable"):
                if group[flag]:
                    raise ValueError(f"compile=True does not support Adam with {flag}=True.")
        self.loss, self.optimizer = loss, optimizer
        self.loss_keys = tuple(loss_keys)
        self.max_grad_norm = max_grad_norm
        self.parameters: list[torch.nn.Parameter] = list(group["params"])
        self._forward: Callable[[TensorDictBase], TensorDictBase] = loss
        self._graph: Callable[..., TensorDictBase] | None = None
        self._traced = False
        if compile:
            # Adam's settings, read once: in the graph, a Python number is a constant to guard on
            self._adam_settings = {
                "beta1": group["betas"][0],
                "beta2": group["betas"][1],
                "weight_decay": group["weight_decay"],
                "eps": group["eps"],
                "maximize": group["maximize"],
                "decoupled_weight_decay": group.get("decoupled_weight_decay", False),
            }
            stateless = _Stateless(loss)
            name_of = {id(p): name for name, p in torch.nn.Module.named_parameters(stateless)}
            missing = [i for i, p in enumerate(self.parameters) if id(p) not in name_of]
            if missing:
                raise ValueError(f"optimizer parameters {missing} are not parameters of the loss.")
            self._stateless = stateless
            self._names = [name_of[id(p)] for p in self.parameters]
            # a tensor, not a float: a changed float would recompile the graph
            self._lr = torch.zeros((), device=self.parameters[0].device)
            # tensordict registers TensorDict's pytree constructor on first use, and the graph's
            # guards check the registry's size: register it now, or the second call recompiles
            tree_unflatten(*tree_flatten(TensorDict()))
            self._graph = torch.compile(self._fused_step, fullgraph=True)

    def __call__(self, minibatch: TensorDictBase) -> TensorDictBase:
        if self._graph is None:
            return self._eager_step(minibatch)
        self._lr.fill_(self.optimizer.param_groups[0]["lr"])
        exp_avgs, exp_avg_sqs, steps = self._adam_state()
        try:
            out = self._graph(minibatch, exp_avgs, exp_avg_sqs, steps, self._lr)
        except torch._dynamo.exc.Unsupported as error:
            if self._traced:
                raise
            # raised while tracing, before the graph ran: nothing has been updated yet
            reason = str(error).splitlines()[0]
            warnings.warn(
                f"MinibatchStep: this loss cannot be traced as one graph ({reason}); "
                "compiling its forward alone, with eager backward, clipping and Adam.",
                stacklevel=2,
            )
            self._graph = None
            self._forward = torch.compile(self.loss)
            return self._eager_step(minibatch)
        self._traced = True
        return out

    def total_loss(self, out: TensorDictBase) -> torch.Tensor:
        """The sum of the ``loss_keys`` entries of a loss output (the minimised quantity)."""
        return sum(out[key] for key in self.loss_keys if key in out.keys())

    def _eager_step(self, minibatch: TensorDictBase) -> TensorDictBase:
        out = self._forward(minibatch)
        self.optimizer.zero_grad()
        self.total_loss(out).backward()
        if self.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.parameters, self.max_grad_norm)
        self.optimizer.step()
        return out.detach()

    def _adam_state(self) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
        """The optimizer's moment and step tensors, created as ``Adam`` creates them if absent."""
        state = self.optimizer.state
        for p in self.parameters:
            if p not in state or not state[p]:
                state[p] = {
                    "step": torch.zeros((), dtype=torch.float32, device=p.device),
                    "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                    "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                }
        entries = [state[p] for p in self.parameters]
        return (
            [s["exp_avg"] for s in entries],
            [s["exp_avg_sq"] for s in entries],
            [s["step"] for s in entries],
        )

    def _objective(
        self, values: tuple[torch.Tensor, ...], minibatch: TensorDictBase
    ) -> tuple[torch.Tensor, tuple[TensorDictBase, dict[str, torch.Tensor]]]:
        # A loss may update a buffer in its forward (an adaptive threshold or coefficient); a
        # grad transform cannot mutate a tensor it captured, so the forward gets copies and the
        # step writes them back after the transform
        buffers = {name: buffer.clone() for name, buffer in self._stateless.named_buffers()}
        tensors = {**dict(zip(self._names, values, strict=True)), **buffers}
        out = torch.func.functional_call(self._stateless, tensors, (minibatch,))
        return self.total_loss(out), (out, buffers)

    def _fused_step(
        self,
        minibatch: TensorDictBase,
        exp_avgs: list[torch.Tensor],
        exp_avg_sqs: list[torch.Tensor],
        steps: list[torch.Tensor],
        lr: torch.Tensor,
    ) -> Any:
        values = tuple(p.detach() for p in self.parameters)
        grads, (out, buffers) = torch.func.grad(self._objective, has_aux=True)(values, minibatch)
        grads = list(grads)
        with torch.no_grad():
            for name, buffer in self._stateless.named_buffers():
                buffer.copy_(buffers[name])
        if self.max_grad_norm is not None:
            grads = clip_by_total_norm(grads, self.max_grad_norm)
        with torch.no_grad():
            functional_adam(
                self.parameters,
                grads,
                exp_avgs,
                exp_avg_sqs,
                [],
                steps,
                foreach=True,
                capturable=True,
                amsgrad=False,
                lr=lr,
                **self._adam_settings,
            )
        return out
