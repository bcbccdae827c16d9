"""Checking a recipe configuration before anything is built, without Hydra.

:func:`validate_config` takes any mapping with attribute access (an OmegaConf ``DictConfig`` from
the recipes, or a ``types.SimpleNamespace``), runs before any environment is built and raises
:class:`ConfigError` with one line naming the offending value.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from typing import Any

import torch

from torchrl_sd.checks import (
    check_bool,
    check_choice,
    check_fraction,
    check_positive,
    check_positive_int,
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
    """``algo.dropout.criterion`` among ``criteria``, with the settings it reads; ``threshold``
    (``delta`` or ``rho``) is the adaptive criterion's start, so it must be set."""
    check_choice("algo.dropout.criterion", dropout.criterion, criteria)
    if dropout.criterion == "quantile":
        check_fraction("algo.dropout.quantile", dropout.quantile)
    if dropout.criterion == "variance":
        check_positive("algo.dropout.variance_target", dropout.variance_target)
    if dropout.criterion == "adaptive":
        check_positive(f"algo.dropout.{threshold}", dropout[threshold])
        check_fraction("algo.dropout.adaptive_target", dropout.adaptive_target, include_one=False)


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
    for name in ("frames_per_batch", "minibatch_size", "epochs"):
        check_positive_int(f"algo.{name}", algo[name])
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or cfg.seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {cfg.seed!r}.")
    check_positive_int("total_frames", cfg.total_frames)
    check_positive_int("num_envs", cfg.num_envs)
    check_positive("algo.gamma", algo.gamma)
    check_positive("algo.lmbda", algo.lmbda)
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
        check_positive("algo.dropout.rho", dropout.rho, allow_none=True)
        # on the per-state KL: the fixed rho, its quantile form, or rho adapted to a kept share
        _check_criterion(dropout, TRPO_CRITERIA, "rho")
        check_positive("algo.max_kl", algo.max_kl)
        check_positive("algo.critic_lr", algo.critic_lr)
        check_positive_int("algo.critic_steps", algo.critic_steps)
    else:
        check_positive("algo.dropout.delta", dropout.delta, allow_none=True)
        check_positive("algo.lr", algo.lr)
        check_positive("algo.clip_epsilon", algo.clip_epsilon)
        _check_criterion(dropout, CRITERIA, "delta")
        check_choice("algo.dropout.side", dropout.side, SIDES)
        check_choice("algo.lr_decay", algo.lr_decay, ("linear", "none"))
    check_positive("algo.early_stop_delta", algo.early_stop_delta, allow_none=True)
    check_choice("algo.dropout.on_empty", dropout.on_empty, ON_EMPTY)
    check_bool("compile", cfg.compile)
    if cfg.compile and resolve_device(cfg.device).type == "cpu" and not _cxx_compiler():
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
    if cfg.eval.interval_frames:
        check_positive_int("eval.episodes", cfg.eval.episodes)
    check_positive_int("checkpoint.interval_iterations", cfg.checkpoint.interval_iterations)
    resolve_device(cfg.device)
    check_env_id(env.family, env.name)
