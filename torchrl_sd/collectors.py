"""A lean on-policy collector for :class:`~torchrl_sd.envs.SimulatorVectorEnv`.

TorchRL's :class:`~torchrl.collectors.Collector` builds, checks and copies TensorDicts at every
environment step; on a CPU with one small MLP policy that overhead, not the physics, sets the
frame rate. :class:`SimulatorCollector` runs the same rollout with plain tensors and builds one
TensorDict per batch, in the layout TorchRL's collector produces (``[num_envs, T]``, with a
``"next"`` sub-TensorDict), so the rest of a TorchRL pipeline (GAE, replay buffers, losses) is
unchanged. Given the same random state it yields the same batches as TorchRL's collector.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDict
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torchrl.modules import IndependentNormal

from torchrl_sd.envs.vector_env import SimulatorVectorEnv

PolicySampler = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


def policy_sampler(actor: ProbabilisticTensorDictSequential) -> PolicySampler:
    """``observation -> (action, log_prob)``, sampling like the actor under ``RANDOM`` exploration.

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

        def sample_through_tensordicts(
            observation: torch.Tensor,
        ) -> tuple[torch.Tensor, torch.Tensor]:
            from torchrl.envs.utils import ExplorationType, set_exploration_type

            with set_exploration_type(ExplorationType.RANDOM):
                td = actor(TensorDict({"observation": observation}, observation.shape[:1]))
            return td["action"], td["action_log_prob"]

        return sample_through_tensordicts

    module = network.module
    out_keys = list(network.out_keys)
    argument_of = dict(zip(distribution.in_keys, distribution.dist_keys, strict=True))
    distribution_class, kwargs = distribution.distribution_class, distribution.distribution_kwargs

    def parameters_of(observation: torch.Tensor) -> dict[str, torch.Tensor]:
        outputs = module(observation)
        outputs = outputs if isinstance(outputs, tuple) else (outputs,)
        return {argument_of[key]: value for key, value in zip(out_keys, outputs, strict=True)}

    def sample(observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dist = distribution_class(**parameters_of(observation), **kwargs)
        action = dist.rsample() if dist.has_rsample else dist.sample()
        return action, dist.log_prob(action)

    plain_gaussian = distribution_class is IndependentNormal and not kwargs.get("tanh_loc", False)
    if not plain_gaussian or kwargs.get("event_dim", 1) != 1:
        return sample

    def sample_gaussian(observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # IndependentNormal's rsample and log_prob, op for op (so the very same numbers) without
        # building distribution objects, which is most of a step's cost for a small policy
        parameters = parameters_of(observation)
        loc, scale = torch.broadcast_tensors(parameters["loc"], parameters["scale"])
        action = loc + torch.empty_like(loc).normal_() * scale
        log_prob = -((action - loc) ** 2) / (2 * scale**2) - scale.log() - _LOG_SQRT_2PI
        return action, log_prob.sum(-1)

    return sample_gaussian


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
        >>> from torchrl_sd.agents import make_agent
        >>> from torchrl_sd.envs import make_env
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
        self.sample = policy_sampler(actor)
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
        columns: dict[str, list[torch.Tensor]] = {
            key: []
            for key in (
                "observation",
                "action",
                "action_log_prob",
                "next_observation",
                "reward",
                "done",
                "terminated",
                "truncated",
                "episode_return",
                "episode_length",
            )
        }
        for _ in range(steps):
            action, log_prob = self.sample(observation.to(device))
            reward, done, terminated, truncated = env.step_simulators(env.actions_to_numpy(action))
            next_observation = env.observation()
            episode_return, episode_length = env.episode_statistics()
            columns["observation"].append(observation)
            columns["action"].append(action)
            columns["action_log_prob"].append(log_prob)
            columns["next_observation"].append(next_observation)
            columns["reward"].append(torch.from_numpy(reward))
            columns["done"].append(torch.from_numpy(done))
            columns["terminated"].append(torch.from_numpy(terminated))
            columns["truncated"].append(torch.from_numpy(truncated))
            columns["episode_return"].append(torch.from_numpy(episode_return.astype("float32")))
            columns["episode_length"].append(torch.from_numpy(episode_length.copy()))
            if done.any():
                env.reset_simulators(done)
                reset = torch.from_numpy(done).view(-1, *(1,) * (next_observation.ndim - 1))
                observation = torch.where(reset, env.observation(), next_observation)
            else:
                observation = next_observation
        stacked = {key: torch.stack(values, 1).to(device) for key, values in columns.items()}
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
