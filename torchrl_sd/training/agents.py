"""The paper's networks (see docs/theory.md), as TorchRL actor and critic modules."""

from __future__ import annotations

import math

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import (
    IndependentNormal,
    OneHotCategorical,
    ProbabilisticActor,
    ValueOperator,
)


def _orthogonal(layer: nn.Module, gain: float) -> nn.Module:
    """Orthogonal weights and zero biases, as in OpenAI baselines."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(
    in_features: int, out_features: int, *, hidden: int = 64, output_gain: float = 1.0
) -> nn.Sequential:
    """Two hidden tanh layers of ``hidden`` units, orthogonally initialised."""
    return nn.Sequential(
        _orthogonal(nn.Linear(in_features, hidden), math.sqrt(2)),
        nn.Tanh(),
        _orthogonal(nn.Linear(hidden, hidden), math.sqrt(2)),
        nn.Tanh(),
        _orthogonal(nn.Linear(hidden, out_features), output_gain),
    )


class NatureCNN(nn.Module):
    """The Nature-DQN convolutional torso on stacked 84x84 uint8 frames, 512 features out."""

    def __init__(self, frames: int = 4) -> None:
        super().__init__()
        gain = math.sqrt(2)
        self.net = nn.Sequential(
            _orthogonal(nn.Conv2d(frames, 32, 8, stride=4), gain),
            nn.ReLU(),
            _orthogonal(nn.Conv2d(32, 64, 4, stride=2), gain),
            nn.ReLU(),
            _orthogonal(nn.Conv2d(64, 64, 3, stride=1), gain),
            nn.ReLU(),
            nn.Flatten(),
            _orthogonal(nn.Linear(64 * 7 * 7, 512), gain),
            nn.ReLU(),
        )

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """Features of ``pixels`` (``[..., frames, 84, 84]``, uint8)."""
        batch = pixels.shape[:-3]
        features = self.net(pixels.reshape(-1, *pixels.shape[-3:]).float() / 255.0)
        return features.reshape(*batch, -1)


def make_agent(
    env: EnvBase, *, hidden: int = 64, share_torso: bool = True
) -> tuple[ProbabilisticActor, TensorDictModule]:
    """The actor and critic for ``env``.

    Continuous actions: separate 2x``hidden`` tanh MLPs, a Gaussian policy with a
    state-independent log-std (initialised at 0), action bounds left to the simulator as in
    the authors' release. One-hot (Atari) actions: a Nature CNN shared by a categorical policy
    head and the value head, or with ``share_torso=False`` a second Nature CNN for the value
    (TRPO: the critic's gradient steps must not move the policy after its trust-region step;
    OpenAI baselines' TRPO fits a separate network for the value too).

    Args:
        env: the environment whose observation and action specs size the networks.
        hidden: the width of the MLPs' hidden layers.
        share_torso: whether the value head sits on the policy's CNN (pixel observations).
    """
    observation_shape = env.observation_spec["observation"].shape[len(env.batch_size) :]
    action_spec = env.action_spec
    n_actions = action_spec.shape[-1]
    if env.observation_spec["observation"].dtype == torch.uint8:
        torso = TensorDictModule(NatureCNN(observation_shape[0]), ["observation"], ["features"])
        policy_head = TensorDictModule(
            _orthogonal(nn.Linear(512, n_actions), 0.01), ["features"], ["logits"]
        )
        actor = ProbabilisticActor(
            TensorDictSequential(torso, policy_head),
            in_keys=["logits"],
            distribution_class=OneHotCategorical,
            spec=action_spec,
            return_log_prob=True,
        )
        value_head = _orthogonal(nn.Linear(512, 1), 1.0)
        if share_torso:
            critic = TensorDictSequential(
                torso, TensorDictModule(value_head, ["features"], ["state_value"])
            )
        else:
            critic = ValueOperator(
                nn.Sequential(NatureCNN(observation_shape[0]), value_head),
                in_keys=["observation"],
            )
        return actor, critic
    (n_observations,) = observation_shape
    policy_net = nn.Sequential(
        mlp(n_observations, n_actions, hidden=hidden, output_gain=0.01),
        AddStateIndependentNormalScale(n_actions, scale_mapping="exp", scale_lb=1e-8),
    )
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        spec=action_spec,
        return_log_prob=True,
    )
    critic = ValueOperator(mlp(n_observations, 1, hidden=hidden), in_keys=["observation"])
    return actor, critic
