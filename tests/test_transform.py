"""SampleDropoutTransform: the dropout mask written by a transform, as the loss would compute it."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import make_actor, make_batch, make_critic
from torch import distributions as d
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sd import SampleDropoutTransform, SDClipPPOLoss, SDESPOLoss, SDTRPOLoss


def make_sampled_batch(actor, **kwargs):
    """``make_batch`` with actions drawn from the policy (its default is the deterministic mode)."""
    with set_exploration_type(ExplorationType.RANDOM):
        return make_batch(actor, **kwargs)


MASK_KEY = "sample_dropout_mask"


@torch.no_grad()
def hand_ratio(actor, batch):
    log_prob = actor.get_dist(batch.clone()).log_prob(batch["action"])
    return (log_prob - batch["action_log_prob"]).exp()


def hand_mask(ratio, delta, side="both"):
    if side == "both":
        return (ratio - 1).abs() < delta
    if side == "left":
        return 1 - ratio < delta
    return ratio - 1 < delta


def standardize(x, mask):
    return (x - x[mask].mean()) / x[mask].std()


@torch.no_grad()
def hand_objective(actor, batch, mask, *, clip_epsilon=None, normalize=False):
    """``-mean_m(r A)`` (ESPO) or ``-mean_m(min(r A, clip(r) A))`` (PPO) over ``mask``."""
    ratio = hand_ratio(actor, batch)
    advantage = batch["advantage"].squeeze(-1)
    if normalize:
        advantage = standardize(advantage, mask)
    gain = ratio * advantage
    if clip_epsilon is not None:
        clipped = ratio.clamp(1 - clip_epsilon, 1 + clip_epsilon) * advantage
        gain = torch.minimum(gain, clipped)
    return -gain[mask].mean()


LOSSES = {
    "ppo": lambda actor, critic, **kw: SDClipPPOLoss(actor, critic, delta=0.3, **kw),
    "espo": lambda actor, critic, **kw: SDESPOLoss(actor, critic, delta=0.3, **kw),
    "espo_left": lambda actor, critic, **kw: SDESPOLoss(
        actor, critic, delta=0.3, side="left", **kw
    ),
    "espo_right": lambda actor, critic, **kw: SDESPOLoss(
        actor, critic, delta=0.3, side="right", **kw
    ),
}
SIDES = {"ppo": "both", "espo": "both", "espo_left": "left", "espo_right": "right"}


@pytest.mark.parametrize("name", list(LOSSES))
def test_transform_mask_is_the_losses_mask(name, distribution):
    actor = make_actor(distribution)
    batch = make_sampled_batch(actor, n=64, log_prob_noise=0.5)
    loss = LOSSES[name](actor, make_critic(), normalize_advantage=True)

    expected = hand_mask(hand_ratio(actor, batch), 0.3, SIDES[name])
    assert 0 < int(expected.sum()) < len(expected)  # the mask drops something
    written = SampleDropoutTransform(loss)(batch.clone())
    assert written[MASK_KEY].dtype == torch.bool
    assert written[MASK_KEY].shape == batch.shape
    assert torch.equal(written[MASK_KEY], expected)

    # the loss on the data with the written mask is the loss computing its own mask
    own = loss(batch.clone())
    given = loss(written)
    for key in ("loss_objective", "loss_critic", "kept_fraction"):
        torch.testing.assert_close(given[key], own[key])
    torch.testing.assert_close(given["kept_fraction"], expected.float().mean())
    clip = 0.2 if name == "ppo" else None
    torch.testing.assert_close(
        own["loss_objective"],
        hand_objective(actor, batch, expected, clip_epsilon=clip, normalize=True),
    )


def test_transform_mask_for_sd_trpo_is_the_mask_update_actor_uses(distribution):
    """Eq. ``kl_based_dropout_indicator``: the SD-TRPO mask is ``KL(pi_old || pi_full) < rho``, pi_full the full step.

    A mask computed elsewhere in the pipeline (this transform) is used as is by
    ``update_actor``, so it must be that mask; otherwise SD-TRPO silently changes (on freshly
    collected data, where every ratio is 1, the ``(r - 1) - log r`` estimator keeps every
    sample and SD-TRPO becomes plain TRPO).
    """
    rho, max_kl = 0.01, 0.01
    start = make_actor(distribution)
    batch = make_sampled_batch(start, n=64, log_prob_noise=0.0)  # fresh data: r = 1

    # the paper's KL mask by hand: per-sample KL between pi_old and plain TRPO's full step
    full = copy.deepcopy(start)
    plain_info = SDTRPOLoss(full, make_critic(), rho=None, max_kl=max_kl).update_actor(batch)
    assert int(plain_info["line_search_steps"]) == 1  # the accepted point is the full step
    with torch.no_grad():
        kl = d.kl_divergence(start.get_dist(batch.clone()), full.get_dist(batch.clone()))
    expected = kl < rho
    assert 0 < int(expected.sum()) < len(expected)

    own_actor = copy.deepcopy(start)
    own = SDTRPOLoss(own_actor, make_critic(), rho=rho, max_kl=max_kl).update_actor(batch)
    assert torch.equal(own["sample_dropout_mask"], expected)

    piped_actor = copy.deepcopy(start)
    loss = SDTRPOLoss(piped_actor, make_critic(), rho=rho, max_kl=max_kl)
    written = SampleDropoutTransform(loss)(batch.clone())
    assert torch.equal(written[MASK_KEY], expected), (
        f"the transform keeps {written[MASK_KEY].float().mean():.3f} of the samples, "
        f"SD-TRPO's own mask {expected.float().mean():.3f}"
    )
    loss.update_actor(written)
    for p, q in zip(piped_actor.parameters(), own_actor.parameters(), strict=True):
        torch.testing.assert_close(p, q)


def test_transform_in_a_replay_buffer(distribution):
    actor = make_actor(distribution)
    batch = make_sampled_batch(actor, n=64, log_prob_noise=0.5)
    loss = SDESPOLoss(actor, make_critic(), delta=0.3, normalize_advantage=True)
    assert loss.training
    transform = SampleDropoutTransform(loss)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(64),
        sampler=SamplerWithoutReplacement(),
        batch_size=16,
        transform=transform,
    )
    buffer.extend(batch)
    # the buffer put its transforms in eval mode, and left the loss alone
    assert buffer.transform.training is False
    assert transform.training is False
    assert loss.training is True
    assert actor.training is True
    assert MASK_KEY not in buffer.storage[:].keys()  # computed at sampling, not stored

    masks = []
    for _ in range(4):  # one epoch without replacement
        minibatch = buffer.sample()
        assert MASK_KEY in minibatch.keys()
        expected = hand_mask(hand_ratio(actor, minibatch), 0.3)
        assert torch.equal(minibatch[MASK_KEY], expected)
        masks.append(expected)
        own = loss(minibatch.exclude(MASK_KEY))
        given = loss(minibatch)
        torch.testing.assert_close(given["loss_objective"], own["loss_objective"])
        torch.testing.assert_close(given["kept_fraction"], expected.float().mean())
    kept = torch.cat(masks)
    assert 0 < int(kept.sum()) < len(kept)
    assert loss.training is True

    # the mask follows the current parameters: perturb the policy and sample again
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.5 * torch.randn_like(p))
    minibatch = buffer.sample()
    assert torch.equal(minibatch[MASK_KEY], hand_mask(hand_ratio(actor, minibatch), 0.3))


def test_transform_mask_ands_with_the_collector_mask():
    actor = make_actor("normal")
    batch = make_sampled_batch(actor, n=64, log_prob_noise=0.5)
    valid = torch.arange(64) % 3 != 0
    batch["collector", "mask"] = valid
    loss = SDClipPPOLoss(actor, make_critic(), delta=0.3)
    written = SampleDropoutTransform(loss)(batch.clone())[MASK_KEY]
    dropout = hand_mask(hand_ratio(actor, batch), 0.3)
    assert bool((dropout & ~valid).any())  # some invalid samples would pass dropout
    assert not bool(written[~valid].any())
    assert torch.equal(written, dropout & valid)


@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("name", ["ppo", "espo"])
def test_precomputed_mask_is_used_as_is(name, normalize):
    actor = make_actor("normal")
    batch = make_sampled_batch(actor, n=64, log_prob_noise=0.5)
    loss = LOSSES[name](actor, make_critic(), normalize_advantage=normalize)
    computed = hand_mask(hand_ratio(actor, batch), 0.3)
    given_mask = ~computed  # the samples the loss would drop, and only those
    assert 0 < int(given_mask.sum()) < len(given_mask)
    batch[MASK_KEY] = given_mask
    out = loss(batch)
    clip = 0.2 if name == "ppo" else None
    expected = hand_objective(actor, batch, given_mask, clip_epsilon=clip, normalize=normalize)
    torch.testing.assert_close(out["loss_objective"], expected)
    not_expected = hand_objective(actor, batch, computed, clip_epsilon=clip, normalize=normalize)
    assert not torch.allclose(out["loss_objective"], not_expected)
    torch.testing.assert_close(out["kept_fraction"], given_mask.float().mean())
