"""A plain single-file PPO (CleanRL's ``ppo_continuous_action.py`` style), optionally with SD-PPO.

NumPy arrays, plain tensors and one ``nn.Module``: no TensorDict, no TorchRL. It is the baseline of
``benchmarks/bench_end_to_end.py`` and implements the same algorithm as ``recipes/train.py`` with
``algo=sd_ppo`` (``--delta 1.0``) or ``algo=ppo`` (no ``--delta``):

* ``gymnasium.vector.SyncVectorEnv`` of ``--num-envs`` environments, each wrapped as in CleanRL
  (RecordEpisodeStatistics, ClipAction, NormalizeObservation, clip 10, NormalizeReward(gamma),
  clip 10). The wrappers are the single-environment ones, applied inside each environment:
  Gymnasium's vector ``NormalizeObservation`` only accepts next-step autoreset, which inserts one
  action-less transition per episode; same-step autoreset keeps every frame a real transition
  (as the recipe's :class:`~torchrl_sd.training.envs.SimulatorVectorEnv`) and gives the final observation
  of an episode for bootstrapping a truncation.
* the networks of ``torchrl_sd.training.agents.make_agent``: separate 2x64 tanh MLPs, orthogonal init
  (sqrt 2, policy head 0.01, value head 1.0), a state-independent log-std initialised at 0;
* GAE (gamma 0.99, lambda 0.95) after the rollout, with the critic on the whole batch and
  truncated episodes bootstrapped from their final observation (TorchRL's ``GAE``);
* 10 epochs of minibatches drawn without replacement, Adam (lr 3e-4, eps 1e-5, linear decay),
  clip 0.2, value loss ``0.5 * mean((V - R)^2)`` without value clipping, no entropy bonus, max grad
  norm 0.5, advantages standardised per minibatch (unbiased std);
* ``--delta``: SD-PPO's sample dropout. Per minibatch, under ``no_grad``, the mask
  ``|r - 1| < delta``; when it keeps nothing every sample is kept. The policy objective, the value
  loss and the advantage mean/std are taken over the kept samples.

    python benchmarks/single_file_ppo.py --num-envs 1 --num-steps 2048 --minibatch-size 64 \\
        --total-frames 20480 --delta 1.0 --seed 0 --threads 1

prints one JSON object: frames, wall, collection and update seconds, gradient steps, the mean
return of the last episodes. With ``--run-dir DIR`` it also writes a run directory that
``recipes/report.py`` reads beside the recipe's runs (``config.yaml``, ``metrics.csv`` with one
row per iteration, written as it goes, and ``summary.json`` at the end), so that its final return
has the recipe's definition: the mean over the last 10 iterations of the mean return of the
episodes that ended in each.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from torch import nn
from torch.distributions import Normal


def print_table(rows: list[list[str]], header: list[str]) -> None:
    """A plain-text table, columns padded to their widest cell."""
    widths = [max(len(str(cell)) for cell in column) for column in zip(header, *rows, strict=True)]
    line = "  ".join(f"{{:<{width}}}" for width in widths)
    print(line.format(*header))
    print("  ".join("-" * width for width in widths))
    for row in rows:
        print(line.format(*row))


def code_commit() -> dict[str, Any] | None:
    """The commit of the checkout holding this file and whether it has changes; None outside git."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(Path(__file__).parent), *args],
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout.strip()

    try:
        return {
            "commit": git("rev-parse", "HEAD"),
            "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
        }
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info() -> dict[str, Any]:
    """CPU model, cores usable by this process, library versions."""
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count() or 0
    try:
        load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        load = "unknown"
    return {
        "cpu": model,
        "logical_cpus": os.cpu_count(),
        "usable_cpus": usable,
        "load_average": load,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
    }


# -- environments ------------------------------------------------------------------------------


