"""Collection frames per second: SimulatorCollector with the recipe's actor vs raw Gymnasium steps.

    python benchmarks/bench_collection.py               # N = 1, 4, 8, 16 environments
    python benchmarks/bench_collection.py --smoke       # a few seconds, for CI

For each N, in one process with one torch thread, interleaved over ``--repeats`` rounds (medians):

* ``collector``: :class:`~torchrl_sd.training.collectors.SimulatorCollector` over ``make_env`` (the recipe's
  environment: N in-process HalfCheetah-v5 simulators, observation normalisation, reward
  scaling) with the actor of ``make_agent``, batches of 2048 frames as in the recipe;
* ``single-file``: the rollout of ``benchmarks/single_file_ppo.py`` (CleanRL's wrappers on a
  same-step-autoreset ``SyncVectorEnv``, without ClipAction as in ``bench_end_to_end.py``; the
  same MLP policy as plain tensors);
* ``sync random``: ``gymnasium.vector.SyncVectorEnv`` of N bare HalfCheetah-v5, random actions
  (drawn beforehand);
* ``loop random``: the N bare environments stepped in a Python loop, random actions: the
  physics plus Gymnasium's per-environment cost, the floor of any in-process collector;
* ``1 env random``: one bare environment, random actions (the same for every N).

Ratios are collector frames/s over each other column's frames/s at the same N.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from single_file_ppo import Agent, Rollout, collect, machine_info, make_vector_env  # noqa: E402

ENV_ID = "HalfCheetah-v5"
Measure = Callable[[], float]


def random_actions(steps: int, num_envs: int, seed: int) -> np.ndarray:
    """Uniform actions in HalfCheetah's box ``[-1, 1]^6``, drawn before timing."""
    return np.random.default_rng(seed).uniform(-1, 1, (steps, num_envs, 6)).astype(np.float32)


def measure_collector(num_envs: int, frames: int, frames_per_batch: int) -> Measure:
    """Frames/s of SimulatorCollector with the recipe's actor, ``frames`` frames per call."""
    from torchrl_sd.training.agents import make_agent
    from torchrl_sd.training.collectors import SimulatorCollector
    from torchrl_sd.training.envs import make_env

    env = make_env("mujoco", ENV_ID, seed=0, num_envs=num_envs)
    actor, _ = make_agent(env)
    collector = SimulatorCollector(
        env, actor, frames_per_batch=frames_per_batch, total_frames=frames
    )

    def run() -> float:
        started = time.perf_counter()
        collected = sum(batch.numel() for batch in collector)
        return collected / (time.perf_counter() - started)

    return run


def measure_single_file(num_envs: int, frames: int, frames_per_batch: int) -> Measure:
    """Frames/s of the single-file PPO's rollout."""
    envs = make_vector_env(ENV_ID, num_envs, 0.99, clip_action=False)
    n_obs, n_act = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    agent = Agent(n_obs, n_act)
    rollout = Rollout.empty(frames_per_batch // num_envs, num_envs, n_obs, n_act)
    returns: deque[float] = deque(maxlen=10)

    def run() -> float:
        started = time.perf_counter()
        obs, _ = envs.reset(seed=0)
        obs = np.asarray(obs, dtype=np.float32)
        for _ in range(frames // frames_per_batch):
            obs = collect(envs, agent, rollout, obs, returns)
        return (frames // frames_per_batch) * frames_per_batch / (time.perf_counter() - started)

    return run


def measure_sync_random(num_envs: int, frames: int) -> Measure:
    """Frames/s of a bare ``SyncVectorEnv`` with random actions."""
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make(ENV_ID, disable_env_checker=True) for _ in range(num_envs)]
    )
    actions = random_actions(frames // num_envs, num_envs, seed=1)

    def run() -> float:
        envs.reset(seed=0)
        started = time.perf_counter()
        for action in actions:
            envs.step(action)
        return actions.shape[0] * num_envs / (time.perf_counter() - started)

    return run


def measure_loop_random(num_envs: int, frames: int) -> Measure:
    """Frames/s of ``num_envs`` bare environments stepped in a Python loop, random actions."""
    envs = [gym.make(ENV_ID, disable_env_checker=True) for _ in range(num_envs)]
    actions = random_actions(frames // num_envs, num_envs, seed=2)

    def run() -> float:
        for i, env in enumerate(envs):
            env.reset(seed=i)
        started = time.perf_counter()
        for step_actions in actions:
            for env, action in zip(envs, step_actions, strict=True):
                _, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    env.reset()
        return actions.shape[0] * num_envs / (time.perf_counter() - started)

    return run


def main(argv: list[str] | None = None) -> None:
    """Measure and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--envs", default="1,4,8,16", help="comma-separated N")
    parser.add_argument("--frames", type=int, default=4096, help="frames per measurement")
    parser.add_argument("--frames-per-batch", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--smoke", action="store_true", help="a tiny run that checks it works")
    args = parser.parse_args(argv)
    if args.smoke:
        args.envs, args.frames, args.frames_per_batch, args.repeats = "1,2", 128, 64, 1
    counts = [int(n) for n in args.envs.split(",")]
    for n in counts:
        if args.frames_per_batch % n or args.frames % args.frames_per_batch:
            parser.error(f"N={n} must divide --frames-per-batch, which must divide --frames")
    torch.set_num_threads(1)
    info = machine_info()
    print(
        f"machine: {info['cpu']}, {info['usable_cpus']} usable of {info['logical_cpus']} logical "
        f"CPUs, load average {info['load_average']}; torch {info['torch']}, "
        f"gymnasium {info['gymnasium']}"
    )
    print(
        f"{ENV_ID}, {args.frames} frames per measurement, batches of {args.frames_per_batch}, "
        f"1 torch thread, median of {args.repeats}"
    )

    kinds = ["collector", "single-file", "sync random", "loop random", "1 env random"]
    measures: dict[tuple[int, str], Measure] = {}
    single_env = measure_loop_random(1, args.frames)
    for n in counts:
        measures[(n, "collector")] = measure_collector(n, args.frames, args.frames_per_batch)
        measures[(n, "single-file")] = measure_single_file(n, args.frames, args.frames_per_batch)
        measures[(n, "sync random")] = measure_sync_random(n, args.frames)
        measures[(n, "loop random")] = measure_loop_random(n, args.frames)
        measures[(n, "1 env random")] = single_env
    samples: dict[tuple[int, str], list[float]] = {key: [] for key in measures}
    for repeat in range(args.repeats):
        for n in counts:
            shift = repeat % len(kinds)
            for kind in kinds[shift:] + kinds[:shift]:
                samples[(n, kind)].append(measures[(n, kind)]())
        print(f"  round {repeat + 1}/{args.repeats} done", file=sys.stderr, flush=True)

    fps = {key: statistics.median(values) for key, values in samples.items()}
    header = ["N", *[f"{kind} fps" for kind in kinds]]
    ratio_header = [f"collector / {kind}" for kind in kinds[1:]]
    rows = []
    for n in counts:
        rows.append(
            [str(n)]
            + [f"{fps[(n, kind)]:.0f}" for kind in kinds]
            + [f"{fps[(n, 'collector')] / fps[(n, kind)]:.2f}" for kind in kinds[1:]]
        )
    print()
    full_header = header + ratio_header
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(full_header)]
    line = "  ".join(f"{{:>{w}}}" for w in widths)
    print(line.format(*full_header))
    print("  ".join("-" * w for w in widths))
    for row in rows:
        print(line.format(*row))


if __name__ == "__main__":
    main()
