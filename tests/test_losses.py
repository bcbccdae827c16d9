"""SD-PPO and SD-ESPO against the paper's Section 4.3 equations written out by hand, and against TorchRL."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import N_ACT, N_OBS, make_actor, make_batch, make_critic
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss, PPOLoss

from torchrl_sd import SDClipPPOLoss, SDESPOLoss, SDTRPOLoss
from torchrl_sd.training.builders import minibatch_keys

EPS = 0.2


def hand_terms(actor, critic, batch, delta, side="both", valid=None, normalize=True):
    """Ratio, mask, normalised advantage, value and log-prob of the batch, from first principles."""
    dist = actor.get_dist(batch)
    log_prob = dist.log_prob(batch["action"])
    ratio = (log_prob - batch["action_log_prob"]).exp()
    with torch.no_grad():
        r = ratio.detach()
        if delta is None:
            keep = torch.ones_like(r, dtype=torch.bool)
        elif side == "both":
            keep = (r - 1).abs() < delta
        elif side == "left":
            keep = 1 - r < delta
        else:
            keep = r - 1 < delta
    if valid is not None:
        keep = keep & valid
    advantage = batch["advantage"].squeeze(-1)
    if normalize:
        kept_adv = advantage[keep]
        advantage = (advantage - kept_adv.mean()) / kept_adv.std()
    value = critic(batch.clone())["state_value"].squeeze(-1)
    return ratio, keep, advantage, value, dist


def hand_clip_ppo(ratio, keep, advantage):
    gain = torch.minimum(ratio * advantage, ratio.clamp(1 - EPS, 1 + EPS) * advantage)
    return -(gain * keep).sum() / keep.sum(), gain


def grads(loss, module):
    module.zero_grad()
    loss.backward()
    return [p.grad.clone() for p in module.parameters()]


@pytest.mark.parametrize("side", ["both", "left", "right"])
def test_sd_ppo_matches_hand_equations(distribution, side):
    actor, critic = make_actor(distribution), make_critic()
    batch = make_batch(actor)
    delta = 0.3
    loss = SDClipPPOLoss(
        actor,
        critic,
        delta=delta,
        side=side,
        normalize_advantage=True,
        loss_critic_type="l2",
        critic_coeff=0.5,
        entropy_bonus=False,
    )
    out = loss(batch)

    ratio, keep, advantage, value, _ = hand_terms(actor, critic, batch, delta, side)
    assert 0 < keep.sum() < keep.numel(), "the batch must drop some samples and keep some"
    expected_objective, gain = hand_clip_ppo(ratio, keep, advantage)
    expected_critic = (
        0.5 * ((value - batch["value_target"].squeeze(-1)) ** 2 * keep).sum() / keep.sum()
    )
    torch.testing.assert_close(out["loss_objective"], expected_objective)
    torch.testing.assert_close(out["loss_critic"], expected_critic)

    # the gradient is that of the masked loss with the mask held constant
    got = grads(out["loss_objective"] + out["loss_critic"], torch.nn.ModuleList([actor, critic]))
    out_hand = expected_objective + expected_critic
    want = grads(out_hand, torch.nn.ModuleList([actor, critic]))
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w)

    # diagnostics (the statistics of the paper's Section 5.3)
    r = ratio.detach()
    kept_gain = gain.detach()[keep]
    torch.testing.assert_close(out["kept_fraction"], keep.float().mean())
    torch.testing.assert_close(out["kept_ratio_max"], r[keep].max())
    torch.testing.assert_close(out["kept_ratio_min"], r[keep].min())
    torch.testing.assert_close(out["ratio_mean_bias"], r.mean() - 1)
    torch.testing.assert_close(out["ratio_deviation"], (r - 1).abs().mean())
    torch.testing.assert_close(
        out["kept_surrogate_variance"],
        (kept_gain**2).mean() - kept_gain.mean() ** 2,
        atol=1e-5,
        rtol=1e-4,
    )
    kept_r = r[keep]
    kept_ess = kept_r.sum() ** 2 / (kept_r.numel() * (kept_r**2).sum())
    torch.testing.assert_close(out["kept_ESS"], kept_ess)
    clipped = (r < 1 - EPS) | (r > 1 + EPS)
    torch.testing.assert_close(out["kept_clip_fraction"], clipped[keep].float().mean())
    # TorchRL's statistics keep TorchRL's meaning under dropout: over every sample
    torch.testing.assert_close(out["ESS"], r.sum() ** 2 / (r.numel() * (r**2).sum()))
    torch.testing.assert_close(out["clip_fraction"], clipped.float().mean())
    torch.testing.assert_close(out["max_ratio"], r.max())
    torch.testing.assert_close(out["mean_ratio"], r.mean())
    # the former names, kept as aliases
    for alias, name in {
        "ratio_max": "kept_ratio_max",
        "ratio_min": "kept_ratio_min",
        "surrogate_variance": "kept_surrogate_variance",
    }.items():
        assert torch.equal(out[alias], out[name]), alias


@pytest.mark.parametrize("side", ["both", "left", "right"])
def test_sd_espo_matches_hand_equations(distribution, side):
    actor, critic = make_actor(distribution), make_critic()
    batch = make_batch(actor)
    loss = SDESPOLoss(
        actor,
        critic,
        side=side,
        normalize_advantage=True,
        loss_critic_type="l2",
        entropy_bonus=False,
    )
    assert loss.delta == 0.25
    out = loss(batch)
    ratio, keep, advantage, value, _ = hand_terms(actor, critic, batch, 0.25, side)
    assert 0 < keep.sum() < keep.numel()
    torch.testing.assert_close(
        out["loss_objective"], -(ratio * advantage * keep).sum() / keep.sum()
    )
    expected_critic = ((value - batch["value_target"].squeeze(-1)) ** 2 * keep).sum() / keep.sum()
    torch.testing.assert_close(out["loss_critic"], expected_critic)


def test_critic_dropout_off_and_unmasked_entropy():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    loss = SDClipPPOLoss(
        actor, critic, delta=0.3, critic_dropout=False, loss_critic_type="l2", entropy_coeff=0.1
    )
    out = loss(batch)
    ratio, keep, _, value, dist = hand_terms(actor, critic, batch, 0.3, normalize=False)
    assert not keep.all()
    torch.testing.assert_close(
        out["loss_critic"], ((value - batch["value_target"].squeeze(-1)) ** 2).mean()
    )
    entropy = dist.entropy()
    torch.testing.assert_close(out["loss_entropy"], -0.1 * entropy.mean())
    torch.testing.assert_close(out["entropy"], entropy.detach().mean())


def test_advantage_not_normalised_by_default():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    out = SDClipPPOLoss(actor, critic, delta=0.3, entropy_bonus=False)(batch)
    ratio, keep, advantage, _, _ = hand_terms(actor, critic, batch, 0.3, normalize=False)
    torch.testing.assert_close(out["loss_objective"], hand_clip_ppo(ratio, keep, advantage)[0])


def _same_outputs(
    sd_loss,
    torchrl_loss,
    batch,
    modules,
    keys=("loss_objective", "loss_critic", "loss_entropy"),
    tolerance=1e-6,
):
    torch.manual_seed(0)
    out_sd = sd_loss(batch.clone())
    torch.manual_seed(0)
    out_ref = torchrl_loss(batch.clone())
    for key in keys:
        torch.testing.assert_close(out_sd[key], out_ref[key], atol=tolerance, rtol=tolerance)
    total_sd = sum(out_sd[k].sum() for k in keys)
    total_ref = sum(out_ref[k].sum() for k in keys)
    for g_sd, g_ref in zip(grads(total_sd, modules[0]), grads(total_ref, modules[1]), strict=True):
        torch.testing.assert_close(g_sd, g_ref, atol=tolerance, rtol=tolerance)


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
@pytest.mark.parametrize("functional", [True, False])
def test_delta_none_equals_torchrl_clip_ppo(distribution, reduction, functional):
    actor, critic = make_actor(distribution), make_critic()
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    batch = make_batch(actor)
    batch["collector", "mask"] = torch.arange(batch.numel()) % 5 != 0
    settings = dict(
        normalize_advantage=True,
        entropy_coeff=0.01,
        critic_coeff=0.5,
        reduction=reduction,
        functional=functional,
    )
    _same_outputs(
        SDClipPPOLoss(actor, critic, delta=None, **settings),
        ClipPPOLoss(ref_actor, ref_critic, **settings),
        batch,
        (torch.nn.ModuleList([actor, critic]), torch.nn.ModuleList([ref_actor, ref_critic])),
    )


COMPILED_SETTINGS = dict(
    delta=0.3, normalize_advantage=True, loss_critic_type="l2", critic_coeff=0.5, functional=False
)


def hand_espo(ratio, keep, advantage):
    return -(ratio * advantage * keep).sum() / keep.sum()


@pytest.mark.parametrize(
    ("make_loss", "hand_objective"),
    [
        (
            lambda a, c: SDClipPPOLoss(a, c, **COMPILED_SETTINGS),
            lambda *terms: hand_clip_ppo(*terms)[0],
        ),
        (lambda a, c: SDESPOLoss(a, c, **COMPILED_SETTINGS), hand_espo),
    ],
    ids=["SDClipPPOLoss", "SDESPOLoss"],
)
def test_compiled_forward_equals_eager(make_loss, hand_objective):
    # the compiled loss forward (MinibatchStep compiles it with the rest of the step); masks and all
    actor, critic = make_actor(), make_critic()
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    batch = make_batch(actor)
    eager = make_loss(ref_actor, ref_critic)
    assert 0 < eager.dropout_mask(batch).float().mean() < 1, "the batch must drop some samples"
    compiled = torch.compile(make_loss(actor, critic))
    _same_outputs(
        compiled,
        eager,
        batch,
        (torch.nn.ModuleList([actor, critic]), torch.nn.ModuleList([ref_actor, ref_critic])),
        keys=("loss_objective", "loss_critic", "kept_fraction", "ratio_max"),
        tolerance=1e-5,
    )
    # and the compiled forward against the equations, independently of the eager code
    out = compiled(batch.clone())
    ratio, keep, advantage, value, _ = hand_terms(actor, critic, batch, 0.3)
    objective = hand_objective(ratio, keep, advantage)
    torch.testing.assert_close(out["loss_objective"], objective, rtol=1e-5, atol=1e-6)
    target = batch["value_target"].squeeze(-1)
    critic_loss = 0.5 * ((value - target) ** 2 * keep).sum() / keep.sum()  # critic dropout on
    torch.testing.assert_close(out["loss_critic"], critic_loss, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["kept_fraction"], keep.float().mean())
    torch.testing.assert_close(out["ratio_max"], ratio.detach()[keep].max())
    got = grads(out["loss_objective"], actor)
    for g, w in zip(got, grads(objective, actor), strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6)


def test_delta_none_equals_torchrl_ppo_for_espo(distribution):
    actor, critic = make_actor(distribution), make_critic()
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    batch = make_batch(actor)
    _same_outputs(
        SDESPOLoss(actor, critic, delta=None, normalize_advantage=True),
        PPOLoss(ref_actor, ref_critic, normalize_advantage=True),
        batch,
        (torch.nn.ModuleList([actor, critic]), torch.nn.ModuleList([ref_actor, ref_critic])),
    )


def test_a_mask_that_keeps_everything_changes_nothing():
    """A huge delta keeps every sample: the kept-sample statistics are TorchRL's own."""
    actor, critic = make_actor("normal"), make_critic()
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    batch = make_batch(actor)
    _same_outputs(
        SDClipPPOLoss(actor, critic, delta=1e6, normalize_advantage=True),
        ClipPPOLoss(ref_actor, ref_critic, normalize_advantage=True),
        batch,
        (torch.nn.ModuleList([actor, critic]), torch.nn.ModuleList([ref_actor, ref_critic])),
    )


