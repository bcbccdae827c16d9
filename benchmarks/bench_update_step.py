"""Where one minibatch step's time goes: the recipe's step, phase by phase, vs the single-file's.

    python benchmarks/bench_update_step.py            # minibatches of 64 and 512, 600 steps each
    python benchmarks/bench_update_step.py --smoke    # a few seconds, for CI

The recipe side is the minibatch step of ``recipes/train.py`` (SD-PPO, delta 1.0, HalfCheetah-v5,
the recipe's networks, loss, replay buffer and Adam): ``sample`` (the replay buffer's
``sample()``) and ``step`` (:class:`torchrl_sd.optim.MinibatchStep`: loss forward, gradient,
clipping and Adam, one compiled graph by default). With ``compile=false`` the same step runs
eagerly, and its phases are timed one by one: ``loss`` (forward), ``backward``, ``clip``
(``clip_grad_norm_``) and ``adam`` (fused ``step()``). The single-file side is
``benchmarks/single_file_ppo.py``'s step on the same batch: index, loss, backward, clip, Adam.
Both train on one batch of 2,048 frames collected by the recipe's collector, with GAE computed.

The table gives the median microseconds of each phase over the timed steps (after a warm-up that
compiles; the variants take turns of 50 steps), and the ratio of the summed medians (above 1: the recipe's step is faster).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.objectives.value import GAE

from torchrl_sd.optim import MinibatchStep
from torchrl_sd.training.agents import make_agent
from torchrl_sd.training.builders import make_loss, minibatch_keys
from torchrl_sd.training.envs import make_env

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_end_to_end import SETTINGS, load_recipe, print_machine, recipe_config  # noqa: E402
from single_file_ppo import Agent, ppo_loss, print_table  # noqa: E402

COMPILED_PHASES = ("sample", "step")
EAGER_PHASES = ("sample", "loss", "backward", "clip", "adam")
SINGLE_FILE_PHASES = ("index", "loss", "backward", "clip", "adam")
ROUND = 50  # steps of one variant before the next takes its turn
Phases = dict[str, list[float]]


def timed_steps(phases: tuple[str, ...], step: Callable[[], list[float]], steps: int) -> Phases:
    """Run ``step`` (which returns ``len(phases) + 1`` time stamps) ``steps`` times."""
    seconds: Phases = {name: [] for name in phases}
    for _ in range(steps):
        stamps = step()
        for name, start, end in zip(phases, stamps[:-1], stamps[1:], strict=True):
            seconds[name].append(end - start)
    return seconds


def recipe_step(cfg: Any, batch: Any, loss: Any) -> Callable[[], list[float]]:
    """The recipe's compiled minibatch step on ``batch``: sample, then one fused step."""
    buffer = recipe_buffer(cfg, batch, loss)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.algo.lr, eps=cfg.algo.adam_eps)
    step = MinibatchStep(loss, optimizer, max_grad_norm=cfg.algo.max_grad_norm, compile=True)

    def timed() -> list[float]:
        t0 = time.perf_counter()
        minibatch = buffer.sample()
        t1 = time.perf_counter()
        step(minibatch)
        return [t0, t1, time.perf_counter()]

    return timed


def recipe_eager_step(cfg: Any, batch: Any, loss: Any) -> Callable[[], list[float]]:
    """The recipe's step with ``compile=false``, its phases timed one by one."""
    algo = cfg.algo
    buffer = recipe_buffer(cfg, batch, loss)
    parameters = list(loss.parameters())
    optimizer = torch.optim.Adam(parameters, lr=algo.lr, eps=algo.adam_eps, fused=True)
    step = MinibatchStep(loss, optimizer, max_grad_norm=algo.max_grad_norm)
    # read once: an OmegaConf lookup costs 20 us, one through an interpolation 400 us
    max_grad_norm = algo.max_grad_norm

    def timed() -> list[float]:
        t0 = time.perf_counter()
        minibatch = buffer.sample()
        t1 = time.perf_counter()
        total = step.total_loss(loss(minibatch))
        t2 = time.perf_counter()
        optimizer.zero_grad()
        total.backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(parameters, max_grad_norm)
        t4 = time.perf_counter()
        optimizer.step()
        return [t0, t1, t2, t3, t4, time.perf_counter()]

    return timed


def recipe_buffer(cfg: Any, batch: Any, loss: Any) -> ReplayBuffer:
    """The recipe's replay buffer, holding ``batch``'s minibatch entries."""
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(cfg.algo.frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=cfg.algo.minibatch_size,
    )
    buffer.extend(batch.select(*minibatch_keys(loss), strict=False))
    return buffer


