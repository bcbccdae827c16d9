"""The recipe's advantage estimator against the GAE recursion written out by hand."""

from __future__ import annotations

from types import SimpleNamespace

import torch
from tensordict import TensorDict
from torchrl.modules import ValueOperator

from torchrl_sd.training.builders import make_advantage

GAMMA, LMBDA = 0.99, 0.95


def hand_gae(value, next_value, reward, terminated, done):
    """A_t = d_t + gamma lambda (1 - done_t) A_{t+1}.

    d_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t): a truncation bootstraps, a
    termination does not.
    """
    advantage = torch.zeros_like(reward)
    following = torch.zeros_like(reward[:, 0])
    for t in reversed(range(reward.shape[1])):
        delta = reward[:, t] + GAMMA * (~terminated[:, t]) * next_value[:, t] - value[:, t]
        following = delta + GAMMA * LMBDA * (~done[:, t]) * following
        advantage[:, t] = following
    return advantage


def test_advantages_follow_the_gae_recursion_with_truncations():
    torch.manual_seed(0)
    critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"])
    n, steps = 2, 300
    terminated = torch.zeros(n, steps, 1, dtype=torch.bool)
    truncated = torch.zeros(n, steps, 1, dtype=torch.bool)
    terminated[0, 40], truncated[0, 150], truncated[1, 7], terminated[1, 200] = (True,) * 4
    done = terminated | truncated
    batch = TensorDict(
        {
            "observation": torch.randn(n, steps, 3),
            "next": {
                "observation": torch.randn(n, steps, 3),
                "reward": torch.randn(n, steps, 1),
                "done": done,
                "terminated": terminated,
                "truncated": truncated,
            },
        },
        batch_size=[n, steps],
    )
    with torch.no_grad():
        value = critic(batch.select("observation"))["state_value"]
        next_value = critic(batch["next"].select("observation"))["state_value"]
        make_advantage(SimpleNamespace(gamma=GAMMA, lmbda=LMBDA), critic)(batch)
    expected = hand_gae(value, next_value, batch["next", "reward"], terminated, done)
    torch.testing.assert_close(batch["advantage"], expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(batch["value_target"], expected + value, rtol=1e-5, atol=1e-5)