@pytest.mark.parametrize("distribution", ["normal", "one_hot"])
@pytest.mark.parametrize(
    ("loss_class", "parent", "kwargs"),
    [(SDClipPPOLoss, ClipPPOLoss, {"entropy_coeff": 0.01}), (SDESPOLoss, PPOLoss, {})],
)
def test_the_actor_runs_once_per_forward(distribution, loss_class, parent, kwargs):
    """The mask reuses the forward's own actor pass: as many network calls as TorchRL's loss."""

    def actor_calls(loss) -> int:
        calls = []
        handle = loss.actor_network.module[0].register_forward_hook(lambda *_: calls.append(1))
        loss(batch)["loss_objective"].backward()
        handle.remove()
        return len(calls)

    actor = make_actor(distribution)
    batch = make_batch(actor)
    kwargs = {"critic_network": make_critic(), "entropy_bonus": True, **kwargs}
    parent_calls = actor_calls(parent(copy.deepcopy(actor), **kwargs))
    assert parent_calls == 1
    for delta in (None, 0.3):
        assert actor_calls(loss_class(copy.deepcopy(actor), delta=delta, **kwargs)) == parent_calls


class GetDistPolicy(torch.nn.Module):
    """A Gaussian policy with ``get_dist`` only (no ``build_dist_from_params``), counting its passes."""

    in_keys = ["observation"]

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Linear(N_OBS, N_ACT)
        self.log_std = torch.nn.Parameter(torch.full((N_ACT,), -0.5))
        self.passes = 0

    def get_dist(self, tensordict):
        self.passes += 1
        loc = self.net(tensordict["observation"])
        return torch.distributions.Independent(
            torch.distributions.Normal(loc, self.log_std.exp()), 1
        )


