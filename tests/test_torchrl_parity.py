"""Without dropout, every output and gradient of TorchRL's own loss, from the SD losses.

``SDClipPPOLoss(delta=None)`` against :class:`~torchrl.objectives.ClipPPOLoss`, and
``SDESPOLoss(delta=None)`` and ``SDTRPOLoss(rho=None)`` (whose ``forward`` is the unclipped
``r * A`` surrogate) against :class:`~torchrl.objectives.PPOLoss`, built on copies of the same
modules: every key TorchRL outputs is there with TorchRL's value, and the gradient of each loss
term with respect to every actor and critic parameter is TorchRL's. The reference is the
installed TorchRL itself, so a change of its forward shows up here.
"""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import make_actor, make_batch, make_critic
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, PPOLoss

from torchrl_sd import SDClipPPOLoss, SDESPOLoss, SDTRPOLoss

PAIRS = {
    "SDClipPPOLoss": (lambda a, c, **kw: SDClipPPOLoss(a, c, delta=None, **kw), ClipPPOLoss),
    "SDESPOLoss": (lambda a, c, **kw: SDESPOLoss(a, c, delta=None, **kw), PPOLoss),
    "SDTRPOLoss": (lambda a, c, **kw: SDTRPOLoss(a, c, rho=None, **kw), PPOLoss),
}
# SDTRPOLoss's own defaults, spelled out for the TorchRL loss it is compared with
SETTINGS = dict(
    entropy_bonus=True,
    entropy_coeff=0.01,
    critic_coeff=0.5,
    loss_critic_type="l2",
    normalize_advantage=True,
)


