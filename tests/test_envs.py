"""The batched simulator env, its normalisation, its exact state, and the lean collector."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from torchrl_sd.training.agents import make_agent
from torchrl_sd.training.collectors import SimulatorCollector
from torchrl_sd.training.envs import RunningMeanStd, make_env

TASKS = [("mujoco", "Hopper-v5"), ("dmc", "walker-walk"), ("atari", "ALE/Pong-v5")]


def test_running_mean_std_equals_the_statistics_of_the_whole_stream():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(k, 4)) for k in (1, 5, 1, 17, 3)]
    rms = RunningMeanStd((4,))
    for chunk in chunks:
        rms.update(chunk)
    stream = np.concatenate(chunks)
    # the prior count of 1e-4 at mean 0, var 1 shifts the result by ~1e-5 only
    np.testing.assert_allclose(rms.mean, stream.mean(0), rtol=1e-4)
    np.testing.assert_allclose(rms.var, stream.var(0), rtol=1e-4)
    x = stream[:2]
    expected = np.clip((x - rms.mean) / np.sqrt(rms.var + 1e-8), -10, 10)
    np.testing.assert_allclose(rms.standardize(x, 10.0), expected, rtol=1e-6)


def test_single_sample_update_is_the_batch_update_to_the_bit():
    rng = np.random.default_rng(1)
    fast, general = RunningMeanStd((3,)), RunningMeanStd((3,))
    for x in rng.normal(2.0, 5.0, size=(50, 1, 3)):
        fast.update(x)
        # the batch update of Chan et al. written out, with batch mean x and batch variance 0
        n = 1
        batch_mean = x.sum(0) / n
        batch_var = ((x - batch_mean) ** 2).sum(0) / n
        delta = batch_mean - general.mean
        total = general.count + n
        general.mean = general.mean + delta * n / total
        moment = general.var * general.count + batch_var * n
        general.var = (moment + delta**2 * general.count * n / total) / total
        general.count = total
    np.testing.assert_array_equal(fast.mean, general.mean)
    np.testing.assert_array_equal(fast.var, general.var)
    assert fast.count == general.count


def pooled_variance(samples: list[float], prior_count: float = 1e-4) -> float:
    """Variance of ``samples`` pooled with a prior of mean 0 and variance 1 (weight 1e-4)."""
    x = np.array(samples)
    total = prior_count + len(x)
    mean = x.sum() / total
    return (prior_count * (1 + mean**2) + ((x - mean) ** 2).sum()) / total


def test_reward_is_scaled_by_the_running_std_of_the_discounted_return():
    env = make_env("mujoco", "Hopper-v5", seed=0, gamma=0.9)
    env.reset_simulators()
    discounted, history = 0.0, []
    for _ in range(20):
        before = float(env.episode_statistics()[0][0])
        scaled, done, _, _ = env.step_simulators(np.zeros((1, 3)))
        raw = float(env.episode_statistics()[0][0]) - before
        discounted = discounted * 0.9 + raw
        history.append(discounted)
        expected = np.clip(raw / np.sqrt(pooled_variance(history) + 1e-8), -10, 10)
        assert scaled[0] == pytest.approx(expected, rel=1e-4)
        if done[0]:
            break
    assert len(history) >= 5


@pytest.mark.parametrize(("family", "name"), TASKS)
def test_specs_and_partial_reset(family, name):
    env = make_env(family, name, seed=0, num_envs=2)
    check_env_specs(env)
    env.reset()
    episode_length = env.episode_statistics()[1]
    env.step_simulators(env.actions_to_numpy(env.action_spec.rand()))
    assert episode_length.tolist() == [1, 1]
    env.reset_simulators(np.array([True, False]))
    assert env.episode_statistics()[1].tolist() == [0, 1]


@pytest.mark.parametrize(("family", "name"), TASKS)
def test_state_restores_exactly(family, name):
    env = make_env(family, name, seed=0, num_envs=2)
    env.reset_simulators()
    torch.manual_seed(0)
    actions = [env.action_spec.rand() for _ in range(60)]
    for action in actions[:20]:
        env.step_simulators(env.actions_to_numpy(action))
    state = env.get_state()
    twin = make_env(family, name, seed=123, num_envs=2)
    twin.set_state(state)
    twin.reset_simulators()  # a no-op right after set_state: the episodes go on
    for action in actions[20:]:
        a = env.actions_to_numpy(action)
        out, twin_out = env.step_simulators(a), twin.step_simulators(a)
        for x, y in zip(out, twin_out, strict=True):
            np.testing.assert_array_equal(x, y)
        torch.testing.assert_close(env.observation(), twin.observation(), rtol=0, atol=0)
        for done_env in (env, twin):
            done_env.reset_simulators(out[1])


def seeded_rollout(env, steps: int = 30) -> list[np.ndarray]:
    """Raw observations and returns of ``steps`` steps with actions from torch's seed 0.

    Raw: the normalisation statistics are the agent's, and set_seed leaves them alone.
    """
    env.reset()
    torch.manual_seed(0)
    trace = [env._running.raw_observation.copy()]
    for _ in range(steps):
        _, done, _, _ = env.step_simulators(env.actions_to_numpy(env.action_spec.rand()))
        trace += [env._running.raw_observation.copy(), env.episode_statistics()[0].copy()]
        env.reset_simulators(done)
    return trace


@pytest.mark.parametrize(("family", "name"), TASKS)
def test_set_seed_reseeds_the_simulators(family, name):
    """TorchRL's env.set_seed(s): the same rollout as an env made with seed s, whatever its seed."""
    made = make_env(family, name, seed=7, num_envs=2)
    reseeded = [make_env(family, name, seed=seed, num_envs=2) for seed in (0, 123)]
    for env in reseeded:
        seeded_rollout(env, 5)  # the seed also holds for an env that has run already
        env.set_seed(7)
    expected = seeded_rollout(made)
    for env in reseeded:
        for x, y in zip(expected, seeded_rollout(env), strict=True):
            np.testing.assert_array_equal(x, y)
    other = make_env(family, name, seed=8, num_envs=2)
    assert any(
        not np.array_equal(x, y) for x, y in zip(expected, seeded_rollout(other), strict=True)
    )