def test_an_actor_with_get_dist_only_runs_once_and_gives_the_hand_loss():
    """Without ``build_dist_from_params`` too, the mask's pass is TorchRL's pass: one per forward."""
    policy, critic = GetDistPolicy(), make_critic()
    generator = torch.Generator().manual_seed(3)
    n = 64
    observation = torch.randn(n, N_OBS, generator=generator)
    with torch.no_grad():
        dist = policy.get_dist({"observation": observation})
        action = dist.sample()
        stored = dist.log_prob(action) + 0.5 * torch.randn(n, generator=generator)
    batch = TensorDict(
        {
            "observation": observation,
            "action": action,
            "action_log_prob": stored,
            "advantage": torch.randn(n, 1, generator=generator),
            "value_target": torch.randn(n, 1, generator=generator),
        },
        batch_size=[n],
    )
    loss = SDClipPPOLoss(policy, critic, delta=0.3, normalize_advantage=True, entropy_bonus=False)
    policy.passes = 0
    out = loss(batch)
    assert policy.passes == 1

    log_prob = policy.get_dist(batch).log_prob(action)
    ratio = (log_prob - stored).exp()
    keep = (ratio.detach() - 1).abs() < 0.3
    assert 0 < keep.sum() < n, "the batch must drop some samples and keep some"
    advantage = batch["advantage"].squeeze(-1)
    advantage = (advantage - advantage[keep].mean()) / advantage[keep].std()
    expected, _ = hand_clip_ppo(ratio, keep, advantage)
    torch.testing.assert_close(out["loss_objective"], expected)
    got = torch.autograd.grad(out["loss_objective"], list(policy.parameters()))
    want = torch.autograd.grad(expected, list(policy.parameters()))
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w)


