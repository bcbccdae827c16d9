"""Sample dropout for deep policy optimization, as native TorchRL components.

This is the library: it needs torch, tensordict and TorchRL only, and nothing in it imports the
recipes' application (the ``training`` and ``report`` subpackages, behind the package's extras).
The public names are imported lazily (PEP 562), so that the torch-free report tool starts without
importing torch and TorchRL.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "SDClipPPOLoss": "torchrl_sd.objectives.ppo",
    "SDESPOLoss": "torchrl_sd.objectives.espo",
    "SDTRPOLoss": "torchrl_sd.objectives.trpo",
    "SDKLPENPPOLoss": "torchrl_sd.objectives.klpen",
    "SDMAPPOLoss": "torchrl_sd.objectives.multiagent",
    "SDIPPOLoss": "torchrl_sd.objectives.multiagent",
    "SDGRPOLoss": "torchrl_sd.objectives.grpo",
    "EarlyStopOnRatioDeviation": "torchrl_sd.hooks",
    "MinibatchStep": "torchrl_sd.optim",
    "SampleDropoutTransform": "torchrl_sd.transforms",
    "AdaptiveThreshold": "torchrl_sd.criteria",
    "DropoutCriterion": "torchrl_sd.criteria",
    "QuantileThreshold": "torchrl_sd.criteria",
    "VarianceTargetThreshold": "torchrl_sd.criteria",
    "adapted_threshold": "torchrl_sd.masks",
    "quantile_dropout_mask": "torchrl_sd.masks",
    "ratio_deviation": "torchrl_sd.masks",
    "variance_target_dropout_mask": "torchrl_sd.masks",
    "apply_on_empty": "torchrl_sd.masks",
    "kl_dropout_mask": "torchrl_sd.masks",
    "kl_quantile_dropout_mask": "torchrl_sd.masks",
    "ratio_dropout_mask": "torchrl_sd.masks",
    "conjugate_gradient": "torchrl_sd.natural_gradient",
    "effective_sample_size": "torchrl_sd.stats",
    "masked_max": "torchrl_sd.stats",
    "masked_mean": "torchrl_sd.stats",
    "masked_min": "torchrl_sd.stats",
    "masked_standardize": "torchrl_sd.stats",
    "masked_surrogate_terms": "torchrl_sd.stats",
    "masked_variance": "torchrl_sd.stats",
    "per_sample_kl": "torchrl_sd.stats",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'torchrl_sd' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return __all__
