"""ESPO's early stop on the ratio deviation (the paper's eq. ``obj_espo``, Algorithm 1): scripted, plain loop, TorchRL Trainer."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import make_actor, make_batch, make_critic
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import GymEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives.value import GAE
from torchrl.trainers import BatchSubSampler, Trainer

from torchrl_sd import EarlyStopOnRatioDeviation, SDESPOLoss


def make_sampled_batch(actor, **kwargs):
    """``make_batch`` with actions drawn from the policy (its default is the deterministic mode)."""
    with set_exploration_type(ExplorationType.RANDOM):
        return make_batch(actor, **kwargs)


@torch.no_grad()
def hand_deviation(actor, minibatch) -> float:
    """``mean |r - 1|`` over every sample, with the current parameters, no mask."""
    log_prob = actor.get_dist(minibatch.clone()).log_prob(minibatch["action"])
    ratio = (log_prob - minibatch["action_log_prob"]).exp()
    return float((ratio - 1).abs().mean())


# -- the rule itself ----------------------------------------------------------------------


def test_scripted_sequence_stops_at_the_first_deviation_reaching_delta_es():
    hook = EarlyStopOnRatioDeviation(delta_es=0.25)
    assert (hook.steps, hook.stop_step, hook.stopped) == (0, None, False)
    answers = [hook.update(x) for x in (0.1, 0.2, 0.25, 0.4)]
    assert answers == [False, False, True, True]  # the test is D >= delta_es
    assert hook.stop_step == 3
    assert hook.steps == 4
    assert hook.stopped
    # a later, smaller deviation does not move the stop step or un-stop
    assert hook.update(0.0)
    assert (hook.stop_step, hook.steps) == (3, 5)


def test_reset_starts_a_new_iteration():
    hook = EarlyStopOnRatioDeviation(delta_es=0.25)
    for x in (0.3, 0.1):
        hook.update(x)
    assert hook.stop_step == 1
    hook.reset()
    assert (hook.steps, hook.stop_step, hook.stopped) == (0, None, False)
    assert [hook.update(x) for x in (0.24, torch.tensor(0.26))] == [False, True]
    assert (hook.steps, hook.stop_step) == (2, 2)


def test_sequence_below_threshold_never_stops():
    hook = EarlyStopOnRatioDeviation(delta_es=0.25)
    assert not any(hook.update(x) for x in (0.0, 0.1, 0.2499))
    assert (hook.steps, hook.stop_step) == (3, None)


def test_nan_deviation_raises():
    hook = EarlyStopOnRatioDeviation(delta_es=0.25)
    hook.update(0.1)
    with pytest.raises(ValueError, match="NaN"):
        hook.update(float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        hook.update(torch.tensor(math.nan))


@pytest.mark.parametrize("delta_es", [0.0, -0.25, None])
def test_bad_delta_es_raises(delta_es):
    with pytest.raises(ValueError, match="delta_es"):
        EarlyStopOnRatioDeviation(delta_es=delta_es)


def test_after_step_needs_a_loss_module():
    actor = make_actor("normal")
    with pytest.raises(ValueError, match="loss_module"):
        EarlyStopOnRatioDeviation(0.25).after_step(make_sampled_batch(actor))


# -- measuring D with a loss --------------------------------------------------------------


def test_after_step_measures_unmasked_ratio_deviation(distribution):
    actor = make_actor(distribution)
    minibatch = make_sampled_batch(actor, n=32, log_prob_noise=0.5)
    # a dropout mask in the data must not restrict the measurement
    minibatch["sample_dropout_mask"] = torch.arange(32) % 2 == 0
    loss = SDESPOLoss(actor, make_critic(), delta=0.25)
    expected = hand_deviation(actor, minibatch)
    masked_only = hand_deviation(actor, minibatch[minibatch["sample_dropout_mask"]])
    assert not math.isclose(expected, masked_only, rel_tol=1e-3)

    hook = EarlyStopOnRatioDeviation(delta_es=expected + 1e-3, loss_module=loss)
    assert not hook.after_step(minibatch)
    assert hook.last_deviation == pytest.approx(expected, rel=1e-5)
    hook = EarlyStopOnRatioDeviation(delta_es=expected - 1e-3, loss_module=loss)
    assert hook.after_step(minibatch)
    assert hook.stop_step == 1


def test_the_recipe_s_espo_loop_breaks_out_of_all_epochs():
    """``recipes/train.py``'s own loop, with real Adam steps: the stop ends every epoch."""
    from recipe_train import load_recipe

    from torchrl_sd.optim import MinibatchStep

    torch.manual_seed(0)
    actor = make_actor("normal")
    critic = make_critic()
    batch = make_sampled_batch(actor, n=64, log_prob_noise=0.0)  # fresh data: every ratio is 1
    loss = SDESPOLoss(actor, critic, delta=0.25)
    step = MinibatchStep(loss, torch.optim.Adam(loss.parameters(), lr=0.03))
    hook = EarlyStopOnRatioDeviation(delta_es=0.25, loss_module=loss)
    generator = torch.Generator().manual_seed(0)
    epochs, minibatch_size = 10, 16
    minibatches_per_epoch = batch.shape[0] // minibatch_size
    indices = iter(
        [
            index
            for _ in range(epochs)
            for index in torch.randperm(batch.shape[0], generator=generator).split(minibatch_size)
        ]
    )

    deviations = []

    def measured_step(minibatch):
        out = step(minibatch)
        deviations.append(hand_deviation(actor, minibatch))
        return out

    outputs, _ = load_recipe().run_epochs(
        loss,
        measured_step,
        lambda: batch[next(indices)],
        epochs=epochs,
        minibatches_per_epoch=minibatches_per_epoch,
        stopper=hook,
    )

    first = next(i for i, x in enumerate(deviations) if x >= 0.25) + 1
    assert 1 < first < epochs * minibatches_per_epoch  # fired, not at once, before the end
    assert hook.stop_step == first
    assert hook.steps == first == len(deviations) == len(outputs)
    assert hook.last_deviation == pytest.approx(deviations[-1], rel=1e-5)


