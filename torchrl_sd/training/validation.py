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

from torchrl_sd.training.envs import FAMILIES

LOSS_FAMILIES: tuple[str, ...] = ("ppo", "espo", "trpo")
CRITERIA: tuple[str, ...] = ("fixed", "quantile", "variance", "adaptive")
DEVICES: tuple[str, ...] = ("cpu", "cuda", "auto")
LOGGERS: tuple[str, ...] = ("csv", "wandb", "tensorboard")
COLLECTORS: tuple[str, ...] = ("fast", "torchrl")
DROPOUT_MASKS: tuple[str, ...] = ("loss", "buffer")


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names it."""


def _positive(name: str, value: Any, *, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ConfigError(f"{name} must be a positive number, got {value!r}.")


def _positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}.")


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


def validate_config(cfg: Any) -> None:
    """Check a training configuration; raise :class:`ConfigError` at the first bad value."""
    algo, env = cfg.algo, cfg.env
    if algo.family not in LOSS_FAMILIES:
        raise ConfigError(f"algo.family must be one of {LOSS_FAMILIES}, got {algo.family!r}.")
    for name in ("frames_per_batch", "minibatch_size", "epochs"):
        _positive_int(f"algo.{name}", algo[name])
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or cfg.seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {cfg.seed!r}.")
    _positive_int("total_frames", cfg.total_frames)
    _positive_int("num_envs", cfg.num_envs)
    _positive("algo.gamma", algo.gamma)
    _positive("algo.lmbda", algo.lmbda)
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
        _positive("algo.dropout.rho", dropout.rho, allow_none=True)
        _positive("algo.max_kl", algo.max_kl)
        _positive("algo.critic_lr", algo.critic_lr)
        _positive_int("algo.critic_steps", algo.critic_steps)
    else:
        _positive("algo.dropout.delta", dropout.delta, allow_none=True)
        _positive("algo.lr", algo.lr)
        _positive("algo.clip_epsilon", algo.clip_epsilon)
        if dropout.criterion not in CRITERIA:
            raise ConfigError(
                f"algo.dropout.criterion must be one of {CRITERIA}, got {dropout.criterion!r}."
            )
        if dropout.criterion == "quantile" and not (
            isinstance(dropout.quantile, (int, float)) and 0 < dropout.quantile <= 1
        ):
            raise ConfigError(f"algo.dropout.quantile must be in (0, 1], got {dropout.quantile!r}.")
        if dropout.criterion == "variance":
            _positive("algo.dropout.variance_target", dropout.variance_target)
        if dropout.criterion == "adaptive":
            _positive("algo.dropout.delta", dropout.delta)
            if not (
                isinstance(dropout.adaptive_target, (int, float))
                and 0 < dropout.adaptive_target < 1
            ):
                raise ConfigError(
                    f"algo.dropout.adaptive_target must be a kept fraction in (0, 1), "
                    f"got {dropout.adaptive_target!r}."
                )
        if dropout.side not in ("both", "left", "right"):
            raise ConfigError(
                f"algo.dropout.side must be both, left or right, got {dropout.side!r}."
            )
        if algo.lr_decay not in ("linear", "none"):
            raise ConfigError(f"algo.lr_decay must be linear or none, got {algo.lr_decay!r}.")
    _positive("algo.early_stop_delta", algo.early_stop_delta, allow_none=True)
    if dropout.on_empty not in ("keep_all", "skip"):
        raise ConfigError(
            f"algo.dropout.on_empty must be keep_all or skip, got {dropout.on_empty!r}."
        )
    if not isinstance(cfg.compile, bool):
        raise ConfigError(f"compile must be true or false, got {cfg.compile!r}.")
    if cfg.compile and resolve_device(cfg.device).type == "cpu" and not _cxx_compiler():
        raise ConfigError(
            "compile=true on the CPU needs a C++ compiler (g++, clang++ or $CXX) for "
            "torch.compile; install one or set compile=false."
        )
    if not isinstance(cfg.diagnostics.after_step, bool):
        raise ConfigError(
            f"diagnostics.after_step must be true or false, got {cfg.diagnostics.after_step!r}."
        )
    if cfg.collector not in COLLECTORS:
        raise ConfigError(f"collector must be one of {COLLECTORS}, got {cfg.collector!r}.")
    if cfg.dropout_mask not in DROPOUT_MASKS:
        raise ConfigError(f"dropout_mask must be one of {DROPOUT_MASKS}, got {cfg.dropout_mask!r}.")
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
    if cfg.logger.backend not in LOGGERS:
        raise ConfigError(f"logger.backend must be one of {LOGGERS}, got {cfg.logger.backend!r}.")
    if cfg.logger.backend == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
        raise ConfigError(
            "logger=tensorboard needs the tensorboard package: pip install tensorboard."
        )
    if cfg.eval.interval_frames:
        _positive_int("eval.episodes", cfg.eval.episodes)
    _positive_int("checkpoint.interval_iterations", cfg.checkpoint.interval_iterations)
    resolve_device(cfg.device)
    check_env_id(env.family, env.name)
