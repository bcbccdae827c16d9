"""SimulatorCollector as a TorchRL collector: its paths, its fallbacks, its state, the Trainer.

The fast path's equality with TorchRL's ``Collector`` is in tests/test_envs.py; here the other
paths are compared with ``Collector`` on every entry they write.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import (
    AddStateIndependentNormalScale,
    TensorDictModule,
    TensorDictSequential,
)
from torch import nn
from torchrl.collectors import BaseCollector, Collector
from torchrl.envs import GymEnv, SerialEnv
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from torchrl_sd import SDClipPPOLoss
from torchrl_sd.training.agents import make_agent
from torchrl_sd.training.collectors import SimulatorCollector
from torchrl_sd.training.envs import make_env


def hopper(num_envs: int = 2):
    return make_env("mujoco", "Hopper-v5", seed=0, num_envs=num_envs)


def two_module_actor(env, **kwargs) -> ProbabilisticActor:
    """A Gaussian actor whose network is two TensorDict modules: not the fast structure."""
    n_obs = env.observation_spec["observation"].shape[-1]
    n_act = env.action_spec.shape[-1]
    torso = TensorDictModule(
        nn.Sequential(nn.Linear(n_obs, 16), nn.Tanh()), ["observation"], ["hidden"]
    )
    head = TensorDictModule(
        nn.Sequential(nn.Linear(16, n_act), AddStateIndependentNormalScale(n_act)),
        ["hidden"],
        ["loc", "scale"],
    )
    return ProbabilisticActor(
        TensorDictSequential(torso, head),
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        spec=env.action_spec,
        return_log_prob=True,
        **kwargs,
    )


def safe_agent_actor(env) -> ProbabilisticActor:
    """The recipe's actor (the fast structure) with ``safe=True``, a forward hook."""
    actor, _ = make_agent(env)
    return ProbabilisticActor(
        actor.module[0],
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        spec=env.action_spec,
        return_log_prob=True,
        safe=True,
    )


def collect(make, make_env_and_policy, frames: int, batches: int = 3) -> tuple[list, object]:
    """The batches of ``make(env, policy)`` from fixed seeds, and the collector."""
    env, policy = make_env_and_policy()
    torch.manual_seed(1)
    collector = make(env, policy, frames_per_batch=frames, total_frames=batches * frames)
    return list(collector), collector


def assert_same_entries(batches, reference_batches, *, all_keys: bool) -> None:
    """Every entry of ``batches`` equals ``reference_batches``'s; the same keys if ``all_keys``."""
    assert len(batches) == len(reference_batches)
    for batch, reference in zip(batches, reference_batches, strict=True):
        keys = set(batch.keys(True, True))
        if all_keys:
            assert keys == set(reference.keys(True, True))
        else:
            # what only Collector writes: trajectory ids and root copies of episode statistics
            assert set(reference.keys(True, True)) - keys == {
                ("collector", "traj_ids"),
                "episode_return",
                "episode_length",
            }
        assert batch.batch_size == reference.batch_size
        for key in keys:
            assert torch.equal(batch[key], reference[key]), key


def seeded(make_env_fn, make_policy):
    def build():
        env = make_env_fn()
        torch.manual_seed(0)
        return env, make_policy(env)

    return build


@pytest.mark.parametrize(
    "make_policy",
    [
        two_module_actor,
        # safe=True projects the sampled actions on the bounds with a forward hook
        lambda env: two_module_actor(env, safe=True),
        lambda env: safe_agent_actor(env),
    ],
    ids=["two-module-network", "two-module-safe", "fast-structure-safe"],
)
def test_unrecognised_actor_on_the_simulator_env_gives_collectors_batches(make_policy):
    build = seeded(lambda: hopper(3), make_policy)
    batches, collector = collect(SimulatorCollector, build, frames=60)
    assert collector.path == "per_step"
    reference, _ = collect(Collector, build, frames=60)
    assert torch.cat(reference, 1)["next", "done"].any(), "the comparison must cover resets"
    assert_same_entries(batches, reference, all_keys=False)


def test_safe_actor_actions_are_projected_on_the_bounds():
    # the per-step path runs the actor's hooks: no sampled action leaves [-1, 1]
    build = seeded(hopper, lambda env: two_module_actor(env, safe=True))
    batches, _ = collect(SimulatorCollector, build, frames=200, batches=1)
    assert batches[0]["action"].abs().max() <= 1.0


def test_policy_reading_other_entries_runs_torchrl_collector():
    def policy_reading_episode_length(env):
        n_act = env.action_spec.shape[-1]
        net = TensorDictModule(
            lambda obs, length: (obs[..., :n_act] * 0 + length.float() / 100,),
            ["observation", "episode_length"],
            ["action"],
        )
        return net

    build = seeded(hopper, policy_reading_episode_length)
    batches, collector = collect(SimulatorCollector, build, frames=40)
    assert collector.path == "torchrl"
    reference, _ = collect(Collector, build, frames=40)
    assert_same_entries(batches, reference, all_keys=True)
    # the action is the episode length: 0 at the first step, then 1, 2, ... (by hand)
    first = batches[0]
    assert torch.equal(first["action"][0, :3, 0], torch.tensor([0.0, 0.01, 0.02]))


def pendulum_actor(env):
    return ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(nn.Linear(3, 1), AddStateIndependentNormalScale(1)),
            ["observation"],
            ["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -2.0, "high": 2.0},
        spec=env.action_spec,
        return_log_prob=True,
    )


def pendulum():
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    return env


