"""The recipe's own update code (``recipes/train.py``), run in this process on small batches.

ESPO's loop of epochs and its stop, the after-step ratio statistics, and TRPO's critic steps
leaving the actor's trust-region step alone. Expected values are computed here by hand.
"""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import make_actor, make_batch, make_critic
from recipe_train import compose_config, load_recipe, train_in_process
from tensordict import TensorDict
from torch import distributions as d

from torchrl_sd import EarlyStopOnRatioDeviation, SDESPOLoss
from torchrl_sd.training.builders import make_advantage, make_loss
from torchrl_sd.training.run_files import read_metrics

recipe = load_recipe()

MINIBATCHES_PER_EPOCH = 4
SHIFT = 0.05  # each scripted step moves the Gaussian's mean by this much


class ShiftStep:
    """A stand-in for the minibatch step: it moves the policy's mean by ``SHIFT`` each call."""

    def __init__(self, actor):
        self.bias = actor.module[0].module[0].bias
        self.calls = 0

    def __call__(self, minibatch):
        with torch.no_grad():
            self.bias[:2] += SHIFT  # the loc outputs of NormalParamExtractor
        self.calls += 1
        return TensorDict({"loss_objective": torch.tensor(float(self.calls))})


def hand_ratio(actor, batch):
    with torch.no_grad():
        dist = actor.get_dist(batch.clone())
    return (dist.log_prob(batch["action"]) - batch["action_log_prob"]).exp()


def hand_deviations(actor, batch, steps):
    """``mean |r - 1|`` on ``batch`` after each of ``steps`` scripted steps, by hand."""
    actor = copy.deepcopy(actor)
    step = ShiftStep(actor)
    deviations = []
    for _ in range(steps):
        step(batch)
        deviations.append(float((hand_ratio(actor, batch) - 1).abs().mean()))
    return deviations


def espo_setup():
    actor = make_actor("normal")
    batch = make_batch(actor, log_prob_noise=0.05)
    loss = SDESPOLoss(actor, make_critic(), delta=0.25, functional=False)
    return actor, batch, loss


def test_espo_loop_stops_where_the_deviation_after_the_step_first_reaches_delta_es():
    actor, batch, loss = espo_setup()
    deviations = hand_deviations(actor, batch, 3 * MINIBATCHES_PER_EPOCH)
    assert all(b > a for a, b in zip(deviations, deviations[1:], strict=False))
    stop_at = MINIBATCHES_PER_EPOCH + 2  # the second step of the second epoch
    delta_es = (deviations[stop_at - 2] + deviations[stop_at - 1]) / 2
    step = ShiftStep(actor)
    stopper = EarlyStopOnRatioDeviation(delta_es, loss_module=loss)
    samples = []

    def sample():
        samples.append(batch.clone())
        return samples[-1]

    outputs, after = recipe.run_epochs(
        loss,
        step,
        sample,
        epochs=3,
        minibatches_per_epoch=MINIBATCHES_PER_EPOCH,
        stopper=stopper,
    )
    # no later minibatch and no later epoch: exactly stop_at steps and samples
    assert step.calls == len(outputs) == len(samples) == stop_at
    assert stopper.steps == stopper.stop_step == stop_at
    assert stopper.last_deviation == pytest.approx(deviations[stop_at - 1], rel=1e-5)
    assert after == []


def test_espo_loop_without_a_stopper_runs_every_epoch():
    actor, batch, loss = espo_setup()
    step = ShiftStep(actor)
    outputs, after = recipe.run_epochs(
        loss, step, batch.clone, epochs=3, minibatches_per_epoch=MINIBATCHES_PER_EPOCH
    )
    assert step.calls == len(outputs) == 3 * MINIBATCHES_PER_EPOCH
    assert after == []


