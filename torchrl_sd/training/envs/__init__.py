"""Environments for the recipes: Gymnasium MuJoCo, DeepMind Control and Atari, batched in process."""

from __future__ import annotations

from typing import Literal

import torch

from torchrl_sd.training.envs.normalization import RunningMeanStd
from torchrl_sd.training.envs.simulators import DMControlSimulator, GymnasiumSimulator, Simulator
from torchrl_sd.training.envs.vector_env import SimulatorVectorEnv

Family = Literal["mujoco", "dmc", "atari"]
FAMILIES: tuple[str, ...] = ("mujoco", "dmc", "atari")


def make_simulator(family: Family, name: str, seed: int) -> Simulator:
    """One simulator of ``family``: a Gymnasium id (MuJoCo, ALE) or ``"domain-task"`` (DMC)."""
    if family == "dmc":
        domain, _, task = name.partition("-")
        return DMControlSimulator(domain, task, seed)
    return GymnasiumSimulator(name, seed, atari=family == "atari")


def make_env(
    family: Family,
    name: str,
    *,
    seed: int,
    num_envs: int = 1,
    gamma: float = 0.99,
    device: torch.device | str = "cpu",
) -> SimulatorVectorEnv:
    """The training environment of the paper's settings (see docs/theory.md).

    Continuous control: observations standardised with running statistics and clipped at 10,
    rewards divided by the running std of the discounted return and clipped at 10. Atari: the
    standard preprocessing (see :class:`~torchrl_sd.training.envs.GymnasiumSimulator`) and sign-clipped
    rewards. Simulator ``i`` is seeded with ``seed + i``. Episode returns are always raw.
    """
    if family not in FAMILIES:
        raise ValueError(f"env family must be one of {FAMILIES}, got {family!r}.")
    atari = family == "atari"
    return SimulatorVectorEnv(
        lambda index: make_simulator(family, name, seed + index),
        num_envs,
        gamma=gamma,
        normalize_observations=not atari,
        reward_transform="sign" if atari else "scale",
        device=device,
    )


__all__ = [
    "FAMILIES",
    "DMControlSimulator",
    "GymnasiumSimulator",
    "RunningMeanStd",
    "Simulator",
    "SimulatorVectorEnv",
    "make_env",
    "make_simulator",
]
