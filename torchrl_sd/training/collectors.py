"""A lean on-policy collector for :class:`~torchrl_sd.training.envs.SimulatorVectorEnv`.

TorchRL's :class:`~torchrl.collectors.Collector` builds, checks and copies TensorDicts at every
environment step; on a CPU with one small MLP policy that overhead, not the physics, sets the
frame rate. :class:`SimulatorCollector` runs the same rollout with plain tensors and builds one
TensorDict per batch, in the layout TorchRL's collector produces (``[num_envs, T]``, with a
``"next"`` sub-TensorDict), so the rest of a TorchRL pipeline (GAE, replay buffers, losses) is
unchanged. Given the same random state it yields the same batches as TorchRL's collector.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import (
    AddStateIndependentNormalScale,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal

from torchrl_sd.training.envs.vector_env import SimulatorVectorEnv

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


class PolicySampler(Protocol):
    """Samples actions one step at a time and gives their log-probabilities once per batch.

    ``start_batch()``: a batch begins, and the policy's parameters stay as they are until the
    next call; ``step(observation) -> (action, saved)``: the action and the tensors the
    log-probability is computed from; ``log_prob(actions, saved)``: the log-probabilities of a
    batch of steps, from the ``saved`` tensors stacked like the actions.
    """

    def start_batch(self) -> None: ...

    def step(self, observation: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]: ...

    def log_prob(self, action: torch.Tensor, saved: tuple[torch.Tensor, ...]) -> torch.Tensor: ...


def module_chain(module: torch.nn.Module) -> Callable[[torch.Tensor], Any]:
    """``module`` as a plain function: the ``forward`` of each leaf of nested ``nn.Sequential``.

    Calling ``forward`` skips ``nn.Module.__call__``, whose hook checks cost more than the maths
    of a small layer on one observation; a module with hooks (or with global hooks registered)
    is returned as it is, so the hooks still run. The parameters of ``nn.Linear`` leaves are
    bound when the chain is built: build it again after replacing a parameter object
    (``module.weight = nn.Parameter(...)``); in-place updates (optimizers, ``load_state_dict``)
    need nothing.
    """
    leaves: list[Callable[[Any], Any]] = []

    def flatten(m: torch.nn.Module) -> bool:
        if m._forward_hooks or m._forward_pre_hooks:
            return False
        if type(m) is torch.nn.Sequential:
            return all(flatten(child) for child in m)
        # a Linear's forward looks its parameters up through nn.Module.__getattr__ at every
        # call; bound once (optimizers and load_state_dict update them in place)
        bound = m.forward
        if type(m) is torch.nn.Linear:
            bound = functools.partial(torch.nn.functional.linear, weight=m.weight, bias=m.bias)
        leaves.append(bound)
        return True

    global_hooks = (
        torch.nn.modules.module._global_forward_hooks
        or torch.nn.modules.module._global_forward_pre_hooks
    )
    if global_hooks or not flatten(module):
        return module

    def chain(x: torch.Tensor) -> Any:
        for forward in leaves:
            x = forward(x)
        return x

    return chain


class _PerStepLogProb:
    """A sampler whose ``step`` saves the log-probability itself."""

    def start_batch(self) -> None:
        """Nothing is kept from one batch to the next."""

    def log_prob(self, action: torch.Tensor, saved: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return saved[0]


class _TensorDictSampler(_PerStepLogProb):
    """Any actor, called through TensorDicts under ``RANDOM`` exploration."""

    def __init__(self, actor: ProbabilisticTensorDictSequential) -> None:
        self.actor = actor

    def step(self, observation: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        with set_exploration_type(ExplorationType.RANDOM):
            td = self.actor(TensorDict({"observation": observation}, observation.shape[:1]))
        return td["action"], (td["action_log_prob"],)


class _DistributionSampler(_PerStepLogProb):
    """The actor's network called directly, then its distribution class."""

    def __init__(self, actor: ProbabilisticTensorDictSequential) -> None:
        network, distribution = actor.module[0], actor.module[-1]
        self.network = module_chain(network.module)
        self.out_keys = list(network.out_keys)
        self.argument_of = dict(zip(distribution.in_keys, distribution.dist_keys, strict=True))
        self.distribution_class = distribution.distribution_class
        self.kwargs = distribution.distribution_kwargs

    def parameters_of(self, observation: torch.Tensor) -> dict[str, torch.Tensor]:
        outputs = self.network(observation)
        outputs = outputs if isinstance(outputs, tuple) else (outputs,)
        return {self.argument_of[k]: v for k, v in zip(self.out_keys, outputs, strict=True)}

    def step(self, observation: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        dist = self.distribution_class(**self.parameters_of(observation), **self.kwargs)
        action = dist.rsample() if dist.has_rsample else dist.sample()
        return action, (dist.log_prob(action),)


class _GaussianSampler(_DistributionSampler):
    """A plain ``IndependentNormal``: its ``rsample`` op for op, ``log_prob`` once per batch.

    The same numbers as the distribution object, without building one at every step (most of a
    step's cost for a small policy); the log-probabilities of a whole batch are one computation.
    A state-independent scale (``AddStateIndependentNormalScale`` ending the network) depends
    only on the parameters and the shape of ``loc``, so it is computed once per batch.
    """

    def __init__(self, actor: ProbabilisticTensorDictSequential) -> None:
        super().__init__(actor)
        self.scale_module: AddStateIndependentNormalScale | None = None
        self._scale: torch.Tensor | None = None
        module = actor.module[0].module
        last = module[-1] if type(module) is torch.nn.Sequential else None
        if (
            type(last) is AddStateIndependentNormalScale
            and not (last._forward_hooks or last._forward_pre_hooks)
            and self.out_keys == ["loc", "scale"]
            and self.argument_of == {"loc": "loc", "scale": "scale"}
        ):
            self.loc_network = module_chain(module[:-1])
            self.scale_module = last

    def start_batch(self) -> None:
        self._scale = None

    def step(self, observation: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        if self.scale_module is None:
            parameters = self.parameters_of(observation)
            loc, scale = torch.broadcast_tensors(parameters["loc"], parameters["scale"])
        else:
            loc = self.loc_network(observation)
            if self._scale is None:
                self._scale = self.scale_module(loc)[1]
            scale = self._scale
        return loc + torch.empty_like(loc).normal_() * scale, (loc, scale)

    def log_prob(self, action: torch.Tensor, saved: tuple[torch.Tensor, ...]) -> torch.Tensor:
        loc, scale = saved
        log_prob = -((action - loc) ** 2) / (2 * scale**2) - scale.log() - _LOG_SQRT_2PI
        return log_prob.sum(-1)


def policy_sampler(actor: ProbabilisticTensorDictSequential) -> PolicySampler:
    """A :class:`PolicySampler` that samples like ``actor`` under ``RANDOM`` exploration.

    For an actor made of one TensorDict module over ``"observation"`` and its distribution, the
    network is called directly (and a plain ``IndependentNormal`` is sampled without building
    distribution objects); any other actor is called through TensorDicts.
    """
    network, distribution = actor.module[0], actor.module[-1]
    direct = (
        len(actor.module) == 2
        and type(network) is TensorDictModule
        and list(network.in_keys) == ["observation"]
    )
    if not direct:
        return _TensorDictSampler(actor)
    kwargs = distribution.distribution_kwargs
    plain_gaussian = (
        distribution.distribution_class is IndependentNormal
        and not kwargs.get("tanh_loc", False)
        and kwargs.get("event_dim", 1) == 1
    )
    return _GaussianSampler(actor) if plain_gaussian else _DistributionSampler(actor)


class SimulatorCollector:
    """Collect ``frames_per_batch`` frames at a time from ``env`` with ``actor``.

    Args:
        env: the batched simulator environment (its state, restored from a checkpoint, is
            continued: the first reset after :meth:`~SimulatorVectorEnv.set_state` is a no-op).
        actor: a probabilistic TorchRL actor reading ``"observation"``.

    Keyword Args:
        frames_per_batch: frames per yielded batch, a multiple of ``env.batch_size[0]``.
        total_frames: stop after this many frames.
        device: where the policy runs and the batch is stored.

    Examples:
        >>> from torchrl_sd.training.agents import make_agent
        >>> from torchrl_sd.training.envs import make_env
        >>> env = make_env("mujoco", "Hopper-v5", seed=0, num_envs=2)
        >>> actor, _ = make_agent(env)
        >>> batch = next(iter(SimulatorCollector(env, actor, frames_per_batch=8, total_frames=8)))
        >>> batch.batch_size, batch["next", "reward"].shape
        (torch.Size([2, 4]), torch.Size([2, 4, 1]))
    """

    def __init__(
        self,
        env: SimulatorVectorEnv,
        actor: ProbabilisticTensorDictSequential,
        *,
        frames_per_batch: int,
        total_frames: int,
        device: torch.device | str = "cpu",
    ) -> None:
        num_envs = env.batch_size[0]
        if frames_per_batch % num_envs:
            raise ValueError(
                f"frames_per_batch={frames_per_batch} is not a multiple of num_envs={num_envs}."
            )
        self.env = env
        self.sampler = policy_sampler(actor)
        self.frames_per_batch = frames_per_batch
        self.total_frames = total_frames
        self.device = torch.device(device)

    def __iter__(self) -> Iterator[TensorDict]:
        self.env.reset_simulators()
        observation = self.env.observation()
        collected = 0
        while collected < self.total_frames:
            batch, observation = self._rollout(observation)
            collected += batch.numel()
            yield batch

    @torch.no_grad()
    def _rollout(self, observation: torch.Tensor) -> tuple[TensorDict, torch.Tensor]:
        env, device = self.env, self.device
        steps = self.frames_per_batch // env.batch_size[0]
        self.sampler.start_batch()
        observations, next_observations, actions, saved = [], [], [], []
        # per-step NumPy outputs of the simulators, turned into tensors once per batch
        arrays: dict[str, list[np.ndarray]] = {
            key: []
            for key in (
                "reward",
                "done",
                "terminated",
                "truncated",
                "episode_return",
                "episode_length",
            )
        }
        for _ in range(steps):
            action, saved_for_log_prob = self.sampler.step(observation.to(device))
            reward, done, terminated, truncated = env.step_simulators(env.actions_to_numpy(action))
            next_observation = env.observation()
            episode_return, episode_length = env.episode_statistics()
            observations.append(observation)
            actions.append(action)
            saved.append(saved_for_log_prob)
            next_observations.append(next_observation)
            arrays["reward"].append(reward)
            arrays["done"].append(done)
            arrays["terminated"].append(terminated)
            arrays["truncated"].append(truncated)
            arrays["episode_return"].append(episode_return.astype(np.float32))
            arrays["episode_length"].append(episode_length.copy())
            if done.any():
                env.reset_simulators(done)
                reset = torch.from_numpy(done).view(-1, *(1,) * (next_observation.ndim - 1))
                observation = torch.where(reset, env.observation(), next_observation)
            else:
                observation = next_observation
        stacked = {
            key: torch.from_numpy(np.stack(values, 1)).to(device) for key, values in arrays.items()
        }
        stacked["observation"] = torch.stack(observations, 1).to(device)
        stacked["next_observation"] = torch.stack(next_observations, 1).to(device)
        stacked["action"] = torch.stack(actions, 1)
        stacked["action_log_prob"] = self.sampler.log_prob(
            stacked["action"], tuple(torch.stack(column, 1) for column in zip(*saved, strict=True))
        )
        n = env.batch_size[0]

        def flag(key: str) -> torch.Tensor:
            return stacked[key].view(n, steps, 1)

        batch = TensorDict(
            {
                "observation": stacked["observation"],
                "action": stacked["action"],
                "action_log_prob": stacked["action_log_prob"],
                "done": torch.zeros_like(flag("done")),
                "terminated": torch.zeros_like(flag("terminated")),
                "truncated": torch.zeros_like(flag("truncated")),
                "next": {
                    "observation": stacked["next_observation"],
                    "reward": flag("reward"),
                    "done": flag("done"),
                    "terminated": flag("terminated"),
                    "truncated": flag("truncated"),
                    "episode_return": flag("episode_return"),
                    "episode_length": flag("episode_length"),
                },
            },
            batch_size=[n, steps],
            device=device,
        )
        return batch, observation

    def shutdown(self) -> None:
        """Nothing to release; present for parity with TorchRL's collectors."""