@pytest.mark.parametrize("loss_class", [SDClipPPOLoss, SDESPOLoss])
def test_without_dropout_the_diagnostics_are_over_every_sample(distribution, loss_class):
    actor, critic = make_actor(distribution), make_critic()
    batch = make_batch(actor)
    loss = loss_class(actor, critic, delta=None, normalize_advantage=True, entropy_bonus=False)
    out = loss(batch)

    ratio, keep, advantage, _, _ = hand_terms(actor, critic, batch, None)
    r = ratio.detach()
    if loss_class is SDClipPPOLoss:
        gain = hand_clip_ppo(r, keep, advantage)[1]
        clipped = (r < 1 - EPS) | (r > 1 + EPS)
        torch.testing.assert_close(out["kept_clip_fraction"], clipped.float().mean())
    else:
        gain = r * advantage
    torch.testing.assert_close(out["kept_fraction"], torch.tensor(1.0))
    torch.testing.assert_close(out["kept_ESS"], r.sum() ** 2 / (r.numel() * (r**2).sum()))
    torch.testing.assert_close(out["kept_ratio_max"], r.max())
    torch.testing.assert_close(out["kept_ratio_min"], r.min())
    torch.testing.assert_close(out["ratio_mean_bias"], r.mean() - 1)
    torch.testing.assert_close(out["ratio_deviation"], (r - 1).abs().mean())
    torch.testing.assert_close(
        out["kept_surrogate_variance"],
        (gain**2).mean() - gain.mean() ** 2,
        atol=1e-5,
        rtol=1e-4,
    )


