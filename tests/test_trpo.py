"""TRPO and SD-TRPO (the paper's Section 4.3): the natural-gradient pieces and ``SDTRPOLoss``.

Every expected value is computed here by hand from the equations, with torch on small tensors.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
from conftest import make_actor, make_batch, make_critic
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import distributions as d
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from torchrl_sd import SDTRPOLoss, conjugate_gradient
from torchrl_sd.natural_gradient import trust_region_step


def make_sampled_batch(actor, **kwargs):
    """``make_batch`` with actions drawn from the policy (its default is the deterministic mode)."""
    with set_exploration_type(ExplorationType.RANDOM):
        return make_batch(actor, **kwargs)


MAX_KL = 0.01
DAMPING = 0.1


# -- hand-written helpers -----------------------------------------------------------------


def standardize(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``(x - mean) / std`` with the mean and the unbiased std over ``mask`` (all by default)."""
    kept = x if mask is None else x[mask]
    return (x - kept.mean()) / kept.std()


@torch.no_grad()
def policy(actor, batch):
    return actor.get_dist(batch.clone())


@torch.no_grad()
def hand_surrogate(actor, batch, mask=None):
    """``mean_m(r * A_norm)`` with ``r = exp(log pi(a|s) - stored log-prob)``."""
    log_prob = policy(actor, batch).log_prob(batch["action"])
    ratio = (log_prob - batch["action_log_prob"]).exp()
    advantage = standardize(batch["advantage"].squeeze(-1), mask)
    gain = ratio * advantage
    return gain.mean() if mask is None else gain[mask].mean()


def hand_mean_kl(old_dist, new_dist):
    return d.kl_divergence(old_dist, new_dist).mean()


def param_copy(module):
    return [p.detach().clone() for p in module.parameters()]


def assert_params_close(module, expected, **kwargs):
    for p, q in zip(module.parameters(), expected, strict=True):
        torch.testing.assert_close(p.detach(), q, **kwargs)


def params_equal(module, expected):
    return all(
        torch.equal(p.detach(), q) for p, q in zip(module.parameters(), expected, strict=True)
    )


# -- conjugate gradient and the trust-region scaling -----------------------------------------