def single_file_step(cfg: Any, batch: Any) -> Callable[[], list[float]]:
    """``single_file_ppo``'s minibatch step on the same batch (tensors, no TensorDict)."""
    algo = cfg.algo
    agent = Agent(batch["observation"].shape[-1], batch["action"].shape[-1])
    optimizer = torch.optim.Adam(agent.parameters(), lr=algo.lr, eps=algo.adam_eps)
    obs, actions = batch["observation"], batch["action"]
    logprobs, advantages = batch["action_log_prob"], batch["advantage"].squeeze(-1)
    returns = batch["value_target"].squeeze(-1)
    size = algo.minibatch_size
    orders: list[torch.Tensor] = []
    settings = dict(
        clip=algo.clip_epsilon,
        critic_coef=algo.critic_coeff,
        entropy_coef=algo.entropy_coeff,
        delta=algo.dropout.delta,
    )
    max_grad_norm = algo.max_grad_norm

    def step() -> list[float]:
        t0 = time.perf_counter()
        if not orders:
            orders.extend(torch.randperm(obs.shape[0]).split(size))
        index = orders.pop()
        minibatch = (obs[index], actions[index], logprobs[index], advantages[index])
        minibatch_returns = returns[index]
        t1 = time.perf_counter()
        loss, _ = ppo_loss(agent, *minibatch, minibatch_returns, **settings)
        t2 = time.perf_counter()
        optimizer.zero_grad()
        loss.backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(agent.parameters(), max_grad_norm)
        t4 = time.perf_counter()
        optimizer.step()
        t5 = time.perf_counter()
        return [t0, t1, t2, t3, t4, t5]

    return step


def collected_batch(cfg: Any, recipe_train: Any) -> tuple[Any, Any]:
    """One batch of ``frames_per_batch`` frames from the recipe's collector, with advantages."""
    env = make_env(cfg.env.family, cfg.env.name, seed=cfg.seed, num_envs=1, gamma=cfg.algo.gamma)
    actor, critic = make_agent(env)
    collector = recipe_train.make_collector(
        cfg, env, actor, cfg.algo.frames_per_batch, torch.device("cpu")
    )
    batch = next(iter(collector))
    collector.shutdown()
    with torch.no_grad():
        GAE(gamma=cfg.algo.gamma, lmbda=cfg.algo.lmbda, value_network=critic, average_gae=False)(
            batch
        )
    return batch.reshape(-1), make_loss(cfg.algo, actor, critic)


def main(argv: list[str] | None = None) -> None:
    """Time the phases at minibatch 64 and 512 and print them side by side."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--steps", type=int, default=600, help="timed steps per variant")
    parser.add_argument("--warmup", type=int, default=60, help="untimed steps first")
    parser.add_argument("--smoke", action="store_true", help="a tiny run that checks it works")
    args = parser.parse_args(argv)
    if args.smoke:
        args.steps, args.warmup = 5, 2
    torch.set_num_threads(1)
    print_machine()
    rows, ratios = [], []
    settings = [s for s in SETTINGS if s.num_envs == 1]
    recipe_train = load_recipe()
    for setting in settings:
        cfg = recipe_config(setting, setting.frames_per_batch)
        batch, loss = collected_batch(cfg, recipe_train)
        totals = {}
        variants = {
            "recipe": (COMPILED_PHASES, recipe_step(cfg, batch, copy.deepcopy(loss))),
            "recipe-eager": (EAGER_PHASES, recipe_eager_step(cfg, batch, loss)),
            "single-file": (SINGLE_FILE_PHASES, single_file_step(cfg, batch)),
        }
        seconds = {name: {phase: [] for phase in phases} for name, (phases, _) in variants.items()}
        for phases, step in variants.values():
            timed_steps(phases, step, args.warmup)
        for _ in range(max(1, args.steps // ROUND)):  # interleaved: drift and load hit all alike
            for name, (phases, step) in variants.items():
                for phase, values in timed_steps(phases, step, min(ROUND, args.steps)).items():
                    seconds[name][phase].extend(values)
        for name, (phases, _) in variants.items():
            medians = {phase: statistics.median(seconds[name][phase]) * 1e6 for phase in phases}
            totals[name] = sum(medians.values())
            cells = " ".join(f"{phase} {value:.0f}" for phase, value in medians.items())
            rows.append([setting.name, name, f"{totals[name]:.0f}", cells])
        for name in ("recipe", "recipe-eager"):
            ratios.append([setting.name, name, f"{totals['single-file'] / totals[name]:.2f}"])
    print(f"median microseconds per minibatch step, {args.steps} steps after {args.warmup}")
    print_table(rows, ["setting", "implementation", "step us", "phases (median us)"])
    print("step speed ratio (single-file step time / recipe step time; above 1: recipe faster)")
    print_table(ratios, ["setting", "implementation", "step speed ratio"])


if __name__ == "__main__":
    main()
