"""Checking a recipe configuration before anything is built, without Hydra.

:func:`validate_config` takes any mapping with attribute access (an OmegaConf ``DictConfig`` from
the recipes, or a ``types.SimpleNamespace``), runs before any environment is built and raises
:class:`ConfigError` with one line naming the offending value. The bounds of the numeric
fields are declared once, in :data:`BOUNDS`.
"""

from __future__ import annotations

import importlib.util
import math
import os
import shutil
from dataclasses import dataclass
from typing import Any

import torch

from torchrl_sd.checks import (
    check_bool,
    check_choice,
)
from torchrl_sd.masks import ON_EMPTY, SIDES
from torchrl_sd.training.envs import FAMILIES

LOSS_FAMILIES: tuple[str, ...] = ("ppo", "espo", "trpo")
CRITERIA: tuple[str, ...] = ("fixed", "quantile", "variance", "adaptive")
#: Those that read SD-TRPO's per-state KL (the variance target reads the ratios of PPO and ESPO).
TRPO_CRITERIA: tuple[str, ...] = ("fixed", "quantile", "adaptive")
DEVICES: tuple[str, ...] = ("cpu", "cuda", "auto")
LOGGERS: tuple[str, ...] = ("csv", "wandb", "tensorboard")
COLLECTORS: tuple[str, ...] = ("fast", "torchrl")
DROPOUT_MASKS: tuple[str, ...] = ("loss", "buffer")


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names it."""


@dataclass(frozen=True)
class Bound:
    """The values a numeric configuration field may take: ``low``..``high``, each end open or not.

    Args:
        low, high: the ends (``math.inf`` for none; every value must be finite).
        low_open, high_open: whether the end itself is refused.
        integer: only integers (``True`` is not one).
        allow_none: ``null`` is allowed too (the feature is off).
        families: the ``algo.family`` values the field belongs to (``None``: every one).
    """

    low: float
    high: float = math.inf
    low_open: bool = False
    high_open: bool = True
    integer: bool = False
    allow_none: bool = False
    families: tuple[str, ...] | None = None

    def admits(self, value: Any) -> bool:
        """Whether ``value`` is within the bound."""
        if value is None:
            return self.allow_none
        if isinstance(value, bool) or not isinstance(value, int if self.integer else (int, float)):
            return False
        if not math.isfinite(value):
            return False
        above_low = value > self.low if self.low_open else value >= self.low
        below_high = value < self.high if self.high_open else value <= self.high
        return above_low and below_high

    def describe(self) -> str:
        """The bound in words, as the error message says it."""
        kind = "an integer" if self.integer else "a finite number"
        if self.high == math.inf:
            if self.integer:
                what = f"an integer >= {self.low:g}" if self.low != 1 else "a positive integer"
            elif self.low == 0 and self.low_open:
                what = "a positive finite number"
            else:
                what = f"{kind} {'>' if self.low_open else '>='} {self.low:g}"
        else:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            what = f"{kind} in {left}{self.low:g}, {self.high:g}{right}"
        return what + (" or null" if self.allow_none else "")


_PPO_ESPO = ("ppo", "espo")
_TRPO = ("trpo",)
_POSITIVE = Bound(0, low_open=True)
_POSITIVE_INT = Bound(1, integer=True)

#: Every numeric field a user can set, with its bound: the one place they are declared.
#: ``env.*`` values reach the run through the ``algo`` fields and ``total_frames``/``num_envs``
#: they are interpolated into, which are bounded here.
BOUNDS: dict[str, Bound] = {
    "seed": Bound(0, integer=True),
    "total_frames": _POSITIVE_INT,
    "num_envs": _POSITIVE_INT,
    "threads": _POSITIVE_INT,
    "eval.interval_frames": Bound(0, integer=True),
    "eval.episodes": _POSITIVE_INT,
    "eval.max_steps": _POSITIVE_INT,
    "checkpoint.interval_iterations": _POSITIVE_INT,
    "algo.frames_per_batch": _POSITIVE_INT,
    "algo.minibatch_size": _POSITIVE_INT,
    "algo.epochs": _POSITIVE_INT,
    # gamma = 1: the undiscounted return; above 1 the return grows without bound
    "algo.gamma": Bound(0, 1, low_open=True, high_open=False),
    "algo.lmbda": Bound(0, 1, high_open=False),
    "algo.max_grad_norm": Bound(0, low_open=True, allow_none=True),
    "algo.early_stop_delta": Bound(0, low_open=True, allow_none=True),
    "algo.dropout.quantile": Bound(0, 1, low_open=True, high_open=False),
    "algo.dropout.adaptive_target": Bound(0, 1, low_open=True),
    # PPO and ESPO
    "algo.lr": Bound(0, low_open=True, families=_PPO_ESPO),
    "algo.adam_eps": Bound(0, low_open=True, families=_PPO_ESPO),
    # the ratio's clip range [1 - epsilon, 1 + epsilon] must keep its lower end positive
    "algo.clip_epsilon": Bound(0, 1, low_open=True, families=_PPO_ESPO),
    "algo.critic_coeff": Bound(0, families=_PPO_ESPO),
    "algo.entropy_coeff": Bound(0, families=_PPO_ESPO),
    "algo.dropout.delta": Bound(0, low_open=True, allow_none=True, families=_PPO_ESPO),
    "algo.dropout.variance_target": Bound(0, low_open=True, families=_PPO_ESPO),
    # TRPO
    "algo.dropout.rho": Bound(0, low_open=True, allow_none=True, families=_TRPO),
    "algo.max_kl": Bound(0, low_open=True, families=_TRPO),
    "algo.cg_iterations": Bound(1, integer=True, families=_TRPO),
    "algo.cg_damping": Bound(0, families=_TRPO),
    "algo.line_search_steps": Bound(1, integer=True, families=_TRPO),
    "algo.backtrack_coeff": Bound(0, 1, low_open=True, families=_TRPO),
    "algo.critic_lr": Bound(0, low_open=True, families=_TRPO),
    "algo.critic_steps": Bound(1, integer=True, families=_TRPO),
}


def _lookup(cfg: Any, key: str) -> Any:
    value = cfg
    for part in key.split("."):
        value = value[part]
    return value


def check_bounds(cfg: Any) -> None:
    """Raise :class:`ConfigError` for the first field of :data:`BOUNDS` outside its bound."""
    for key, bound in BOUNDS.items():
        if bound.families is not None and cfg.algo.family not in bound.families:
            continue
        value = _lookup(cfg, key)
        if not bound.admits(value):
            raise ConfigError(f"{key} must be {bound.describe()}, got {value!r}.")


def check_env_id(family: str, name: str) -> None:
    """Raise :class:`ConfigError` unless ``name`` is a known task of ``family`` (no env is built)."""
    if family not in FAMILIES:
        raise ConfigError(f"env.family must be one of {FAMILIES}, got {family!r}.")
    if family == "dmc":
        from dm_control import suite

        domain, _, task = name.partition("-")
        if (domain, task) not in suite.ALL_TASKS:
            raise ConfigError(f"env.name {name!r} is not a DeepMind Control task (domain-task).")
        return
    import gymnasium as gym

    if family == "atari":
        if importlib.util.find_spec("ale_py") is None:
            raise ConfigError(
                f"env.name {name!r} needs Atari support: pip install 'torchrl_sd[atari]'."
            )
        import ale_py

        gym.register_envs(ale_py)
        if name not in gym.registry:
            raise ConfigError(
                f"env.name {name!r} (env.game) is not an ALE game with a ROM in ale-py."
            )
        return
    if name not in gym.registry:
        raise ConfigError(f"env.name {name!r} is not a registered Gymnasium environment.")


def _cxx_compiler() -> str | None:
    """The C++ compiler torch.compile's CPU backend would use, if there is one."""
    candidates = (os.environ.get("CXX"), "g++", "clang++", "c++")
    return next((path for c in candidates if c and (path := shutil.which(c))), None)


