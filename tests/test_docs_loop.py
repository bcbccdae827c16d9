"""The early-stop loop of docs/installation.md takes exactly the steps the hook allows.

The page's SD-ESPO block is run as written, with the quick start's names (a Pendulum actor and
critic) and a hook whose rule is fixed: it stops the first iteration after two steps, mid-epoch,
and never stops the second. The second must then take every step of its epochs: a loop that
left TorchRL's ``SamplerWithoutReplacement`` mid-epoch would give its first epoch only the
minibatches the first iteration did not use.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import GymEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives.value import GAE

import torchrl_sd
from torchrl_sd import EarlyStopOnRatioDeviation

PAGE = Path(__file__).resolve().parent.parent / "docs" / "installation.md"


def early_stop_block() -> str:
    blocks = re.findall(r"^```python\n(.*?)^```", PAGE.read_text(), re.S | re.M)
    (block,) = [block for block in blocks if "EarlyStopOnRatioDeviation" in block]
    return block


class StopFirstIterationAfterTwoSteps(EarlyStopOnRatioDeviation):
    """The documented hook with a fixed rule; records each iteration's (steps, stop_step)."""

    def __init__(self, *args, **kwargs) -> None:
        self.history: list[tuple[int, int | None]] = []
        self.iteration = -1
        super().__init__(*args, **kwargs)

    def reset(self) -> None:
        if self.iteration >= 1:
            self.history.append((self.steps, self.stop_step))
        self.iteration += 1
        super().reset()

    def update(self, deviation: float | torch.Tensor) -> bool:
        stop = self.iteration == 1 and self.steps + 1 >= 2
        return super().update(math.inf if stop else 0.0)


def quick_start_names() -> dict[str, object]:
    """What the page's block takes from the quick start: its imports, env, actor, critic, gae."""
    torch.manual_seed(0)
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    policy_net = torch.nn.Sequential(
        MLP(in_features=3, out_features=2, num_cells=[16]), NormalParamExtractor()
    )
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -2.0, "high": 2.0},
        return_log_prob=True,
    )
    critic = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[16]), ["observation"])
    return {
        "torch": torch,
        "Collector": Collector,
        "LazyTensorStorage": LazyTensorStorage,
        "ReplayBuffer": ReplayBuffer,
        "SamplerWithoutReplacement": SamplerWithoutReplacement,
        "env": env,
        "actor": actor,
        "critic": critic,
        "gae": GAE(gamma=0.99, lmbda=0.95, value_network=critic),
    }


def test_the_documented_early_stop_loop_takes_the_steps_the_hook_allows(monkeypatch, capsys):
    monkeypatch.setattr(torchrl_sd, "EarlyStopOnRatioDeviation", StopFirstIterationAfterTwoSteps)
    names = quick_start_names()
    exec(compile(early_stop_block(), str(PAGE), "exec"), names)
    stopper = names["stopper"]
    stopper.reset()  # records the last iteration
    minibatches = len(names["buffer"]) // names["buffer"].batch_size
    assert minibatches > 2, "the first iteration must stop mid-epoch"
    assert stopper.history == [(2, 2), (names["epochs"] * minibatches, None)]
    assert "'early_stop_steps': 2.0" in capsys.readouterr().out
