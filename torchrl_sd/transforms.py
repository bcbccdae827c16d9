"""A TorchRL transform that writes the sample-dropout mask into a tensordict."""

from __future__ import annotations

from typing import TYPE_CHECKING

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

if TYPE_CHECKING:
    from torchrl_sd.objectives._dropout import SampleDropoutLossMixin


class SampleDropoutTransform(Transform):
    """Write the dropout mask of a sample-dropout loss, under its current policy, into the data.

    As a replay-buffer transform it computes the mask when a minibatch is sampled, that is with
    the parameters before the step taken on it, and the loss then uses the mask it finds instead
    of recomputing it. The mask is the one the loss would compute itself
    (:meth:`~torchrl_sd.SDClipPPOLoss.dropout_mask`): the ratio mask for
    :class:`~torchrl_sd.SDClipPPOLoss` and :class:`~torchrl_sd.SDESPOLoss`, the trial-step KL
    mask of :meth:`~torchrl_sd.SDTRPOLoss.update_actor` for :class:`~torchrl_sd.SDTRPOLoss`
    (which costs one natural-gradient step). It does not depend on train or eval
    mode: replay buffers put their transforms in eval mode.

    Args:
        loss_module: the sample-dropout loss whose policy, keys and threshold are used. It is
            referenced, not registered as a submodule, so the transform's ``eval()``/``to()``
            leave the loss alone.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from torchrl.modules import OneHotCategorical, ProbabilisticActor
        >>> from torchrl_sd import SampleDropoutTransform, SDESPOLoss
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(torch.nn.Linear(3, 4), in_keys=["observation"], out_keys=["logits"]),
        ...     in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True)
        >>> loss = SDESPOLoss(actor, critic_network=None, critic_coeff=0.0, delta=0.25)
        >>> with torch.no_grad():
        ...     data = actor(TensorDict({"observation": torch.randn(32, 3)}, batch_size=[32]))
        >>> buffer = ReplayBuffer(storage=LazyTensorStorage(32), transform=SampleDropoutTransform(loss))
        >>> _ = buffer.extend(data)
        >>> buffer.sample(8)["sample_dropout_mask"].all()  # an unchanged policy keeps everything
        tensor(True)
    """

    def __init__(self, loss_module: SampleDropoutLossMixin) -> None:
        mask_key = loss_module.tensor_keys.sample_dropout_mask
        super().__init__(in_keys=[], out_keys=[mask_key])
        # a plain reference: as a submodule the loss would follow the buffer's eval()
        self.__dict__["_loss_module"] = loss_module

    @property
    def loss_module(self) -> SampleDropoutLossMixin:
        """The loss whose mask is written."""
        return self.__dict__["_loss_module"]

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(self.out_keys[0], self.loss_module.dropout_mask(next_tensordict))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the mask into ``tensordict`` and return it."""
        return self._call(tensordict)
