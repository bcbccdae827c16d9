"""ESPO's early stop on the ratio deviation, for plain loops and TorchRL trainers.

The rule is ESPO's (Sun et al., "You May Not Need Ratio Clipping in PPO"), which SD-ESPO keeps
(Lin et al., arXiv:2302.02299, Section 4.2, with the threshold ``delta_es`` of its Table 4).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import TrainerHookBase

from torchrl_sd.checks import check_positive

if TYPE_CHECKING:
    from torchrl.trainers import Trainer

    from torchrl_sd.objectives._dropout import SampleDropoutLossMixin


class EarlyStopOnRatioDeviation(TrainerHookBase):
    r"""Stop an iteration's epochs once the ratio deviation ``D = mean|r - 1|`` reaches ``delta_es``.

    ESPO (and SD-ESPO) optimise an unclipped surrogate and bound the policy change by this rule:
    after each optimizer step, ``D`` is measured on the minibatch just trained on, with the
    updated parameters and without the dropout mask; when ``D >= delta_es`` the remaining
    minibatches and epochs of the iteration are skipped. :meth:`reset` starts a new iteration.

    In a plain loop, call :meth:`after_step` (or :meth:`update` with a deviation you measured)
    after each optimizer step and break when it returns ``True``. Registered on a TorchRL
    :class:`~torchrl.trainers.Trainer` with :meth:`register`, it resets before each batch's
    optimisation, measures after each step, and ends the epochs by raising ``StopIteration``
    from the ``process_optim_batch`` stage.

    Args:
        delta_es: the deviation threshold (default 0.25, the paper's).

    Keyword Args:
        loss_module: a sample-dropout loss whose
            :meth:`~torchrl_sd.SDESPOLoss.ratio_statistics` measures ``D``; required by
            :meth:`after_step` and on a trainer.

    Attributes:
        steps: optimizer steps taken in the current iteration.
        stop_step: the step (1-based) at which the rule fired, or ``None``.
        diagnostic_keys: the names of :meth:`diagnostics`.

    Examples:
        >>> stopper = EarlyStopOnRatioDeviation(delta_es=0.25)
        >>> [stopper.update(d) for d in (0.05, 0.12, 0.3)]
        [False, False, True]
        >>> stopper.stop_step
        3
        >>> stopper.reset()
        >>> stopper.stopped, stopper.steps
        (False, 0)
    """

    def __init__(
        self, delta_es: float = 0.25, *, loss_module: SampleDropoutLossMixin | None = None
    ) -> None:
        check_positive("delta_es", delta_es)
        self.delta_es = delta_es
        self.loss_module = loss_module
        self.last_deviation: float | None = None
        self.reset()

    diagnostic_keys: tuple[str, ...] = (
        "early_stop_steps",
        "early_stop_step",
        "early_stop_ratio_deviation",
    )

    def diagnostics(self) -> dict[str, float]:
        """The current iteration's statistics, for a logger in one line.

        ``early_stop_steps``: the optimizer steps taken; ``early_stop_step``: the step at which
        the rule fired (NaN when it has not); ``early_stop_ratio_deviation``: the last measured
        deviation (NaN before the first step).

        Examples:
            >>> stopper = EarlyStopOnRatioDeviation(delta_es=0.25)
            >>> stopper.update(0.3)
            True
            >>> stopper.diagnostics()
            {'early_stop_steps': 1.0, 'early_stop_step': 1.0, 'early_stop_ratio_deviation': 0.3}
        """
        nan = float("nan")
        return {
            "early_stop_steps": float(self.steps),
            "early_stop_step": nan if self.stop_step is None else float(self.stop_step),
            "early_stop_ratio_deviation": nan
            if self.last_deviation is None
            else self.last_deviation,
        }

    def reset(self) -> None:
        """Start a new iteration: no step taken, not stopped."""
        self.steps = 0
        self.stop_step: int | None = None

    @property
    def stopped(self) -> bool:
        """Whether the rule has fired in the current iteration."""
        return self.stop_step is not None

    def update(self, deviation: float | torch.Tensor) -> bool:
        """Record one optimizer step whose ratio deviation was ``deviation``; ``True`` means stop."""
        deviation = float(deviation)
        if deviation != deviation:
            raise ValueError(f"The ratio deviation is NaN at step {self.steps + 1}.")
        self.steps += 1
        self.last_deviation = deviation
        if self.stop_step is None and deviation >= self.delta_es:
            self.stop_step = self.steps
        return self.stopped

    def after_step(self, minibatch: TensorDictBase) -> bool:
        """Measure ``D`` on ``minibatch`` with the current parameters, then :meth:`update`."""
        if self.loss_module is None:
            raise ValueError("after_step needs loss_module=... to measure the ratio deviation.")
        return self.update(self.loss_module.ratio_statistics(minibatch)["ratio_deviation"])

    # -- TorchRL Trainer integration -------------------------------------------------------

    def _gate(self, batch: TensorDictBase) -> TensorDictBase:
        if self.stopped:
            raise StopIteration
        return batch

    def _log_after_step(self, batch: TensorDictBase) -> dict[str, float]:
        self.after_step(batch)
        # not "ratio_deviation": that is the loss's own (before-step) diagnostic
        logs = {"early_stop_ratio_deviation": self.last_deviation}
        if self.stop_step == self.steps:
            logs["early_stop_step"] = float(self.stop_step)
        return logs

    def register(self, trainer: Trainer, name: str = "early_stop_on_ratio_deviation") -> None:
        """Register the reset, the stop gate and the measurement on a TorchRL ``Trainer``."""
        if self.loss_module is None:
            self.loss_module = trainer.loss_module
        trainer.register_module(name, self)
        trainer.register_op("pre_optim_steps", self.reset)
        trainer.register_op("process_optim_batch", self._gate)
        trainer.register_op("post_optim_log", self._log_after_step)

    def state_dict(self) -> dict[str, Any]:
        """The threshold and the current iteration's progress."""
        return {"delta_es": self.delta_es, "steps": self.steps, "stop_step": self.stop_step}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.delta_es = state_dict["delta_es"]
        self.steps = state_dict["steps"]
        self.stop_step = state_dict["stop_step"]