def test_every_sample_dropped_keep_all_equals_undropped():
    actor, critic = make_actor("normal"), make_critic()
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    batch = make_batch(actor, log_prob_noise=3.0)
    loss = SDClipPPOLoss(actor, critic, delta=1e-4, on_empty="keep_all", normalize_advantage=True)
    assert loss.dropout_mask(batch).sum() == batch.numel(), "keep_all keeps every sample"
    _same_outputs(
        loss,
        ClipPPOLoss(ref_actor, ref_critic, normalize_advantage=True),
        batch,
        (torch.nn.ModuleList([actor, critic]), torch.nn.ModuleList([ref_actor, ref_critic])),
    )


@pytest.mark.parametrize("loss_class", [SDClipPPOLoss, SDESPOLoss])
def test_every_sample_dropped_skip_gives_exact_zero(loss_class):
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor, log_prob_noise=3.0)
    loss = loss_class(actor, critic, delta=1e-4, on_empty="skip", normalize_advantage=True)
    out = loss(batch)
    assert out["loss_objective"].item() == 0.0
    assert out["loss_critic"].item() == 0.0
    assert out["loss_entropy"].item() == 0.0, "the default entropy_coeff is 0.01"
    assert out["kept_fraction"].item() == 0.0
    modules = torch.nn.ModuleList([actor, critic])
    for g in grads(out["loss_objective"] + out["loss_critic"] + out["loss_entropy"], modules):
        assert torch.equal(g, torch.zeros_like(g))
    for key, value in out.items():
        # +-inf over an empty set, by definition
        if key not in ("ratio_max", "ratio_min", "kept_ratio_max", "kept_ratio_min"):
            assert torch.isfinite(value).all(), key


def test_dropout_mask_ands_with_collector_mask():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    valid = torch.arange(batch.numel()) % 3 != 0
    batch["collector", "mask"] = valid
    loss = SDClipPPOLoss(actor, critic, delta=0.3, normalize_advantage=True, loss_critic_type="l2")
    out = loss(batch)
    ratio, keep, advantage, value, _ = hand_terms(actor, critic, batch, 0.3, valid=valid)
    assert (keep & ~valid).sum() == 0
    torch.testing.assert_close(out["loss_objective"], hand_clip_ppo(ratio, keep, advantage)[0])
    torch.testing.assert_close(out["kept_fraction"], keep.sum() / valid.sum())
    torch.testing.assert_close(loss.dropout_mask(batch), keep)
    expected_critic = ((value - batch["value_target"].squeeze(-1)) ** 2 * keep).sum() / keep.sum()
    torch.testing.assert_close(out["loss_critic"], expected_critic)


def test_a_nan_in_an_invalid_sample_does_not_leak():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    batch["collector", "mask"] = torch.arange(batch.numel()) != 0
    batch["advantage"][0] = float("nan")
    batch["value_target"][0] = float("nan")
    out = SDClipPPOLoss(actor, critic, delta=0.3)(batch)
    (out["loss_objective"] + out["loss_critic"]).backward()
    assert torch.isfinite(out["loss_objective"]) and torch.isfinite(out["loss_critic"])
    for p in list(actor.parameters()) + list(critic.parameters()):
        assert torch.isfinite(p.grad).all()


@pytest.mark.parametrize("loss_class", [SDClipPPOLoss, SDESPOLoss])
def test_an_overflowing_ratio_is_dropped_without_nan(loss_class):
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor, log_prob_noise=0.0)
    batch["action_log_prob"][0] = -500.0  # r = exp(~500) = inf in float32
    loss = loss_class(actor, critic, delta=0.3, normalize_advantage=True)
    assert not loss.dropout_mask(batch)[0]
    out = loss(batch)
    (out["loss_objective"] + out["loss_critic"]).backward()
    assert torch.isfinite(out["loss_objective"])
    for p in list(actor.parameters()) + list(critic.parameters()):
        assert torch.isfinite(p.grad).all()