def serial_pendulums():
    env = SerialEnv(2, lambda: GymEnv("Pendulum-v1"))
    env.set_seed(0)
    return env


@pytest.mark.parametrize("make_env_fn", [pendulum, serial_pendulums], ids=["GymEnv", "SerialEnv"])
def test_plain_torchrl_env_gives_collectors_batches(make_env_fn):
    build = seeded(make_env_fn, pendulum_actor)
    batches, collector = collect(SimulatorCollector, build, frames=200)
    assert collector.path == "torchrl"
    reference, _ = collect(Collector, build, frames=200)
    # Pendulum truncates at 200 steps: 600 frames, at most 2 envs, cross a reset
    assert torch.cat(reference, -1)["next", "truncated"].any()
    assert_same_entries(batches, reference, all_keys=True)
    assert collector.state_dict()["frames"] == 600


def test_state_dict_round_trip_continues_the_collection():
    env = hopper()
    torch.manual_seed(0)
    actor, _ = make_agent(env)
    collector = SimulatorCollector(env, actor, frames_per_batch=40, total_frames=160)
    batches = iter(collector)
    next(batches)
    state = collector.state_dict()
    assert state["frames"] == 40 and state["iter"] == 0
    rng = torch.get_rng_state()
    expected = list(batches)  # the three batches after the saved state

    twin_env = make_env("mujoco", "Hopper-v5", seed=123, num_envs=2)  # other simulators' seeds
    twin = SimulatorCollector(twin_env, actor, frames_per_batch=40, total_frames=160)
    twin.load_state_dict(state)
    torch.set_rng_state(rng)
    resumed = list(twin)
    assert torch.cat(expected, 1)["next", "done"].any(), "the resumed episodes must reach a reset"
    assert len(resumed) == 3  # 40 of the 160 frames were already collected
    for got, want in zip(resumed, expected, strict=True):
        for key in want.keys(True, True):
            assert torch.equal(got[key], want[key]), key
    assert twin.state_dict()["frames"] == 160


def test_load_state_dict_names_what_is_missing():
    env = hopper()
    actor, _ = make_agent(env)
    collector = SimulatorCollector(env, actor, frames_per_batch=8, total_frames=8)
    with pytest.raises(KeyError, match="env_state_dict"):
        collector.load_state_dict({"frames": 0, "iter": -1})


def test_update_policy_weights_copies_in_place():
    env = hopper()
    torch.manual_seed(0)
    actor, _ = make_agent(env)
    torch.manual_seed(1)
    other, _ = make_agent(env)
    collector = SimulatorCollector(env, actor, frames_per_batch=8, total_frames=24)
    batches = iter(collector)
    next(batches)
    weight = actor.module[0].module[0][0].weight
    collector.update_policy_weights_(other)  # a module
    assert weight is actor.module[0].module[0][0].weight  # the same parameter, new values
    torch.testing.assert_close(weight, other.module[0].module[0][0].weight, rtol=0, atol=0)
    batch = next(batches)
    with torch.no_grad():
        expected = other.get_dist(batch.clone()).log_prob(batch["action"])
    torch.testing.assert_close(batch["action_log_prob"], expected)

    with torch.no_grad():
        for parameter in other.parameters():
            parameter.add_(1.0)
    collector.update_policy_weights_(weights=TensorDict.from_module(other))  # a TensorDict
    torch.testing.assert_close(weight, other.module[0].module[0][0].weight, rtol=0, atol=0)
    collector.update_policy_weights_({k: v * 0 for k, v in other.state_dict().items()})
    assert not weight.any()
    collector.update_policy_weights_()  # the policy is shared: nothing to copy
    with pytest.raises(TypeError, match="got list"):
        collector.update_policy_weights_([weight])


def test_shutdown_closes_the_env_unless_told_otherwise(monkeypatch):
    env = hopper()
    actor, _ = make_agent(env)
    closed = []
    monkeypatch.setattr(env, "close", lambda **kwargs: closed.append(kwargs))
    SimulatorCollector(env, actor, frames_per_batch=8, total_frames=8).shutdown(close_env=False)
    assert closed == []
    SimulatorCollector(env, actor, frames_per_batch=8, total_frames=8).shutdown()
    assert closed == [{"raise_if_closed": False}]


def test_torchrl_trainer_trains_with_it():
    from torchrl.objectives.value import GAE
    from torchrl.trainers import Trainer, UpdateWeights

    env = hopper()
    torch.manual_seed(0)
    actor, critic = make_agent(env)
    collector = SimulatorCollector(env, actor, frames_per_batch=32, total_frames=96)
    assert isinstance(collector, BaseCollector)
    assert len(collector) == 3
    loss = SDClipPPOLoss(actor, critic, delta=1.0)
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)
    before = actor.module[0].module[0][0].weight.detach().clone()
    trainer = Trainer(
        collector=collector,
        total_frames=96,
        frame_skip=1,
        optim_steps_per_batch=2,
        loss_module=loss,
        optimizer=torch.optim.Adam(loss.parameters(), lr=1e-3),
        progress_bar=False,
        seed=0,
        save_trainer_interval=0,
    )

    def with_advantage(batch):
        with torch.no_grad():
            return advantage(batch).reshape(-1)

    trainer.register_op("batch_process", with_advantage)
    UpdateWeights(collector, update_weights_interval=1).register(trainer)
    trainer.train()
    assert trainer.collected_frames == 96
    assert not torch.equal(before, actor.module[0].module[0][0].weight)
    state = trainer.state_dict()
    assert state["collector"]["frames"] == 96
    trainer.load_state_dict(state)
