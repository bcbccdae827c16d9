"""TorchRL's PPO training loop with SD-PPO swapped in for ClipPPOLoss.

The loop has the structure of TorchRL's ``sota-implementations/ppo/ppo_mujoco.py`` and of the
TorchRL PPO tutorial: a ``GymEnv`` with observation normalisation, a ``Collector``, a
``ReplayBuffer`` over a ``LazyTensorStorage`` sampled without replacement, ``GAE`` recomputed
at every epoch, and a clipped PPO loss. The only line that changes for sample dropout is the
construction of the loss (marked ``<-- the swap``), and one line logs its diagnostics
(``<-- the logging line``).

Run it with the defaults for a smoke test (2048 frames, a few seconds on a CPU)::

    python docs/examples/torchrl_ppo_swap.py
    python docs/examples/torchrl_ppo_swap.py --loss ppo          # TorchRL's ClipPPOLoss
    python docs/examples/torchrl_ppo_swap.py --env Pendulum-v1   # no MuJoCo needed
    python docs/examples/torchrl_ppo_swap.py --mask-in-buffer    # the mask from the buffer

and with ``--total-frames 1000000`` for a real run.
"""

from __future__ import annotations

import argparse

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import (
    ClipTransform,
    DoubleToFloat,
    GymEnv,
    RewardSum,
    StepCounter,
    TransformedEnv,
    VecNormV2,
)
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_sd import SampleDropoutTransform, SDClipPPOLoss


def make_env(env_name: str) -> TransformedEnv:
    env = TransformedEnv(GymEnv(env_name))
    if env.observation_spec["observation"].dtype == torch.float64:  # MuJoCo observations
        env.append_transform(DoubleToFloat(in_keys=["observation"]))
    env.append_transform(VecNormV2(in_keys=["observation"], decay=0.99999, eps=1e-2))
    env.append_transform(ClipTransform(in_keys=["observation"], low=-10, high=10))
    env.append_transform(RewardSum())
    env.append_transform(StepCounter())
    return env


def make_models(env: TransformedEnv) -> tuple[ProbabilisticActor, ValueOperator]:
    n_obs = env.observation_spec["observation"].shape[-1]
    action_spec = env.action_spec_unbatched
    n_act = action_spec.shape[-1]

    # 2x64 tanh MLPs and a state-independent log-std, as in the paper and ppo_mujoco.py
    policy_net = nn.Sequential(
        MLP(in_features=n_obs, out_features=n_act, num_cells=[64, 64], activation_class=nn.Tanh),
        AddStateIndependentNormalScale(n_act, scale_lb=1e-8),
    )
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=True,  # stores "action_log_prob", the loss's old log-probability
    )
    critic = ValueOperator(
        MLP(in_features=n_obs, out_features=1, num_cells=[64, 64], activation_class=nn.Tanh),
        in_keys=["observation"],
    )
    return actor, critic


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--loss", choices=["sd-ppo", "ppo"], default="sd-ppo")
    parser.add_argument("--delta", type=float, default=1.0, help="SD-PPO dropout threshold")
    parser.add_argument("--total-frames", type=int, default=2048)
    parser.add_argument("--frames-per-batch", type=int, default=1024)
    parser.add_argument("--mini-batch-size", type=int, default=256)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--mask-in-buffer",
        action="store_true",
        help="compute the SD-PPO mask in the replay buffer's transform, not in the loss",
    )
    args = parser.parse_args(argv)
    if args.mask_in_buffer and args.loss != "sd-ppo":
        parser.error(f"--mask-in-buffer needs --loss sd-ppo, got --loss {args.loss}")

    torch.manual_seed(args.seed)
    env = make_env(args.env)
    env.set_seed(args.seed)
    actor, critic = make_models(env)

    collector = Collector(
        create_env_fn=env,
        policy=actor,
        frames_per_batch=args.frames_per_batch,
        total_frames=args.total_frames,
        auto_register_policy_transforms=False,  # a feed-forward policy needs no env transform
    )
    advantage_module = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)

    common = dict(
        actor_network=actor,
        critic_network=critic,
        clip_epsilon=0.2,
        loss_critic_type="l2",
        entropy_coeff=0.0,
        critic_coeff=0.5,
        normalize_advantage=True,
    )
    if args.loss == "ppo":
        loss_module = ClipPPOLoss(**common)
    else:
        loss_module = SDClipPPOLoss(**common, delta=args.delta)  # <-- the swap

    buffer = ReplayBuffer(
        storage=LazyTensorStorage(args.frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=args.mini_batch_size,
        # optional: the mask written as each minibatch is sampled; the loss uses it as it is
        transform=SampleDropoutTransform(loss_module) if args.mask_in_buffer else None,
    )

    optim = torch.optim.Adam(loss_module.parameters(), lr=3e-4, eps=1e-5)
    num_iterations = max(args.total_frames // args.frames_per_batch, 1)
    num_steps = num_iterations * args.epochs * (args.frames_per_batch // args.mini_batch_size)
    scheduler = torch.optim.lr_scheduler.LinearLR(
        optim, start_factor=1.0, end_factor=0.0, total_iters=num_steps
    )

    # TorchRL's loop logs the loss terms; one line adds every diagnostic of the loss
    logged_keys = ["loss_objective", "loss_critic", "loss_entropy"]
    logged_keys += getattr(loss_module, "diagnostic_keys", ())  # <-- the logging line

    frames = 0
    for iteration, data in enumerate(collector):
        frames += data.numel()
        episode_returns = data["next", "episode_reward"][data["next", "done"]]
        metrics = []
        for _ in range(args.epochs):
            with torch.no_grad():
                data = advantage_module(data)
            buffer.extend(data.reshape(-1))
            for batch in buffer:
                loss = loss_module(batch)
                total = loss["loss_objective"] + loss["loss_critic"] + loss["loss_entropy"]
                total.backward()
                nn.utils.clip_grad_norm_(loss_module.parameters(), max_norm=0.5)
                optim.step()
                optim.zero_grad()
                scheduler.step()
                metrics.append(loss.select(*logged_keys).detach())
        steps = torch.stack(metrics)
        metrics = steps.float().mean()  # a mean of minibatch means; the extremes below are not
        line = f"iter {iteration:3d} frames {frames:7d}"
        if episode_returns.numel():
            line += f" return {episode_returns.mean().item():9.2f}"
        line += f" loss_objective {metrics['loss_objective'].item():+.4f}"
        if "kept_fraction" in metrics.keys():
            line += (
                f" kept {metrics['kept_fraction'].item():.3f}"
                f" kept ratio [{steps['kept_ratio_min'].min().item():.3f},"
                f" {steps['kept_ratio_max'].max().item():.3f}]"
                f" kept surrogate_var {metrics['kept_surrogate_variance'].item():.4f}"
            )
        print(line, flush=True)
        collector.update_policy_weights_()
    collector.shutdown()


if __name__ == "__main__":
    main()