def test_reduction_none_keeps_the_batch_shape():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    out = SDClipPPOLoss(actor, critic, delta=0.3, reduction="none", entropy_bonus=False)(batch)
    ratio, keep, advantage, _, _ = hand_terms(actor, critic, batch, 0.3, normalize=False)
    gain = hand_clip_ppo(ratio, keep, advantage)[1]
    assert out["loss_objective"].shape == (batch.numel(),)
    torch.testing.assert_close(out["loss_objective"], torch.where(keep, -gain, 0.0))


def test_custom_keys_and_precomputed_mask():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    batch.rename_key_("advantage", "my_advantage")
    mask = torch.arange(batch.numel()) % 2 == 0
    batch["my_mask"] = mask
    loss = SDClipPPOLoss(actor, critic, delta=0.3, entropy_bonus=False)
    loss.set_keys(advantage="my_advantage", sample_dropout_mask="my_mask")
    out = loss(batch)
    dist = actor.get_dist(batch)
    ratio = (dist.log_prob(batch["action"]) - batch["action_log_prob"]).exp()
    gain = torch.minimum(
        ratio * batch["my_advantage"].squeeze(-1),
        ratio.clamp(1 - EPS, 1 + EPS) * batch["my_advantage"].squeeze(-1),
    )
    torch.testing.assert_close(out["loss_objective"], -gain[mask].mean())
    assert "my_mask" in batch.keys(), "the input is not modified"
    assert "sample_dropout_mask" not in batch.keys()


def test_advantage_is_estimated_when_missing():
    from torchrl.objectives.value import GAE

    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor).exclude("advantage", "value_target")
    batch["next"] = batch.select("observation").apply(torch.randn_like)
    batch["next", "reward"] = torch.randn(batch.numel(), 1)
    batch["next", "done"] = torch.zeros(batch.numel(), 1, dtype=torch.bool)
    batch["next", "terminated"] = torch.zeros(batch.numel(), 1, dtype=torch.bool)
    loss = SDClipPPOLoss(actor, critic, delta=0.3)
    loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    out = loss(batch)
    reference = batch.clone()
    GAE(gamma=0.99, lmbda=0.95, value_network=critic)(reference)
    with_advantage = SDClipPPOLoss(actor, critic, delta=0.3)(reference)
    torch.testing.assert_close(out["loss_objective"], with_advantage["loss_objective"])


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"delta": 0.0}, "delta"),
        ({"delta": -1.0}, "delta"),
        ({"delta": "big"}, "delta"),
        ({"side": "middle"}, "side"),
        ({"on_empty": "drop"}, "on_empty"),
        ({"critic_dropout": "yes"}, "critic_dropout"),
    ],
)
@pytest.mark.parametrize("loss_class", [SDClipPPOLoss, SDESPOLoss])
def test_bad_arguments_name_themselves(loss_class, kwargs, name):
    with pytest.raises(ValueError, match=name):
        loss_class(make_actor("normal"), make_critic(), **kwargs)


@pytest.mark.parametrize("missing", ["action_log_prob", "action", "value_target"])
def test_missing_keys_raise_key_error(missing):
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor).exclude(missing)
    with pytest.raises(KeyError, match=missing):
        SDClipPPOLoss(actor, critic)(batch)


def test_output_keys_are_declared():
    actor, critic = make_actor("normal"), make_critic()
    loss = SDClipPPOLoss(actor, critic, delta=0.3)
    out = loss(make_batch(actor))
    assert set(loss.out_keys) <= set(out.keys())
    for key in (
        "kept_fraction",
        "kept_surrogate_variance",
        "kept_ratio_max",
        "kept_ratio_min",
        "kept_ESS",
        "kept_clip_fraction",
        "surrogate_variance",
        "ratio_max",
        "ratio_min",
        "ratio_mean_bias",
        "ratio_deviation",
        "kl_approx",
        "clip_fraction",
        "ESS",
    ):
        assert key in loss.out_keys