def per_token_batch(n: int = 16, tokens: int = 3) -> tuple[ProbabilisticActor, TensorDict]:
    """One log-ratio per action token ([n, tokens, 1]) and one advantage per decision ([n, 1])."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor())
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=IndependentNormal
    )
    generator = torch.Generator().manual_seed(1)
    observation = torch.randn(n, tokens, 3, generator=generator)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = actor(TensorDict({"observation": observation}, batch_size=[n]))
        data["action_log_prob"] = actor.get_dist(data).log_prob(data["action"])
    data["action_log_prob"] += 0.3 * torch.randn(n, tokens, generator=generator)
    data["advantage"] = torch.randn(n, 1, generator=generator)
    data["value_target"] = torch.randn(n, 1, generator=generator)
    return actor, data


def outputs_and_gradients(loss, batch, modules):
    """The output, and per loss term the gradient w.r.t. every parameter of ``modules``."""
    torch.manual_seed(0)  # the same Monte-Carlo entropy sample (TanhNormal) for both losses
    out = loss(batch.clone())
    params = [p for module in modules for p in module.parameters()]
    gradients = {}
    for key in out.keys():
        if key.startswith("loss_") and out[key].requires_grad:
            gradients[key] = torch.autograd.grad(
                out[key].sum(), params, retain_graph=True, allow_unused=True
            )
    return out, gradients


def assert_torchrl_outputs(sd_loss, torchrl_loss, batch, sd_modules, torchrl_modules):
    sd_out, sd_gradients = outputs_and_gradients(sd_loss, batch, sd_modules)
    ref_out, ref_gradients = outputs_and_gradients(torchrl_loss, batch, torchrl_modules)
    assert set(ref_out.keys(True, True)) <= set(sd_out.keys(True, True))
    assert set(torchrl_loss.out_keys) <= set(sd_loss.out_keys)
    for key in ref_out.keys(True, True):
        assert torch.equal(sd_out[key], ref_out[key]), (key, sd_out[key], ref_out[key])
    assert set(sd_gradients) == set(ref_gradients)
    for key, reference in ref_gradients.items():
        for got, want in zip(sd_gradients[key], reference, strict=True):
            assert (got is None) == (want is None), key
            if want is not None:
                assert torch.equal(got, want), key


@pytest.mark.parametrize("loss_name", list(PAIRS))
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
@pytest.mark.parametrize("validity", [None, "collector_mask", "shifted_valid"])
def test_no_dropout_is_torchrl(loss_name, distribution, reduction, validity):
    make_sd, torchrl_class = PAIRS[loss_name]
    actor, critic = make_actor(distribution), make_critic()
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    batch = make_batch(actor)
    if validity == "collector_mask":
        batch["collector", "mask"] = torch.arange(batch.numel()) % 5 != 0
    elif validity == "shifted_valid":
        batch["shifted_valid"] = (torch.arange(batch.numel()) % 4 != 1).unsqueeze(-1)
    settings = dict(SETTINGS, reduction=reduction, functional=reduction != "sum")
    assert_torchrl_outputs(
        make_sd(actor, critic, **settings),
        torchrl_class(ref_actor, ref_critic, **settings),
        batch,
        (actor, critic),
        (ref_actor, ref_critic),
    )


@pytest.mark.parametrize("loss_name", list(PAIRS))
def test_no_dropout_is_torchrl_with_value_clipping_and_importance_cap(loss_name):
    # value_clip_fraction, explained_variance, and the behaviour-ratio cap (log_is_weight)
    make_sd, torchrl_class = PAIRS[loss_name]
    actor, critic = make_actor("tanh_normal"), make_critic()
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    batch = make_batch(actor, log_prob_noise=1.0)
    with torch.no_grad():
        batch["state_value"] = critic(batch.clone())["state_value"] + 0.3 * torch.randn(
            batch.numel(), 1
        )
    settings = dict(SETTINGS, clip_value=0.1, max_importance_ratio=1.5, log_explained_variance=True)
    ref_out = torchrl_class(copy.deepcopy(actor), copy.deepcopy(critic), **settings)(batch.clone())
    assert {"value_clip_fraction", "explained_variance"} <= set(ref_out.keys())
    assert_torchrl_outputs(
        make_sd(actor, critic, **settings),
        torchrl_class(ref_actor, ref_critic, **settings),
        batch,
        (actor, critic),
        (ref_actor, ref_critic),
    )


@pytest.mark.parametrize("loss_name", list(PAIRS))
def test_no_dropout_is_torchrl_for_per_token_log_ratios(loss_name):
    # TorchRL broadcasts the one advantage per decision over the action tokens
    make_sd, torchrl_class = PAIRS[loss_name]
    actor, batch = per_token_batch()
    ref_actor = copy.deepcopy(actor)
    settings = dict(SETTINGS, entropy_bonus=False, normalize_advantage=False, critic_coeff=None)
    sd_loss = make_sd(actor, None, **settings)
    ref_loss = torchrl_class(ref_actor, None, **settings)
    assert ref_loss(batch.clone())["loss_objective"].shape == ()
    assert_torchrl_outputs(sd_loss, ref_loss, batch, (actor,), (ref_actor,))


def test_clipped_torchrl_statistics_are_the_hand_computed_ones():
    # the reference itself, checked once by hand: so that the parity above compares real values
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    out = SDClipPPOLoss(actor, critic, delta=None, **SETTINGS)(batch.clone())
    with torch.no_grad():
        log_ratio = actor.get_dist(batch).log_prob(batch["action"]) - batch["action_log_prob"]
    ratio = log_ratio.exp()
    torch.testing.assert_close(out["max_ratio"], ratio.max())
    torch.testing.assert_close(out["mean_ratio"], ratio.mean())
    torch.testing.assert_close(out["kl_approx"], (-log_ratio).mean())
    torch.testing.assert_close(out["ESS"], ratio.sum() ** 2 / (ratio.numel() * (ratio**2).sum()))
    clipped = ((ratio < 0.8) | (ratio > 1.2)).float().mean()
    torch.testing.assert_close(out["clip_fraction"], clipped)


def test_per_token_dropout_with_advantage_standardisation_is_refused():
    actor, batch = per_token_batch()
    loss = SDClipPPOLoss(
        actor, None, delta=0.3, critic_coeff=None, entropy_bonus=False, normalize_advantage=True
    )
    with pytest.raises(ValueError, match=r"mask has shape \(16, 3, 1\), the advantage \(16, 1\)"):
        loss(batch)