def make_env(env_id: str, gamma: float, *, clip_action: bool = True) -> Callable[[], gym.Env]:
    """A thunk building one environment with CleanRL's wrappers."""

    def thunk() -> gym.Env:
        env = gym.make(env_id, disable_env_checker=True)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        if clip_action:
            env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env)
        env = gym.wrappers.TransformObservation(
            env, lambda obs: np.clip(obs, -10, 10), env.observation_space
        )
        env = gym.wrappers.NormalizeReward(env, gamma=gamma)
        env = gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -10, 10))
        return env

    return thunk


def make_vector_env(
    env_id: str, num_envs: int, gamma: float, *, clip_action: bool = True
) -> gym.vector.SyncVectorEnv:
    """``num_envs`` wrapped environments, reset within the step that ends an episode."""
    return gym.vector.SyncVectorEnv(
        [make_env(env_id, gamma, clip_action=clip_action) for _ in range(num_envs)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )


# -- networks ----------------------------------------------------------------------------------


def layer_init(layer: nn.Linear, gain: float = math.sqrt(2)) -> nn.Linear:
    """Orthogonal weights, zero bias."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(inputs: int, outputs: int, output_gain: float, hidden: int = 64) -> nn.Sequential:
    """Two hidden tanh layers."""
    return nn.Sequential(
        layer_init(nn.Linear(inputs, hidden)),
        nn.Tanh(),
        layer_init(nn.Linear(hidden, hidden)),
        nn.Tanh(),
        layer_init(nn.Linear(hidden, outputs), output_gain),
    )


class Agent(nn.Module):
    """Separate actor and critic MLPs; Gaussian policy with a state-independent log-std."""

    def __init__(self, n_observations: int, n_actions: int) -> None:
        super().__init__()
        self.critic = mlp(n_observations, 1, output_gain=1.0)
        self.actor_mean = mlp(n_observations, n_actions, output_gain=0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(n_actions))

    def distribution(self, observation: torch.Tensor) -> Normal:
        """The policy at ``observation`` (argument validation off, as TorchRL sets globally)."""
        mean = self.actor_mean(observation)
        return Normal(mean, self.actor_logstd.exp().expand_as(mean), validate_args=False)

    def value(self, observation: torch.Tensor) -> torch.Tensor:
        """``V(s)``, shape ``[...]``."""
        return self.critic(observation).squeeze(-1)

    def sample(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """An action and its log-probability."""
        dist = self.distribution(observation)
        action = dist.sample()
        return action, dist.log_prob(action).sum(-1)


# -- rollout -----------------------------------------------------------------------------------


@dataclass
class Rollout:
    """``num_steps x num_envs`` transitions; ``next_obs`` is the final observation at a done."""

    obs: np.ndarray
    actions: np.ndarray
    logprobs: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    dones: np.ndarray
    next_obs: np.ndarray

    @classmethod
    def empty(cls, num_steps: int, num_envs: int, n_obs: int, n_act: int) -> Rollout:
        """Preallocated float32 / bool arrays."""
        shape = (num_steps, num_envs)
        return cls(
            obs=np.zeros((*shape, n_obs), np.float32),
            actions=np.zeros((*shape, n_act), np.float32),
            logprobs=np.zeros(shape, np.float32),
            rewards=np.zeros(shape, np.float32),
            terminations=np.zeros(shape, bool),
            dones=np.zeros(shape, bool),
            next_obs=np.zeros((*shape, n_obs), np.float32),
        )


@torch.no_grad()
def collect(
    envs: gym.vector.SyncVectorEnv,
    agent: Agent,
    rollout: Rollout,
    obs: np.ndarray,
    episode_returns: list[float],
) -> np.ndarray:
    """Fill ``rollout`` from ``obs``, appending the returns of the episodes that end; return the
    observation to continue from."""
    for step in range(rollout.obs.shape[0]):
        rollout.obs[step] = obs
        action, logprob = agent.sample(torch.from_numpy(obs))
        action_np = action.numpy()
        obs, reward, terminated, truncated, infos = envs.step(action_np)
        obs = np.asarray(obs, dtype=np.float32)
        rollout.actions[step] = action_np
        rollout.logprobs[step] = logprob.numpy()
        rollout.rewards[step] = reward
        rollout.terminations[step] = terminated
        done = np.logical_or(terminated, truncated)
        rollout.dones[step] = done
        rollout.next_obs[step] = obs
        if done.any():
            for i in np.flatnonzero(done):
                rollout.next_obs[step, i] = infos["final_obs"][i]
                episode_returns.append(float(infos["final_info"]["episode"]["r"][i]))
    return obs


@torch.no_grad()
def compute_gae(
    agent: Agent, rollout: Rollout, gamma: float, lmbda: float
) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and value targets; bootstraps through truncations, not terminations."""
    num_steps, num_envs = rollout.rewards.shape
    flat_obs = np.concatenate([rollout.obs, rollout.next_obs]).reshape(-1, rollout.obs.shape[-1])
    values = agent.value(torch.from_numpy(flat_obs)).numpy().reshape(2, num_steps, num_envs)
    value, next_value = values[0], values[1]
    not_terminated = 1.0 - rollout.terminations
    not_done = 1.0 - rollout.dones
    deltas = rollout.rewards + gamma * next_value * not_terminated - value
    advantages = np.zeros_like(deltas)
    running = np.zeros(num_envs, np.float32)
    for t in reversed(range(num_steps)):
        running = deltas[t] + gamma * lmbda * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + value


# -- update ------------------------------------------------------------------------------------


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean over the kept entries (every entry when ``mask`` is None)."""
    if mask is None:
        return x.mean()
    return torch.where(mask, x, 0).sum() / mask.sum().clamp_min(1)


def ppo_loss(
    agent: Agent,
    obs: torch.Tensor,
    actions: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    *,
    clip: float,
    critic_coef: float,
    entropy_coef: float,
    delta: float | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The minibatch loss to minimise and the kept fraction (1 without dropout)."""
    dist = agent.distribution(obs)
    logratio = dist.log_prob(actions).sum(-1) - old_logprobs
    kept = None
    if delta is not None:
        with torch.no_grad():
            kept = (logratio.exp() - 1).abs() < delta
            kept = torch.where(kept.any(), kept, torch.ones_like(kept))  # keep all if none kept
        logratio = torch.where(kept, logratio, 0)  # dropped samples leave the graph
    weight = torch.ones_like(advantages) if kept is None else kept.to(advantages.dtype)
    count = weight.sum()
    mean = (weight * advantages).sum() / count
    std = ((weight * (advantages - mean) ** 2).sum() / (count - 1).clamp_min(1)).sqrt()
    advantages = (advantages - mean) / std.clamp_min(torch.finfo(torch.float32).resolution)
    if kept is not None:
        advantages = torch.where(kept, advantages, 0)
    ratio = logratio.exp()
    gain = torch.minimum(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages)
    policy_loss = -masked_mean(gain, kept)
    value_loss = critic_coef * masked_mean((agent.value(obs) - returns) ** 2, kept)
    loss = policy_loss + value_loss
    if entropy_coef:
        loss = loss - entropy_coef * dist.entropy().sum(-1).mean()
    kept_fraction = torch.ones(()) if kept is None else kept.float().mean()
    return loss, kept_fraction


def update(
    agent: Agent,
    optimizer: torch.optim.Optimizer,
    rollout: Rollout,
    advantages: np.ndarray,
    returns: np.ndarray,
    args: argparse.Namespace,
    generator: torch.Generator,
) -> tuple[int, float]:
    """``args.epochs`` epochs of minibatches; returns the gradient steps and mean kept fraction."""
    b_obs = torch.from_numpy(rollout.obs.reshape(-1, rollout.obs.shape[-1]))
    b_actions = torch.from_numpy(rollout.actions.reshape(-1, rollout.actions.shape[-1]))
    b_logprobs = torch.from_numpy(rollout.logprobs.reshape(-1))
    b_advantages = torch.from_numpy(advantages.reshape(-1))
    b_returns = torch.from_numpy(returns.reshape(-1))
    batch_size = b_obs.shape[0]
    steps, kept = 0, []
    for _ in range(args.epochs):
        order = torch.randperm(batch_size, generator=generator)
        for start in range(0, batch_size - args.minibatch_size + 1, args.minibatch_size):
            index = order[start : start + args.minibatch_size]
            loss, kept_fraction = ppo_loss(
                agent,
                b_obs[index],
                b_actions[index],
                b_logprobs[index],
                b_advantages[index],
                b_returns[index],
                clip=args.clip,
                critic_coef=args.critic_coef,
                entropy_coef=args.entropy_coef,
                delta=args.delta,
            )
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
            kept.append(kept_fraction)
            steps += 1
    return steps, torch.stack(kept).mean().item()


# -- training ----------------------------------------------------------------------------------


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Run PPO for ``args.total_frames`` frames; return the timings and the final return."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    envs = make_vector_env(
        args.env_id, args.num_envs, args.gamma, clip_action=not args.no_clip_action
    )
    n_obs = envs.single_observation_space.shape[0]
    n_act = envs.single_action_space.shape[0]
    agent = Agent(n_obs, n_act)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)
    generator = torch.Generator().manual_seed(args.seed)
    frames_per_batch = args.num_envs * args.num_steps
    iterations = args.total_frames // frames_per_batch
    rollout = Rollout.empty(args.num_steps, args.num_envs, n_obs, n_act)
    episode_returns: deque[float] = deque(maxlen=10)
    run_files = RunDirectory(args) if args.run_dir is not None else None
    collect_seconds = gae_seconds = update_seconds = 0.0
    gradient_steps, kept_fractions = 0, []
    second_iteration_end = 0.0

    started = time.perf_counter()
    obs, _ = envs.reset(seed=args.seed)
    obs = np.asarray(obs, dtype=np.float32)
    for iteration in range(iterations):
        if args.lr_decay:
            optimizer.param_groups[0]["lr"] = args.lr * (1 - iteration / iterations)
        t0 = time.perf_counter()
        ended: list[float] = []
        obs = collect(envs, agent, rollout, obs, ended)
        episode_returns.extend(ended)
        t1 = time.perf_counter()
        advantages, returns = compute_gae(agent, rollout, args.gamma, args.lmbda)
        t2 = time.perf_counter()
        steps, kept_fraction = update(
            agent, optimizer, rollout, advantages, returns, args, generator
        )
        t3 = time.perf_counter()
        collect_seconds += t1 - t0
        gae_seconds += t2 - t1
        update_seconds += t3 - t1
        gradient_steps += steps
        kept_fractions.append(kept_fraction)
        if iteration == 1:
            second_iteration_end = time.perf_counter()
        if run_files is not None:
            run_files.log(
                iteration=iteration,
                frames=(iteration + 1) * frames_per_batch,
                wall_time=time.perf_counter() - started,
                train_return=float(np.mean(ended)) if ended else None,
                train_episodes=len(ended),
                kept_fraction=kept_fraction,
                lr=optimizer.param_groups[0]["lr"],
            )
    wall = time.perf_counter() - started
    envs.close()
    frames = iterations * frames_per_batch
    if run_files is not None:
        run_files.finish(frames, wall)
    return {
        "implementation": "single-file",
        "frames": frames,
        "wall_seconds": wall,
        "fps": frames / wall,
        # after the second iteration, as bench_end_to_end.py measures the recipe
        "warm_fps": (frames - 2 * frames_per_batch) / (started + wall - second_iteration_end)
        if iterations > 2
        else None,
        "collect_seconds": collect_seconds,
        "update_seconds": update_seconds,
        "gae_seconds": gae_seconds,
        "gradient_steps": gradient_steps,
        "iterations": iterations,
        "kept_fraction": float(np.mean(kept_fractions)) if kept_fractions else None,
        "final_return": float(np.mean(episode_returns)) if episode_returns else None,
        "episodes_in_final_return": len(episode_returns),
    }