def test_ratio_statistics_after_a_step():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor, log_prob_noise=0.0)
    loss = SDESPOLoss(actor, critic)
    optimizer = torch.optim.SGD(actor.parameters(), lr=0.5)
    out = loss(batch)
    out["loss_objective"].backward()
    optimizer.step()
    stats = loss.ratio_statistics(batch)
    with torch.no_grad():
        ratio = (actor.get_dist(batch).log_prob(batch["action"]) - batch["action_log_prob"]).exp()
    torch.testing.assert_close(stats["ratio_deviation"], (ratio - 1).abs().mean())
    torch.testing.assert_close(stats["ratio_max"], ratio.max())
    assert stats["ratio_deviation"] > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    cpu = SDClipPPOLoss(actor, critic, delta=0.3, normalize_advantage=True)(batch)
    cuda_loss = SDClipPPOLoss(
        copy.deepcopy(actor).cuda(),
        copy.deepcopy(critic).cuda(),
        delta=0.3,
        normalize_advantage=True,
    )
    gpu = cuda_loss(batch.cuda())
    for key in ("loss_objective", "loss_critic", "kept_fraction"):
        torch.testing.assert_close(gpu[key].cpu(), cpu[key], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "make_loss",
    [
        lambda a, c: SDClipPPOLoss(a, c, delta=0.3, normalize_advantage=True),
        lambda a, c: SDESPOLoss(a, c, delta=0.3, normalize_advantage=True),
        lambda a, c: SDTRPOLoss(a, c, rho=0.01),
    ],
    ids=["SDClipPPOLoss", "SDESPOLoss", "SDTRPOLoss"],
)
@pytest.mark.parametrize("with_mask", [False, True], ids=["mask_computed", "mask_given"])
def test_the_minibatch_keys_are_all_a_minibatch_step_reads(make_loss, with_mask):
    # the recipe's replay buffer stores only minibatch_keys(loss) of each collected batch
    loss = make_loss(make_actor(), make_critic())
    batch = make_batch(loss.actor_network)
    # what a collector adds and no minibatch step may need once advantages are computed
    batch["next", "observation"] = torch.full_like(batch["observation"], float("nan"))
    batch["next", "reward"] = torch.full_like(batch["value_target"], float("nan"))
    batch["next", "done"] = torch.ones_like(batch["value_target"], dtype=torch.bool)
    batch["episode_return"] = torch.full_like(batch["value_target"], float("nan"))
    if with_mask:
        batch["sample_dropout_mask"] = torch.arange(batch.shape[0]) % 3 != 0
    stored = batch.select(*minibatch_keys(loss), strict=False)
    assert ("next", "observation") not in stored.keys(True)
    assert "episode_return" not in stored.keys()
    assert ("sample_dropout_mask" in stored.keys()) == with_mask
    full_out, stored_out = loss(batch.clone()), loss(stored.clone())
    assert set(full_out.keys()) == set(stored_out.keys())
    for key, value in full_out.items():
        assert torch.equal(value, stored_out[key]), key
    # and against what the paper's eqs. ``obj_cd_ppo`` and ``obj_cd_espo`` say a step reads: observation, action, stored log-prob,
    # advantage, value target, and the optional precomputed mask; nothing else
    assert set(minibatch_keys(loss)) == {
        "observation",
        "action",
        "action_log_prob",
        "advantage",
        "value_target",
        "sample_dropout_mask",
    }
    if isinstance(loss, SDESPOLoss):  # the early-stop hook's measurement reads the same entries
        assert torch.equal(
            loss.ratio_statistics(batch)["ratio_deviation"],
            loss.ratio_statistics(stored)["ratio_deviation"],
        )


#: What ``diagnostics=False`` leaves out: the diagnostics of sample dropout and their former names.
SAMPLE_DROPOUT_DIAGNOSTICS = {
    *("kept_fraction", "kept_surrogate_variance", "kept_ratio_max", "kept_ratio_min"),
    *("kept_ESS", "kept_clip_fraction", "ratio_mean_bias", "ratio_deviation"),
    *("surrogate_variance", "ratio_max", "ratio_min"),
}