def test_an_unknown_wrapper_is_refused_by_name():
    """Its state would be missing from a checkpoint: resume would not be exact."""
    import gymnasium as gym

    simulator = make_env("mujoco", "Hopper-v5", seed=0).simulators[0]
    simulator.get_state()  # the known wrappers are fine
    simulator.env = gym.wrappers.RecordEpisodeStatistics(simulator.env)
    with pytest.raises(TypeError, match="RecordEpisodeStatistics"):
        simulator.get_state()

    class Renamed(gym.wrappers.TimeLimit):
        """A subclass may add state of its own."""

    simulator.env = Renamed(simulator.env.env, max_episode_steps=1000)
    with pytest.raises(TypeError, match="Renamed"):
        simulator.get_state()


@pytest.mark.parametrize(
    ("family", "name", "num_envs"),
    [("mujoco", "Hopper-v5", 1), ("mujoco", "Hopper-v5", 3), ("atari", "ALE/Pong-v5", 2)],
)
def test_simulator_collector_equals_torchrl_collector(family, name, num_envs):
    batches = []
    for make in (Collector, SimulatorCollector):
        env = make_env(family, name, seed=0, num_envs=num_envs)
        torch.manual_seed(0)
        actor, _ = make_agent(env)
        torch.manual_seed(1)
        frames = (10 if family == "atari" else 40) * num_envs
        collector = make(env, actor, frames_per_batch=frames, total_frames=3 * frames)
        batches.append(torch.cat(list(collector), dim=1))
    reference, fast = batches
    assert family == "atari" or reference["next", "done"].any(), "the comparison must cover resets"
    keys = [
        "observation",
        "action",
        "action_log_prob",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "done"),
        ("next", "terminated"),
        ("next", "truncated"),
        ("next", "episode_return"),
        ("next", "episode_length"),
    ]
    for key in keys:
        assert torch.equal(fast[key], reference[key]), key
    assert fast.batch_size == reference.batch_size


def test_evaluation_statistics_are_frozen():
    train_env = make_env("mujoco", "Hopper-v5", seed=0)
    train_env.reset_simulators()
    for _ in range(10):
        train_env.step_simulators(np.zeros((1, 3)))
    eval_env = make_env("mujoco", "Hopper-v5", seed=1)
    eval_env.freeze_statistics_from(train_env)
    mean = eval_env.observation_rms.mean.copy()
    eval_env.reset_simulators()
    for _ in range(5):
        eval_env.step_simulators(np.zeros((1, 3)))
    np.testing.assert_array_equal(eval_env.observation_rms.mean, mean)
    np.testing.assert_array_equal(mean, train_env.observation_rms.mean)


def test_frames_per_batch_must_divide_among_envs():
    env = make_env("mujoco", "Hopper-v5", seed=0, num_envs=3)
    actor, _ = make_agent(env)
    with pytest.raises(ValueError, match="frames_per_batch"):
        SimulatorCollector(env, actor, frames_per_batch=10, total_frames=10)


def test_module_chain_equals_the_module_and_respects_hooks():
    from torchrl_sd.training.collectors import module_chain

    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.Tanh()), torch.nn.Linear(8, 2)
    )
    x = torch.randn(3, 5)
    chain = module_chain(net)
    assert chain is not net
    torch.testing.assert_close(chain(x), net(x), rtol=0, atol=0)
    with torch.no_grad():
        net[1].weight.mul_(2.0)  # in place, as an optimizer step: the chain sees it
    torch.testing.assert_close(chain(x), net(x), rtol=0, atol=0)
    calls = []
    net[0][1].register_forward_hook(lambda *args: calls.append(1))
    assert module_chain(net) is net
    module_chain(net)(x)
    assert calls == [1]


def test_the_collector_follows_parameter_updates_between_batches():
    # the state-independent scale is computed once per batch: a batch after an optimizer step
    # must be sampled, and scored, with the updated scale
    env = make_env("mujoco", "Hopper-v5", seed=0)
    actor, _ = make_agent(env)
    batches = iter(SimulatorCollector(env, actor, frames_per_batch=16, total_frames=32))
    next(batches)
    with torch.no_grad():
        actor.module[0].module[-1].state_independent_scale.add_(1.0)  # in place, as Adam does
    second = next(batches)
    with torch.no_grad():
        expected = actor.get_dist(second.clone()).log_prob(second["action"])
    torch.testing.assert_close(second["action_log_prob"], expected)
