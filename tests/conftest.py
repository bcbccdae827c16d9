"""Small policies and batches shared by the tests."""

from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import distributions as d
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import (
    IndependentNormal,
    OneHotCategorical,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one torch thread per test worker: workers side by side on the cores, not oversubscribed
    torch.set_num_threads(1)

N_OBS = 3
N_ACT = 2
N_DISCRETE = 4

DISTRIBUTIONS = ("tanh_normal", "normal", "one_hot", "categorical")


def make_actor(distribution: str = "normal", seed: int = 0) -> ProbabilisticActor:
    """A one-layer policy of the given distribution family."""
    torch.manual_seed(seed)
    if distribution in ("tanh_normal", "normal"):
        net = torch.nn.Sequential(torch.nn.Linear(N_OBS, 2 * N_ACT), NormalParamExtractor())
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        dist_class = TanhNormal if distribution == "tanh_normal" else IndependentNormal
        in_keys = ["loc", "scale"]
    else:
        net = torch.nn.Linear(N_OBS, N_DISCRETE)
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["logits"])
        dist_class = OneHotCategorical if distribution == "one_hot" else d.Categorical
        in_keys = ["logits"]
    return ProbabilisticActor(
        module, in_keys=in_keys, distribution_class=dist_class, return_log_prob=True
    )


def make_critic(seed: int = 1) -> ValueOperator:
    torch.manual_seed(seed)
    return ValueOperator(torch.nn.Linear(N_OBS, 1), in_keys=["observation"])


def make_batch(
    actor: ProbabilisticActor, n: int = 64, seed: int = 2, log_prob_noise: float = 0.5
) -> TensorDict:
    """Actions sampled from ``actor``; stored log-probs perturbed so that ratios spread around 1."""
    generator = torch.Generator().manual_seed(seed)
    observation = torch.randn(n, N_OBS, generator=generator)
    torch.manual_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = actor(TensorDict({"observation": observation}, batch_size=[n]))
    noise = log_prob_noise * torch.randn(n, generator=generator)
    data["action_log_prob"] = data["action_log_prob"] + noise
    data["advantage"] = torch.randn(n, 1, generator=generator)
    data["value_target"] = torch.randn(n, 1, generator=generator)
    return data


@pytest.fixture(params=DISTRIBUTIONS)
def distribution(request: pytest.FixtureRequest) -> str:
    return request.param