def cxx_compiler_available(cfg: Any) -> bool:
    """Whether ``torch.compile`` can build kernels for ``cfg.device``: a C++ compiler on the
    CPU (the CUDA backend needs none)."""
    return resolve_device(cfg.device).type != "cpu" or _cxx_compiler() is not None


def resolve_device(name: str) -> torch.device:
    """``"auto"`` is CUDA when available, else the CPU."""
    if name not in DEVICES:
        raise ConfigError(f"device must be one of {DEVICES}, got {name!r}.")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' was asked for but CUDA is not available.")
    return torch.device(name)


def _check_criterion(dropout: Any, criteria: tuple[str, ...], threshold: str) -> None:
    """``algo.dropout.criterion`` among ``criteria``; ``threshold`` (``delta`` or ``rho``) is the
    adaptive criterion's start, so it must be set (its bound and the criteria's settings are
    in :data:`BOUNDS`)."""
    check_choice("algo.dropout.criterion", dropout.criterion, criteria)
    if dropout.criterion == "adaptive" and dropout[threshold] is None:
        raise ConfigError(
            f"algo.dropout.criterion='adaptive' starts from algo.dropout.{threshold}, which is "
            "null; set it to a positive number."
        )


def validate_config(cfg: Any) -> None:
    """Check a training configuration; raise :class:`ConfigError` at the first bad value.

    The checks of single values are the library's (:mod:`torchrl_sd.checks`), named with the
    configuration's dotted keys; their ``ValueError`` becomes a :class:`ConfigError`.
    """
    try:
        _validate(cfg)
    except ConfigError:
        raise
    except ValueError as error:
        raise ConfigError(str(error)) from None