def test_after_step_statistics_are_over_the_step_s_mask_after_the_step():
    actor, batch, loss = espo_setup()
    delta = 0.05
    loss = SDESPOLoss(actor, make_critic(), delta=delta, functional=False)
    before = hand_ratio(actor, batch)
    kept = (before - 1).abs() <= delta  # the step's mask, from the ratios before it
    assert 0 < int(kept.sum()) < len(kept)
    step = ShiftStep(actor)

    outputs, after = recipe.run_epochs(
        loss, step, batch.clone, epochs=1, minibatches_per_epoch=1, after_step=True
    )

    ratio = hand_ratio(actor, batch)  # after the step
    assert not torch.allclose(ratio, before)
    (statistics,) = after
    assert set(statistics.keys()) == set(recipe.AFTER_STEP_KEYS)
    torch.testing.assert_close(statistics["ratio_max"], ratio[kept].max())
    torch.testing.assert_close(statistics["ratio_min"], ratio[kept].min())
    torch.testing.assert_close(statistics["ratio_deviation"], (ratio - 1).abs().mean())


def test_after_step_needs_a_boolean_in_the_config():
    from torchrl_sd.training.validation import ConfigError, validate_config

    with pytest.raises(ConfigError, match=r"diagnostics\.after_step.*'yes'"):
        validate_config(compose_config("diagnostics.after_step=yes", "env=hopper"))


def test_trpo_critic_steps_leave_the_trust_region_step_alone():
    """Atari: after update_actor and the critic's Adam steps, the policy is the updated one."""
    from torchrl_sd.training.envs import make_env

    cfg = compose_config(
        "algo=trpo",
        "env=atari",
        "compile=false",
        "algo.minibatch_size=16",
        "algo.critic_steps=20",  # the preset's 80 would move a shared torso further still
        "num_envs=1",
    )
    env = make_env(cfg.env.family, cfg.env.name, seed=0, num_envs=1, gamma=cfg.algo.gamma)
    torch.manual_seed(0)
    actor, critic = recipe.make_networks(cfg.algo, env)
    loss = make_loss(cfg.algo, actor, critic)
    _, minibatch_step = recipe.make_optimizer(cfg, loss, critic)
    with torch.no_grad():
        batch = env.rollout(32, actor, break_when_any_done=False)
        make_advantage(cfg.algo, critic)(batch)
    flat = batch.reshape(-1)
    with torch.no_grad():
        old_dist = actor.get_dist(flat.clone())

    info = loss.update_actor(flat)
    assert bool(info["step_accepted"])
    generator = torch.Generator().manual_seed(0)
    for _ in range(cfg.algo.critic_steps):
        minibatch_step(flat[torch.randint(len(flat), (16,), generator=generator)])

    with torch.no_grad():
        kl = d.kl_divergence(old_dist, actor.get_dist(flat.clone())).mean()
    torch.testing.assert_close(kl, info["kl"], rtol=1e-4, atol=1e-7)
    assert kl <= 1.5 * cfg.algo.max_kl


@pytest.mark.parametrize("algo", ["sd_espo_mb", "sd_trpo"])
def test_after_step_columns_in_a_run(tmp_path, algo):
    cfg = compose_config(
        f"algo={algo}",
        "env=hopper",
        "algo.frames_per_batch=128",
        "algo.minibatch_size=32",
        "algo.epochs=2",
        *(["algo.critic_steps=2"] if algo == "sd_trpo" else []),
        "total_frames=128",
        "eval.interval_frames=0",
        "progress=false",
        "compile=false",
        "diagnostics.after_step=true",
    )
    train_in_process(cfg, tmp_path)
    (row,) = read_metrics(tmp_path)
    for key in recipe.AFTER_STEP_KEYS:
        assert row[f"{key}_after"] is not None, key
    assert row["ratio_min_after"] <= row["ratio_max_after"]
    if algo == "sd_trpo":  # the update's own diagnostics are already those after its step
        for key in recipe.AFTER_STEP_KEYS:
            assert row[f"{key}_after"] == row[key]
    else:  # a step moves the ratios away from 1
        assert row["ratio_deviation_after"] > row["ratio_deviation"]