@pytest.mark.parametrize(
    ("sd_class", "torchrl_class"), [(SDClipPPOLoss, ClipPPOLoss), (SDESPOLoss, PPOLoss)]
)
def test_without_dropout_or_diagnostics_the_output_is_exactly_torchrl(sd_class, torchrl_class):
    actor, critic = make_actor("normal"), make_critic()
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    batch = make_batch(actor)
    sd_loss = sd_class(actor, critic, delta=None, diagnostics=False, normalize_advantage=True)
    ref_loss = torchrl_class(ref_actor, ref_critic, normalize_advantage=True)
    sd_out, ref_out = sd_loss(batch.clone()), ref_loss(batch.clone())
    # PPOLoss has no ESS: it is added only with the diagnostics
    assert set(sd_out.keys()) == set(ref_out.keys())
    assert set(sd_loss.out_keys) == set(ref_loss.out_keys)
    for key in ref_out.keys():
        assert torch.equal(sd_out[key], ref_out[key]), key
    sd_total = sd_out["loss_objective"] + sd_out["loss_critic"] + sd_out["loss_entropy"]
    ref_total = ref_out["loss_objective"] + ref_out["loss_critic"] + ref_out["loss_entropy"]
    for got, want in zip(
        grads(sd_total, torch.nn.ModuleList([actor, critic])),
        grads(ref_total, torch.nn.ModuleList([ref_actor, ref_critic])),
        strict=True,
    ):
        assert torch.equal(got, want)


def test_without_diagnostics_dropout_keeps_its_losses_and_torchrl_statistics():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    loss = SDClipPPOLoss(
        actor,
        critic,
        delta=0.3,
        normalize_advantage=True,
        loss_critic_type="l2",
        critic_coeff=0.5,
        entropy_bonus=False,
        diagnostics=False,
    )
    out = loss(batch)
    assert not set(out.keys()) & SAMPLE_DROPOUT_DIAGNOSTICS
    assert not set(loss.out_keys) & SAMPLE_DROPOUT_DIAGNOSTICS
    assert set(loss.out_keys) <= set(out.keys())

    ratio, keep, advantage, value, _ = hand_terms(actor, critic, batch, 0.3)
    assert 0 < keep.sum() < keep.numel(), "the batch must drop some samples and keep some"
    expected_objective, _ = hand_clip_ppo(ratio, keep, advantage)
    expected_critic = (
        0.5 * ((value - batch["value_target"].squeeze(-1)) ** 2 * keep).sum() / keep.sum()
    )
    torch.testing.assert_close(out["loss_objective"], expected_objective)
    torch.testing.assert_close(out["loss_critic"], expected_critic)
    # TorchRL's statistics over every sample, not over the log-ratios the mask set to 0
    r = ratio.detach()
    clipped = (r < 1 - EPS) | (r > 1 + EPS)
    torch.testing.assert_close(out["clip_fraction"], clipped.float().mean())
    torch.testing.assert_close(out["max_ratio"], r.max())
    torch.testing.assert_close(out["mean_ratio"], r.mean())
    torch.testing.assert_close(out["ESS"], r.sum() ** 2 / (r.numel() * (r**2).sum()))
    # TorchRL's estimate E[log pi_old - log pi], every sample's (not recomputed under dropout)
    torch.testing.assert_close(out["kl_approx"], (-r.log()).mean())


@pytest.mark.parametrize("loss_class", [SDClipPPOLoss, SDESPOLoss])
def test_diagnostics_must_be_a_bool(loss_class):
    with pytest.raises(ValueError, match="diagnostics"):
        loss_class(make_actor("normal"), make_critic(), diagnostics="no")


def test_without_diagnostics_dropout_adds_no_output_entry_to_torchrl():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    sd_out = SDESPOLoss(actor, critic, delta=0.25, diagnostics=False)(batch.clone())
    ref_out = PPOLoss(copy.deepcopy(actor), copy.deepcopy(critic))(batch.clone())
    # PPOLoss reports no ESS: neither does SDESPOLoss without its diagnostics
    assert set(sd_out.keys()) == set(ref_out.keys())