def _validate(cfg: Any) -> None:
    algo, env = cfg.algo, cfg.env
    check_choice("algo.family", algo.family, LOSS_FAMILIES)
    check_bounds(cfg)
    if algo.frames_per_batch % cfg.num_envs:
        raise ConfigError(
            f"algo.frames_per_batch={algo.frames_per_batch} is not a multiple of num_envs={cfg.num_envs}."
        )
    if algo.minibatch_size > algo.frames_per_batch:
        raise ConfigError(
            f"algo.minibatch_size={algo.minibatch_size} is above "
            f"algo.frames_per_batch={algo.frames_per_batch}."
        )
    # PPO and ESPO run epochs of whole minibatches; TRPO's critic draws algo.critic_steps
    # minibatches without replacement, a new permutation once the batch runs out
    if algo.family != "trpo" and algo.frames_per_batch % algo.minibatch_size:
        raise ConfigError(
            f"algo.minibatch_size={algo.minibatch_size} does not divide "
            f"algo.frames_per_batch={algo.frames_per_batch}."
        )
    if cfg.total_frames < algo.frames_per_batch:
        raise ConfigError(
            f"total_frames={cfg.total_frames} is below one batch (algo.frames_per_batch={algo.frames_per_batch})."
        )
    dropout = algo.dropout
    if algo.family == "trpo":
        # on the per-state KL: the fixed rho, its quantile form, or rho adapted to a kept share
        _check_criterion(dropout, TRPO_CRITERIA, "rho")
    else:
        _check_criterion(dropout, CRITERIA, "delta")
        check_choice("algo.dropout.side", dropout.side, SIDES)
        check_choice("algo.lr_decay", algo.lr_decay, ("linear", "none"))
    check_choice("algo.dropout.on_empty", dropout.on_empty, ON_EMPTY)
    if not (isinstance(cfg.compile, bool) or cfg.compile == "auto"):
        raise ConfigError(f"compile must be true, false or auto, got {cfg.compile!r}.")
    if cfg.compile is True and not cxx_compiler_available(cfg):
        raise ConfigError(
            "compile=true on the CPU needs a C++ compiler (g++, clang++ or $CXX) for "
            "torch.compile; install one or set compile=false."
        )
    check_bool("diagnostics.after_step", cfg.diagnostics.after_step)
    check_choice("collector", cfg.collector, COLLECTORS)
    check_choice("dropout_mask", cfg.dropout_mask, DROPOUT_MASKS)
    if cfg.dropout_mask == "buffer":
        if algo.family == "trpo":
            # its mask is the trial step's on the whole batch; the buffer only feeds the critic
            raise ConfigError(
                f"dropout_mask='buffer' is for PPO and ESPO; algo {algo.name!r} (TRPO) computes "
                "its mask on the whole batch in update_actor."
            )
        if dropout.delta is None and dropout.criterion == "fixed":
            raise ConfigError(
                f"dropout_mask='buffer' needs sample dropout; algo {algo.name!r} has "
                "algo.dropout.delta=null."
            )
    check_choice("logger.backend", cfg.logger.backend, LOGGERS)
    if cfg.logger.backend == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
        raise ConfigError(
            "logger=tensorboard needs the tensorboard package: pip install tensorboard."
        )
    resolve_device(cfg.device)
    check_env_id(env.family, env.name)