# -- as a TorchRL Trainer hook ------------------------------------------------------------


def make_pendulum_trainer(delta_es: float, frames_per_batch: int = 16, n_batches: int = 3):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -2.0, "high": 2.0},
        return_log_prob=True,
    )
    critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"])
    total_frames = frames_per_batch * n_batches
    collector = Collector(
        lambda: GymEnv("Pendulum-v1"),
        actor,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        auto_register_policy_transforms=False,
    )
    collector.set_seed(0)  # the pendulum's start states too: the 0.2 case needs a mid-run stop
    loss = SDESPOLoss(actor, critic, delta=0.25)
    optimizer = torch.optim.Adam(loss.parameters(), lr=0.05)
    trainer = Trainer(
        collector=collector,
        total_frames=total_frames,
        frame_skip=1,
        optim_steps_per_batch=4,
        num_epochs=2,
        loss_module=loss,
        optimizer=optimizer,
        progress_bar=False,
        log_interval=10**9,
        auto_log_optim_steps=False,
    )
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)

    def compute_advantage(batch):
        with torch.no_grad():
            advantage(batch)
        return batch

    trainer.register_op("batch_process", compute_advantage)
    trainer.register_op("process_optim_batch", BatchSubSampler(batch_size=8))

    record = {"counts": [], "deviations": [], "hook_state": [], "batches": 0}
    last_sub_batch = {}

    def capture(sub_batch):
        last_sub_batch["td"] = sub_batch
        return sub_batch

    def new_batch():
        record["counts"].append(0)
        record["deviations"].append([])

    def count_step():
        record["counts"][-1] += 1
        record["deviations"][-1].append(hand_deviation(actor, last_sub_batch["td"]))

    def after_batch():
        record["hook_state"].append((hook.steps, hook.stop_step))

    hook = EarlyStopOnRatioDeviation(delta_es=delta_es)
    trainer.register_op("pre_optim_steps", new_batch)
    hook.register(trainer)
    trainer.register_op("process_optim_batch", capture)
    trainer.register_op("post_optim", count_step)
    trainer.register_op("post_steps", after_batch)
    return trainer, hook, loss, record


@pytest.mark.parametrize("delta_es", [1e-6, 0.2, 1e6])
def test_trainer_hook_stops_the_epochs_and_resets_per_batch(delta_es):
    trainer, hook, loss, record = make_pendulum_trainer(delta_es)
    assert hook.loss_module is loss  # taken from the trainer
    trainer.train()

    full = trainer.optim_steps_per_batch * trainer.num_epochs
    assert len(record["counts"]) == 3  # one optimisation per collected batch
    logged = trainer._log_dict["early_stop_ratio_deviation"]
    assert len(logged) == sum(record["counts"])
    flat = [x for batch in record["deviations"] for x in batch]
    # the hook measured D on the minibatch just trained on, after the step
    assert logged == pytest.approx(flat, rel=1e-5, abs=1e-9)

    for count, deviations, (steps, stop_step) in zip(
        record["counts"], record["deviations"], record["hook_state"], strict=True
    ):
        first = next((i + 1 for i, x in enumerate(deviations) if x >= delta_es), None)
        assert steps == count  # every optimizer step was measured, none after the stop
        assert stop_step == first
        if first is None:
            assert count == full
        else:
            assert count == first  # the remaining minibatches and epochs were skipped
    if delta_es == 1e-6:
        assert record["counts"] == [1, 1, 1]
        assert trainer._log_dict["early_stop_step"] == [1.0, 1.0, 1.0]
    if delta_es == 1e6:
        assert record["counts"] == [full] * 3
        assert "early_stop_step" not in trainer._log_dict
    if delta_es == 0.2:
        # the case the other two do not cover: a stop after more than one step
        assert any(1 < c < full for c in record["counts"]), record["counts"]
