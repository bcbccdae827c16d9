"""Sample dropout for deep policy optimization, as native TorchRL components."""

from torchrl_sd.hooks import EarlyStopOnRatioDeviation
from torchrl_sd.masks import apply_on_empty, kl_dropout_mask, ratio_dropout_mask
from torchrl_sd.natural_gradient import conjugate_gradient
from torchrl_sd.objectives.espo import SDESPOLoss
from torchrl_sd.objectives.ppo import SDClipPPOLoss
from torchrl_sd.objectives.trpo import SDTRPOLoss
from torchrl_sd.stats import (
    effective_sample_size,
    masked_max,
    masked_mean,
    masked_min,
    masked_standardize,
    masked_variance,
    per_sample_kl,
)
from torchrl_sd.transforms import SampleDropoutTransform

__all__ = [
    "EarlyStopOnRatioDeviation",
    "SDTRPOLoss",
    "SampleDropoutTransform",
    "SDClipPPOLoss",
    "SDESPOLoss",
    "apply_on_empty",
    "conjugate_gradient",
    "effective_sample_size",
    "kl_dropout_mask",
    "masked_max",
    "masked_mean",
    "masked_min",
    "masked_standardize",
    "masked_variance",
    "per_sample_kl",
    "ratio_dropout_mask",
]