def spd_system(n: int = 6, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    m = torch.randn(n, n, generator=generator, dtype=torch.float64)
    a = m @ m.T + torch.eye(n, dtype=torch.float64)
    b = torch.randn(n, generator=generator, dtype=torch.float64)
    return a, b


def test_conjugate_gradient_solves_spd_system():
    a, b = spd_system()
    x = conjugate_gradient(lambda v: a @ v, b, iterations=10)
    torch.testing.assert_close(a @ x, b, rtol=0, atol=1e-5)
    torch.testing.assert_close(x, torch.linalg.solve(a, b), rtol=1e-4, atol=1e-5)


def test_conjugate_gradient_one_iteration_is_steepest_descent():
    a, b = spd_system(seed=1)
    x = conjugate_gradient(lambda v: a @ v, b, iterations=1)
    expected = (b @ b) / (b @ a @ b) * b
    torch.testing.assert_close(x, expected, rtol=1e-12, atol=1e-12)
    # and it is not yet the solution: one iteration is genuinely a single step
    assert not torch.allclose(a @ x, b, atol=1e-3)


def test_conjugate_gradient_counts_matrix_products():
    a, b = spd_system(seed=2)
    calls = []

    def matvec(v):
        calls.append(1)
        return a @ v

    conjugate_gradient(matvec, b, iterations=3, residual_tol=0.0)
    assert len(calls) == 3


def test_trust_region_step_scaling():
    generator = torch.Generator().manual_seed(3)
    a, _ = spd_system(n=4, seed=3)
    x = torch.randn(4, generator=generator, dtype=torch.float64)
    for max_kl in (0.01, 0.001):
        s = trust_region_step(x, a @ x, max_kl)
        expected = x * math.sqrt(2 * max_kl / float(x @ a @ x))
        torch.testing.assert_close(s, expected, rtol=1e-12, atol=1e-15)
        # the quadratic KL model of the step equals max_kl: s.F.s / 2 = max_kl
        torch.testing.assert_close(0.5 * s @ a @ s, torch.tensor(max_kl, dtype=torch.float64))


# -- the update on every distribution family ----------------------------------------------


def test_update_actor_trust_region_and_improvement(distribution):
    actor = make_actor(distribution)
    batch = make_sampled_batch(actor)
    loss = SDTRPOLoss(actor, make_critic(), rho=None, max_kl=MAX_KL)

    old_dist = policy(actor, batch)
    old_surrogate = hand_surrogate(actor, batch)
    start = param_copy(actor)

    info = loss.update_actor(batch)

    new_dist = policy(actor, batch)
    kl = hand_mean_kl(old_dist, new_dist)
    assert bool(info["step_accepted"])
    assert kl <= 1.5 * MAX_KL
    assert kl > 0
    torch.testing.assert_close(info["kl"], kl, rtol=1e-5, atol=1e-7)
    new_surrogate = hand_surrogate(actor, batch)
    assert new_surrogate >= old_surrogate
    torch.testing.assert_close(
        info["surrogate_improvement"], new_surrogate - old_surrogate, rtol=1e-4, atol=1e-6
    )
    assert not params_equal(actor, start)
    assert float(info["kept_fraction"]) == 1.0
    assert info["sample_dropout_mask"].shape == batch.shape
    assert bool(info["sample_dropout_mask"].all())
    # the input is left alone: no mask is written into it
    assert "sample_dropout_mask" not in batch.keys()


def test_update_actor_rejects_a_step_that_cannot_improve(distribution):
    """With every advantage equal the standardised advantage is 0: no step is accepted."""
    actor = make_actor(distribution)
    batch = make_sampled_batch(actor)
    batch["advantage"] = torch.ones_like(batch["advantage"])
    loss = SDTRPOLoss(actor, make_critic(), rho=None, max_kl=MAX_KL)
    start = param_copy(actor)
    info = loss.update_actor(batch)
    assert not bool(info["step_accepted"])
    assert params_equal(actor, start)
    assert float(info["kl"]) == 0.0
    assert all(v.isfinite().all() for v in info.values() if v.is_floating_point())


# -- the exact natural-gradient step on a tiny policy -------------------------------------


def tiny_setup(n: int = 32, seed: int = 5):
    """A linear Gaussian policy ``Linear(1 -> 2)`` (4 parameters), in float64, and a batch."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(1, 2), NormalParamExtractor()).double()
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )
    critic = ValueOperator(torch.nn.Linear(1, 1).double(), in_keys=["observation"])
    generator = torch.Generator().manual_seed(seed)
    observation = torch.randn(n, 1, generator=generator, dtype=torch.float64)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = actor(TensorDict({"observation": observation}, batch_size=[n]))
    noise = 0.3 * torch.randn(n, generator=generator, dtype=torch.float64)
    data["action_log_prob"] = data["action_log_prob"] + noise
    data["advantage"] = torch.randn(n, 1, generator=generator, dtype=torch.float64)
    data["value_target"] = torch.randn(n, 1, generator=generator, dtype=torch.float64)
    return net, actor, critic, data


class HandTRPO:
    """TRPO's step from the exact Fisher matrix (the Hessian of the mean KL) of a tiny net."""

    def __init__(self, net, data):
        self.net = net
        self.names = [name for name, _ in net.named_parameters()]
        self.shapes = [p.shape for _, p in net.named_parameters()]
        self.theta0 = torch.cat([p.detach().reshape(-1) for p in net.parameters()])
        self.observation = data["observation"]
        self.action = data["action"]
        self.stored_log_prob = data["action_log_prob"]
        self.advantage = data["advantage"].squeeze(-1)
        with torch.no_grad():
            self.old = self.dist(self.theta0)

    def unflatten(self, theta):
        out, offset = {}, 0
        for name, shape in zip(self.names, self.shapes, strict=True):
            out[name] = theta[offset : offset + shape.numel()].view(shape)
            offset += shape.numel()
        return out

    def dist(self, theta):
        loc, scale = torch.func.functional_call(
            self.net, self.unflatten(theta), (self.observation,)
        )
        return d.Independent(d.Normal(loc, scale), 1)

    def per_sample_kl(self, theta):
        return d.kl_divergence(self.old, self.dist(theta))

    def step(self, max_kl, mask=None):
        mask = torch.ones_like(self.advantage, dtype=torch.bool) if mask is None else mask
        advantage = standardize(self.advantage, mask)

        def surrogate(theta):
            ratio = (self.dist(theta).log_prob(self.action) - self.stored_log_prob).exp()
            return (ratio * advantage)[mask].mean()

        def mean_kl(theta):
            return self.per_sample_kl(theta).mean()

        g = torch.autograd.functional.jacobian(surrogate, self.theta0)
        fisher = torch.autograd.functional.hessian(mean_kl, self.theta0)
        damped = fisher + DAMPING * torch.eye(len(self.theta0), dtype=fisher.dtype)
        x = torch.linalg.solve(damped, g)
        return x * torch.sqrt(2 * max_kl / (x @ damped @ x))


def test_plain_trpo_step_matches_exact_natural_gradient():
    net, actor, critic, data = tiny_setup()
    assert sum(p.numel() for p in net.parameters()) <= 10
    hand = HandTRPO(net, data)
    expected = hand.theta0 + hand.step(MAX_KL)

    loss = SDTRPOLoss(actor, critic, rho=None, max_kl=MAX_KL)
    info = loss.update_actor(data)

    assert bool(info["step_accepted"])
    assert int(info["line_search_steps"]) == 1
    theta = torch.cat([p.detach().reshape(-1) for p in net.parameters()])
    torch.testing.assert_close(theta, expected, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(
        info["kl"], hand.per_sample_kl(expected).mean(), rtol=1e-6, atol=1e-10
    )


def test_sd_trpo_step_matches_exact_masked_natural_gradient():
    """Eq. ``kl_based_dropout_indicator``: full step, per-sample KL to the trial policy, mask KL_i < rho, masked step."""
    net, actor, critic, data = tiny_setup()
    hand = HandTRPO(net, data)
    trial = hand.theta0 + hand.step(MAX_KL)
    with torch.no_grad():
        trial_kl = hand.per_sample_kl(trial)
    ordered = trial_kl.sort().values
    middle = len(ordered) // 2
    rho = float(ordered[middle - 1] + ordered[middle]) / 2  # half the samples pass
    mask = trial_kl < rho
    assert 0 < int(mask.sum()) < len(mask)
    expected = hand.theta0 + hand.step(MAX_KL, mask)

    loss = SDTRPOLoss(actor, critic, rho=rho, max_kl=MAX_KL)
    info = loss.update_actor(data)

    assert torch.equal(info["sample_dropout_mask"], mask)
    torch.testing.assert_close(info["kept_fraction"], mask.double().mean())
    assert bool(info["step_accepted"])
    assert int(info["line_search_steps"]) == 1
    theta = torch.cat([p.detach().reshape(-1) for p in net.parameters()])
    torch.testing.assert_close(theta, expected, rtol=1e-4, atol=1e-7)
    # the masked step is not the plain one
    assert not torch.allclose(theta, trial, rtol=1e-3, atol=1e-5)


def hand_surrogate_at(hand, theta, mask=None):
    """``mean_m(r * A_norm)`` at ``theta``, the advantages standardised over ``mask``."""
    mask = torch.ones_like(hand.advantage, dtype=torch.bool) if mask is None else mask
    with torch.no_grad():
        ratio = (hand.dist(theta).log_prob(hand.action) - hand.stored_log_prob).exp()
    return (ratio * standardize(hand.advantage, mask))[mask].mean()


def test_line_search_backtracks_to_the_first_point_inside_the_bound():
    """TRPO's line search (eq. ``obj_trpo``): trial k is theta0 + c^k s; the first with mean KL <= tol * max_kl that improves."""
    net, actor, critic, data = tiny_setup()
    hand = HandTRPO(net, data)
    step = hand.step(MAX_KL)
    coeff, tolerance = 0.8, 0.3
    old_surrogate = hand_surrogate_at(hand, hand.theta0)
    for k in range(10):
        theta = hand.theta0 + coeff**k * step
        with torch.no_grad():
            kl = hand.per_sample_kl(theta).mean()
        if kl <= tolerance * MAX_KL and hand_surrogate_at(hand, theta) > old_surrogate:
            break
    assert k >= 2, "the hand line search must backtrack past the first step"

    loss = SDTRPOLoss(
        actor, critic, rho=None, max_kl=MAX_KL, backtrack_coeff=coeff, kl_tolerance=tolerance
    )
    info = loss.update_actor(data)

    assert bool(info["step_accepted"])
    assert int(info["line_search_steps"]) == k + 1
    flat = torch.cat([p.detach().reshape(-1) for p in net.parameters()])
    torch.testing.assert_close(flat, theta, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(info["kl"], kl, rtol=1e-4, atol=1e-10)
    torch.testing.assert_close(
        info["surrogate_improvement"], hand_surrogate_at(hand, theta) - old_surrogate
    )


def test_line_search_restores_the_parameters_after_the_last_failed_trial():
    net, actor, critic, data = tiny_setup()
    hand = HandTRPO(net, data)
    step = hand.step(MAX_KL)
    coeff, tolerance, trials = 0.9, 0.3, 3
    for k in range(trials):  # every trial is outside the bound
        with torch.no_grad():
            kl = hand.per_sample_kl(hand.theta0 + coeff**k * step).mean()
        assert kl > tolerance * MAX_KL, k
    start = param_copy(actor)

    loss = SDTRPOLoss(
        actor,
        critic,
        rho=None,
        max_kl=MAX_KL,
        backtrack_coeff=coeff,
        kl_tolerance=tolerance,
        line_search_steps=trials,
    )
    info = loss.update_actor(data)

    assert not bool(info["step_accepted"])
    assert int(info["line_search_steps"]) == trials
    assert params_equal(actor, start)
    assert float(info["kl"]) == 0.0
    assert float(info["surrogate_improvement"]) == 0.0


def test_update_diagnostics_are_those_of_the_update_after_its_step():
    """The ratio range, surrogate and ESS of update_actor are over its KL mask, after the step.

    The forward pass masks with the ``(r - 1) - log r`` estimator against the behaviour policy;
    on this batch that keeps other samples, so diagnostics taken from it would differ.
    """
    net, actor, critic, data = tiny_setup()
    hand = HandTRPO(net, data)
    with torch.no_grad():
        trial_kl = hand.per_sample_kl(hand.theta0 + hand.step(MAX_KL))
    ordered = trial_kl.sort().values
    rho = float(ordered[15] + ordered[16]) / 2  # half of the 32 samples pass
    mask = trial_kl < rho

    loss = SDTRPOLoss(actor, critic, rho=rho, max_kl=MAX_KL)
    info = loss.update_actor(data)
    assert bool(info["step_accepted"])
    assert torch.equal(info["sample_dropout_mask"], mask)

    theta = torch.cat([p.detach().reshape(-1) for p in net.parameters()])
    with torch.no_grad():
        log_ratio = hand.dist(theta).log_prob(hand.action) - hand.stored_log_prob
    ratio = log_ratio.exp()
    gain = (ratio * standardize(hand.advantage, mask))[mask]
    kept_ratio = ratio[mask]
    estimator_mask = (ratio - 1) - log_ratio < rho
    assert not torch.equal(estimator_mask, mask)

    def close(key, expected):
        torch.testing.assert_close(info[key], expected.to(info[key].dtype), msg=key)

    close("loss_objective", -gain.mean())
    close("kept_surrogate_variance", gain.var(unbiased=False))
    close("kept_fraction", mask.double().mean())
    close("kept_ratio_max", kept_ratio.max())
    close("kept_ratio_min", kept_ratio.min())
    close("kept_ESS", kept_ratio.sum() ** 2 / (mask.sum() * (kept_ratio**2).sum()))
    close("ratio_mean_bias", ratio.mean() - 1)
    close("ratio_deviation", (ratio - 1).abs().mean())
    close("kl_approx", -log_ratio.mean())


# -- SD-TRPO on the shared fixtures ---------------------------------------------------------

RHO = 0.01  # with max_kl = 0.01 on the shared batch, some but not all samples pass


def test_sd_trpo_mask_is_kl_to_the_full_step(distribution):
    """The mask is ``KL(pi_old || pi_full) < rho`` where pi_full is plain TRPO's first step."""
    actor = make_actor(distribution)
    batch = make_sampled_batch(actor)
    plain_actor = copy.deepcopy(actor)
    old_dist = policy(actor, batch)

    plain = SDTRPOLoss(plain_actor, make_critic(), rho=None, max_kl=MAX_KL)
    plain_info = plain.update_actor(batch)
    assert int(plain_info["line_search_steps"]) == 1  # the first trial point is the full step
    expected_mask = d.kl_divergence(old_dist, policy(plain_actor, batch)) < RHO

    sd = SDTRPOLoss(actor, make_critic(), rho=RHO, max_kl=MAX_KL)
    info = sd.update_actor(batch)
    assert 0 < float(info["kept_fraction"]) < 1
    assert torch.equal(info["sample_dropout_mask"], expected_mask)
    torch.testing.assert_close(info["kept_fraction"], expected_mask.float().mean())


def test_sd_trpo_differs_from_trpo_and_ignores_dropped_samples(distribution):
    start_actor = make_actor(distribution)
    batch = make_sampled_batch(start_actor)
    start = param_copy(start_actor)

    plain_actor = copy.deepcopy(start_actor)
    SDTRPOLoss(plain_actor, make_critic(), rho=None, max_kl=MAX_KL).update_actor(batch)

    sd_actor = copy.deepcopy(start_actor)
    old_dist = policy(sd_actor, batch)
    info = SDTRPOLoss(sd_actor, make_critic(), rho=RHO, max_kl=MAX_KL).update_actor(batch)
    mask = info["sample_dropout_mask"]
    assert 0 < float(info["kept_fraction"]) < 1
    assert bool(info["step_accepted"])
    assert not params_equal(sd_actor, start)
    assert not all(
        torch.allclose(p, q, rtol=1e-4, atol=1e-6)
        for p, q in zip(sd_actor.parameters(), plain_actor.parameters(), strict=True)
    )
    # the accepted step respects the trust region and improves the masked surrogate
    assert hand_mean_kl(old_dist, policy(sd_actor, batch)) <= 1.5 * MAX_KL
    assert hand_surrogate(sd_actor, batch, mask) >= hand_surrogate(start_actor, batch, mask)

    # a precomputed mask is used as is: the same mask gives the same update
    masked_batch = batch.clone()
    masked_batch["sample_dropout_mask"] = mask.clone()
    same_actor = copy.deepcopy(start_actor)
    SDTRPOLoss(same_actor, make_critic(), rho=RHO, max_kl=MAX_KL).update_actor(masked_batch)
    assert_params_close(same_actor, [p.detach() for p in sd_actor.parameters()])

    # huge advantages on the dropped samples change nothing
    generator = torch.Generator().manual_seed(11)
    wild_batch = masked_batch.clone()
    huge = 1e6 * torch.randn(batch.shape[0], 1, generator=generator)
    wild_batch["advantage"] = torch.where(mask.unsqueeze(-1), batch["advantage"], huge)
    assert not torch.equal(wild_batch["advantage"], batch["advantage"])
    wild_actor = copy.deepcopy(start_actor)
    wild_info = SDTRPOLoss(wild_actor, make_critic(), rho=RHO, max_kl=MAX_KL).update_actor(
        wild_batch
    )
    assert torch.equal(wild_info["sample_dropout_mask"], mask)
    assert_params_close(wild_actor, [p.detach() for p in same_actor.parameters()])

    # whereas the same huge values on a kept sample do change the update
    kept_index = int(mask.nonzero()[0])
    control_batch = masked_batch.clone()
    control_batch["advantage"][kept_index] = 1e6
    control_actor = copy.deepcopy(start_actor)
    SDTRPOLoss(control_actor, make_critic(), rho=RHO, max_kl=MAX_KL).update_actor(control_batch)
    assert not all(
        torch.allclose(p, q, rtol=1e-4, atol=1e-6)
        for p, q in zip(control_actor.parameters(), same_actor.parameters(), strict=True)
    )


def test_update_actor_ignores_invalid_samples(distribution):
    """``("collector", "mask")`` removes samples from the surrogate, the KL and the mask."""
    start_actor = make_actor(distribution)
    batch = make_sampled_batch(start_actor)
    valid = torch.arange(batch.shape[0]) % 4 != 0
    padded = batch.clone()
    padded["collector", "mask"] = valid
    padded["advantage"] = torch.where(valid.unsqueeze(-1), batch["advantage"], 1e6)

    for rho in (None, RHO):
        subset_actor = copy.deepcopy(start_actor)
        subset_info = SDTRPOLoss(subset_actor, make_critic(), rho=rho).update_actor(batch[valid])
        padded_actor = copy.deepcopy(start_actor)
        padded_info = SDTRPOLoss(padded_actor, make_critic(), rho=rho).update_actor(padded)
        assert bool(padded_info["step_accepted"])
        assert not bool(padded_info["sample_dropout_mask"][~valid].any())
        assert torch.equal(
            padded_info["sample_dropout_mask"][valid], subset_info["sample_dropout_mask"]
        )
        torch.testing.assert_close(padded_info["kept_fraction"], subset_info["kept_fraction"])
        assert_params_close(padded_actor, [p.detach() for p in subset_actor.parameters()])
        old_dist = policy(start_actor, batch[valid])
        kl = hand_mean_kl(old_dist, policy(padded_actor, batch[valid]))
        torch.testing.assert_close(padded_info["kl"], kl, rtol=1e-5, atol=1e-7)


# -- on_empty -------------------------------------------------------------------------------


def test_on_empty_skip_takes_no_step(distribution):
    actor = make_actor(distribution)
    batch = make_sampled_batch(actor)
    batch["sample_dropout_mask"] = torch.zeros(batch.shape, dtype=torch.bool)
    start = param_copy(actor)
    loss = SDTRPOLoss(actor, make_critic(), rho=RHO, max_kl=MAX_KL, on_empty="skip")
    info = loss.update_actor(batch)
    assert not bool(info["step_accepted"])
    assert params_equal(actor, start)
    for key, value in info.items():
        if value.is_floating_point():
            assert not value.isnan().any(), key
    assert float(info["kept_fraction"]) == 0.0
    assert not bool(info["sample_dropout_mask"].any())


def test_on_empty_keep_all_is_plain_trpo(distribution):
    start_actor = make_actor(distribution)
    batch = make_sampled_batch(start_actor)

    plain_actor = copy.deepcopy(start_actor)
    SDTRPOLoss(plain_actor, make_critic(), rho=None, max_kl=MAX_KL).update_actor(batch)

    empty_batch = batch.clone()
    empty_batch["sample_dropout_mask"] = torch.zeros(batch.shape, dtype=torch.bool)
    keep_actor = copy.deepcopy(start_actor)
    loss = SDTRPOLoss(keep_actor, make_critic(), rho=RHO, max_kl=MAX_KL, on_empty="keep_all")
    info = loss.update_actor(empty_batch)
    assert bool(info["step_accepted"])
    assert float(info["kept_fraction"]) == 1.0
    assert not params_equal(keep_actor, param_copy(start_actor))
    assert_params_close(keep_actor, [p.detach() for p in plain_actor.parameters()])


# -- forward --------------------------------------------------------------------------------


def test_forward_losses_by_hand(distribution):
    actor = make_actor(distribution)
    critic = make_critic()
    batch = make_sampled_batch(actor)
    loss = SDTRPOLoss(actor, critic, rho=None, max_kl=MAX_KL)
    out = loss(batch)

    torch.testing.assert_close(out["loss_objective"], -hand_surrogate(actor, batch))
    with torch.no_grad():
        value = critic(batch.clone())["state_value"]
    torch.testing.assert_close(out["loss_critic"], ((value - batch["value_target"]) ** 2).mean())
    assert "loss_entropy" not in out.keys()

    out["loss_critic"].backward()
    for p in critic.parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0
    for p in actor.parameters():
        assert p.grad is None or not p.grad.any()
    for p in loss.actor_network_params.values(True, True):
        assert p.grad is None or not p.grad.any()


def test_forward_on_empty_skip_is_exactly_zero(distribution):
    actor = make_actor(distribution)
    batch = make_sampled_batch(actor)
    batch["sample_dropout_mask"] = torch.zeros(batch.shape, dtype=torch.bool)
    loss = SDTRPOLoss(actor, make_critic(), rho=RHO, on_empty="skip")
    out = loss(batch)
    assert float(out["loss_objective"].detach()) == 0.0
    out["loss_objective"].backward()
    for p in loss.actor_network_params.values(True, True):
        # a gradient arrives, and it is exactly zero: the surrogate is selected away, not cut off
        assert p.grad is not None
        assert p.grad.isfinite().all() and not p.grad.any()


# -- arguments ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"rho": 0.0}, "rho"),
        ({"rho": -0.01}, "rho"),
        ({"max_kl": 0.0}, "max_kl"),
        ({"max_kl": -1.0}, "max_kl"),
        ({"max_kl": None}, "max_kl"),
        ({"backtrack_coeff": 0.0}, "backtrack_coeff"),
        ({"backtrack_coeff": 1.0}, "backtrack_coeff"),
        ({"backtrack_coeff": 1.5}, "backtrack_coeff"),
        ({"cg_iterations": 0}, "cg_iterations"),
        ({"on_empty": "x"}, "on_empty"),
    ],
)
def test_bad_arguments_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        SDTRPOLoss(make_actor("normal"), make_critic(), **kwargs)


# -- functional=False ---------------------------------------------------------------------


def test_functional_false_gives_the_same_update(distribution):
    start_actor = make_actor(distribution)
    batch = make_sampled_batch(start_actor)
    results = []
    for functional in (True, False):
        actor = copy.deepcopy(start_actor)
        loss = SDTRPOLoss(actor, make_critic(), rho=RHO, max_kl=MAX_KL, functional=functional)
        info = loss.update_actor(batch)
        assert bool(info["step_accepted"])
        results.append((param_copy(actor), info))
    (functional_params, functional_info), (plain_params, plain_info) = results
    assert not all(
        torch.equal(p, q) for p, q in zip(plain_params, param_copy(start_actor), strict=True)
    )
    for p, q in zip(functional_params, plain_params, strict=True):
        torch.testing.assert_close(p, q)
    assert torch.equal(functional_info["sample_dropout_mask"], plain_info["sample_dropout_mask"])
    torch.testing.assert_close(functional_info["kl"], plain_info["kl"])


# -- criteria beyond the paper on the per-state KL -----------------------------------------------


def test_kl_quantile_mask_by_hand():
    from torchrl_sd import kl_quantile_dropout_mask

    kl = torch.tensor([0.03, 0.0, 0.01, 0.02, 0.05])
    valid = torch.tensor([True, True, True, True, False])
    # 4 valid states, ceil(0.5 * 4) = 2 kept: the KLs 0.0 and 0.01
    expected = torch.tensor([False, True, True, False, False])
    assert torch.equal(kl_quantile_dropout_mask(kl, 0.5, valid) & valid, expected)
    # ceil(0.6 * 5) = 3 of all five: 0.0, 0.01, 0.02
    assert torch.equal(
        kl_quantile_dropout_mask(kl, 0.6), torch.tensor([False, True, True, True, False])
    )


def test_sd_trpo_quantile_is_the_fixed_rho_mask_that_keeps_as_many():
    """QuantileThreshold(q) keeps the ceil(q n) states of smallest trial KL: the fixed-rho mask
    at the rho that keeps that many."""
    from torchrl_sd import QuantileThreshold

    actor = make_actor("normal")
    batch = make_sampled_batch(actor, n=64)
    # on_empty="skip": a rho that keeps nothing keeps nothing, so the count grows with rho
    settings = dict(max_kl=MAX_KL, on_empty="skip")
    quantile = SDTRPOLoss(actor, make_critic(), rho=QuantileThreshold(0.5), **settings)
    mask = quantile.dropout_mask(batch)
    assert int(mask.sum()) == 32

    def fixed_mask(rho: float) -> torch.Tensor:
        return SDTRPOLoss(actor, make_critic(), rho=rho, **settings).dropout_mask(batch)

    low, high = 1e-12, 1.0  # bisect on log rho for 32 kept
    for _ in range(80):
        middle = math.sqrt(low * high)
        kept = int(fixed_mask(middle).sum())
        if kept == 32:
            break
        low, high = (middle, high) if kept < 32 else (low, middle)
    assert torch.equal(fixed_mask(middle), mask)


def test_sd_trpo_adaptive_rho_moves_once_per_update_and_not_in_forward():
    from torchrl_sd import AdaptiveThreshold, adapted_threshold

    actor = make_actor("normal")
    batch = make_sampled_batch(actor, n=64)
    criterion = AdaptiveThreshold(0.005, target=0.9)
    # on_empty="skip": the update's mask is the criterion's, whatever it keeps
    loss = SDTRPOLoss(actor, make_critic(), rho=criterion, max_kl=MAX_KL, on_empty="skip")
    assert "rho.delta" in loss.state_dict()
    loss(batch)  # the forward reads the criterion only
    assert float(criterion.delta) == pytest.approx(0.005)
    info = loss.update_actor(batch)
    kept = info["sample_dropout_mask"].float().mean()
    assert float(kept) < 0.9 / 1.5  # half the trust region's mean KL drops many states ...
    expected = adapted_threshold(torch.tensor(0.005), 1 - kept, 0.1, loosen_when_above=True)
    assert float(criterion.delta) == pytest.approx(float(expected))  # ... so rho grows, once
    assert float(criterion.delta) == pytest.approx(0.0075)
    resumed = SDTRPOLoss(
        copy.deepcopy(actor), make_critic(), rho=AdaptiveThreshold(0.005, target=0.9)
    )
    resumed.load_state_dict(loss.state_dict())  # the reached rho is restored with the loss
    assert torch.equal(resumed.rho.delta, criterion.delta)


@pytest.mark.parametrize(
    "make",
    [
        lambda: __import__("torchrl_sd").VarianceTargetThreshold(1.0),
        lambda: __import__("torchrl_sd").AdaptiveThreshold(
            0.01, target=1.0, measure="surrogate_variance"
        ),
    ],
)
def test_sd_trpo_refuses_a_criterion_that_does_not_read_a_kl(make):
    actor = make_actor("normal")
    with pytest.raises(ValueError, match="does not apply to SD-TRPO's per-state KL"):
        SDTRPOLoss(actor, make_critic(), rho=make())