class RunDirectory:
    """The run directory of ``--run-dir``, in the recipe's layout (``recipes/report.py`` reads it)."""

    columns = ("iteration", "frames", "wall_time", "train_return", "train_episodes")
    columns += ("kept_fraction", "lr")
    final_window = 10  # iterations, as torchrl_sd.training.run_files.final_return

    def __init__(self, args: argparse.Namespace) -> None:
        self.path = Path(args.run_dir)
        self.path.mkdir(parents=True, exist_ok=True)
        self.args = args
        self.name = "single_file_ppo" if args.delta is None else "single_file_sd_ppo"
        config = {
            "algo": {"name": self.name, "baseline": self.name, "family": "ppo"},
            "env": {"name": args.env_id, "family": "mujoco"},
            "seed": args.seed,
            "total_frames": args.total_frames,
            "single_file_ppo": vars(args),
        }
        (self.path / "config.yaml").write_text(json.dumps(config, indent=2) + "\n")  # YAML 1.2
        self.returns: list[float] = []
        with open(self.path / "metrics.csv", "w") as handle:
            handle.write(",".join(self.columns) + "\n")

    def log(self, **row: Any) -> None:
        """Append one iteration's row (flushed, so a killed run keeps its rows)."""
        if row["train_return"] is not None:
            self.returns.append(row["train_return"])
        cells = ("" if row[c] is None else str(row[c]) for c in self.columns)
        with open(self.path / "metrics.csv", "a") as handle:
            handle.write(",".join(cells) + "\n")

    def finish(self, frames: int, wall: float) -> None:
        """Write ``summary.json``: the run completed."""
        last = self.returns[-self.final_window :]
        summary = {
            "status": "completed",
            "algo": self.name,
            "env": self.args.env_id,
            "seed": self.args.seed,
            "frames": frames,
            "wall_time": wall,
            "final_return": float(np.mean(last)) if last else None,
            "code": code_commit(),  # the report's records name their commit from it
            "machine": machine_info(),
            "error": None,
        }
        (self.path / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line; defaults are the paper's PPO settings on HalfCheetah-v5."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--env-id", default="HalfCheetah-v5")
    parser.add_argument("--num-envs", type=int, default=1)
    parser.add_argument("--num-steps", type=int, default=2048, help="steps per env per batch")
    parser.add_argument("--minibatch-size", type=int, default=512)
    parser.add_argument("--total-frames", type=int, default=20480)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--no-lr-decay", dest="lr_decay", action="store_false")
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--lmbda", type=float, default=0.95)
    parser.add_argument("--clip", type=float, default=0.2)
    parser.add_argument("--critic-coef", type=float, default=0.5)
    parser.add_argument("--entropy-coef", type=float, default=0.0)
    parser.add_argument("--max-grad-norm", type=float, default=0.5)
    parser.add_argument(
        "--delta", type=float, default=None, help="SD-PPO's dropout threshold (none: plain PPO)"
    )
    parser.add_argument(
        "--no-clip-action",
        action="store_true",
        help="pass the sampled actions unclipped, as the recipe does (CleanRL clips them)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--run-dir", help="also write a run directory that recipes/report.py reads (see above)"
    )
    parser.add_argument("--machine", action="store_true", help="add the machine to the JSON")
    args = parser.parse_args(argv)
    frames_per_batch = args.num_envs * args.num_steps
    if frames_per_batch % args.minibatch_size:
        parser.error(f"--minibatch-size must divide num_envs * num_steps = {frames_per_batch}")
    if args.total_frames < frames_per_batch:
        parser.error(f"--total-frames must be at least one batch ({frames_per_batch})")
    return args


def main(argv: list[str] | None = None) -> None:
    """Train and print the result as JSON."""
    args = parse_args(argv)
    result = train(args)
    if args.machine:
        result["machine"] = machine_info()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
