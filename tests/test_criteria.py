"""Dropout criteria that read the ratio distribution, against the definitions worked by hand."""

import math

import pytest
import torch

from torchrl_sd.masks import (
    adapted_threshold,
    quantile_dropout_mask,
    ratio_deviation,
    ratio_dropout_mask,
    variance_target_dropout_mask,
)

SIDES = ("both", "left", "right")


def deviation_by_hand(r: float, side: str) -> float:
    if side == "both":
        return abs(r - 1)
    return max(1 - r, 0.0) if side == "left" else max(r - 1, 0.0)


def sample(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    log_ratio = 0.4 * torch.randn(n, generator=generator, dtype=torch.float64)
    advantage = torch.randn(n, generator=generator, dtype=torch.float64)
    valid = torch.rand(n, generator=generator) > 0.2
    return log_ratio, advantage, valid


@pytest.mark.parametrize("side", SIDES)
def test_ratio_deviation_is_the_side_s_distance_and_matches_the_fixed_mask(side):
    log_ratio, _, _ = sample(50, 0)
    by_hand = [deviation_by_hand(r, side) for r in log_ratio.exp().tolist()]
    assert ratio_deviation(log_ratio, side).tolist() == pytest.approx(by_hand, abs=1e-12)
    for delta in (0.05, 0.2, 0.5):
        assert torch.equal(
            ratio_dropout_mask(log_ratio, delta, side), ratio_deviation(log_ratio, side) < delta
        )


def quantile_mask_by_hand(log_ratio, q, side, valid):
    deviations = [deviation_by_hand(r, side) for r in log_ratio.exp().tolist()]
    in_scope = sorted(d for d, v in zip(deviations, valid.tolist(), strict=True) if v)
    threshold = in_scope[math.ceil(q * len(in_scope)) - 1]
    return [d <= threshold or d == 0 for d in deviations]


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("q", [0.1, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("use_valid", [False, True])
def test_quantile_mask_keeps_the_least_deviating_share(side, q, use_valid):
    log_ratio, _, valid = sample(64, 1)
    valid = valid if use_valid else torch.ones(64, dtype=torch.bool)
    mask = quantile_dropout_mask(log_ratio, q, side, valid if use_valid else None)
    assert mask.tolist() == quantile_mask_by_hand(log_ratio, q, side, valid)
    if side == "both":  # continuous deviations: exactly ceil(q * n) valid samples are kept
        assert int((mask & valid).sum()) == math.ceil(q * int(valid.sum()))


def test_quantile_mask_is_scale_free_unlike_a_fixed_delta():
    """The same share is dropped whether the ratios deviate by 1% or by 50%."""
    base = torch.linspace(-1, 1, 100, dtype=torch.float64)
    for scale in (0.01, 0.5):
        assert int(quantile_dropout_mask(scale * base, 0.8).sum()) == 80
    assert int(ratio_dropout_mask(0.01 * base, 0.1).sum()) == 100


def variance_mask_by_hand(log_ratio, advantage, target, side, valid):
    ratios, advantages = log_ratio.exp().tolist(), advantage.tolist()
    ranked = sorted(
        (i for i in range(len(ratios)) if valid[i]),
        key=lambda i: (deviation_by_hand(ratios[i], side), i),
    )
    best = 1
    for m in range(1, len(ranked) + 1):
        x = [ratios[i] * advantages[i] for i in ranked[:m]]
        mean = sum(x) / m
        if sum(v * v for v in x) / m - mean * mean <= target:
            best = m
    kept = set(ranked[:best])
    return [i in kept or not valid[i] for i in range(len(ratios))]


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("target", [0.5, 1.0, 2.0])
@pytest.mark.parametrize("use_valid", [False, True])
def test_variance_target_mask_is_the_longest_prefix_within_the_target(side, target, use_valid):
    log_ratio, advantage, valid = sample(40, 2)
    log_ratio = 2.5 * log_ratio  # ratios from about 0.1 to 10: the target binds
    valid = valid if use_valid else torch.ones(40, dtype=torch.bool)
    mask = variance_target_dropout_mask(
        log_ratio, advantage, target, side, valid if use_valid else None
    )
    assert mask.tolist() == variance_mask_by_hand(log_ratio, advantage, target, side, valid)


def test_variance_target_mask_meets_the_target_and_keeps_all_when_it_can():
    log_ratio, advantage, _ = sample(200, 3)
    x = log_ratio.exp() * advantage
    kept = variance_target_dropout_mask(log_ratio, advantage, target=0.5)
    assert 0 < int(kept.sum()) < 200
    assert float(x[kept].var(unbiased=False)) <= 0.5
    generous = float(x.var(unbiased=False)) + 1
    assert bool(variance_target_dropout_mask(log_ratio, advantage, target=generous).all())


def test_criteria_keep_shape_and_trace_into_one_graph():
    log_ratio, advantage, valid = sample(24, 4)
    log_ratio, advantage, valid = (t.reshape(4, 6) for t in (log_ratio, advantage, valid))

    def both(log_ratio, advantage, valid):
        return (
            quantile_dropout_mask(log_ratio, 0.75, "right", valid),
            variance_target_dropout_mask(log_ratio, advantage, 1.0, "both", valid),
        )

    compiled = torch.compile(both, fullgraph=True, backend="eager")
    for eager, traced in zip(
        both(log_ratio, advantage, valid), compiled(log_ratio, advantage, valid), strict=True
    ):
        assert eager.shape == (4, 6) and torch.equal(eager, traced)


@pytest.mark.parametrize("q", [0.0, 1.5, True, "half"])
def test_quantile_refuses_a_share_outside_zero_one(q):
    with pytest.raises(ValueError, match=rf"q must be a number in \(0, 1\], got {q!r}"):
        quantile_dropout_mask(torch.zeros(3), q)


@pytest.mark.parametrize("target", [0.0, -1.0, None, float("inf")])
def test_variance_target_refuses_a_non_positive_target(target):
    with pytest.raises(ValueError, match="target must be a positive"):
        variance_target_dropout_mask(torch.zeros(3), torch.ones(3), target)


@pytest.mark.parametrize("loosen_when_above", [True, False])
def test_adapted_threshold_follows_the_band_rule(loosen_when_above):
    target, factor, tolerance = 0.2, 2.0, 1.5
    for measured in (0.01, 0.1, 0.2, 0.29, 0.31, 5.0, float("nan")):
        if measured > tolerance * target:
            expected = 0.4 * factor if loosen_when_above else 0.4 / factor
        elif measured < target / tolerance:
            expected = 0.4 / factor if loosen_when_above else 0.4 * factor
        else:
            expected = 0.4
        got = adapted_threshold(
            torch.tensor(0.4),
            torch.tensor(measured),
            target,
            loosen_when_above=loosen_when_above,
            factor=factor,
            tolerance=tolerance,
        )
        assert float(got) == pytest.approx(expected), measured


def test_adapted_threshold_reaches_a_target_kept_fraction():
    """Steered by the dropped share, delta settles where about 10% of the ratios deviate."""
    generator = torch.Generator().manual_seed(5)
    delta = torch.tensor(1.0)
    for _ in range(200):
        log_ratio = 0.2 * torch.randn(512, generator=generator)
        dropped = 1 - ratio_dropout_mask(log_ratio, float(delta)).float().mean()
        delta = adapted_threshold(delta, dropped, 0.1, loosen_when_above=True, factor=1.05)
    kept = ratio_dropout_mask(0.2 * torch.randn(100_000, generator=generator), float(delta))
    assert 0.1 / 1.5 <= 1 - float(kept.float().mean()) <= 0.1 * 1.5


@pytest.mark.parametrize(
    ("name", "kwargs"), [("factor", {"factor": 1.0}), ("tolerance", {"tolerance": 0.5})]
)
def test_adapted_threshold_refuses_bad_steps(name, kwargs):
    with pytest.raises(ValueError, match=name):
        adapted_threshold(
            torch.tensor(1.0), torch.tensor(1.0), 1.0, loosen_when_above=True, **kwargs
        )


# -- the criteria inside the losses -------------------------------------------------------------

from conftest import make_actor, make_batch, make_critic  # noqa: E402

from torchrl_sd import (  # noqa: E402
    AdaptiveThreshold,
    QuantileThreshold,
    SDClipPPOLoss,
    SDESPOLoss,
    VarianceTargetThreshold,
)
from torchrl_sd.optim import MinibatchStep  # noqa: E402

EPS = 0.2


def clipped_objective_by_hand(actor, batch, keep_of):
    """-mean_kept(min(r A, clip(r) A)), A standardised over the kept samples; keep from r, A."""
    log_prob = actor.get_dist(batch).log_prob(batch["action"])
    ratio = (log_prob - batch["action_log_prob"]).exp()
    advantage = batch["advantage"].squeeze(-1)
    keep = torch.tensor(keep_of(ratio.detach().double(), advantage.double()))
    kept_advantage = advantage[keep]
    standardised = (advantage - kept_advantage.mean()) / kept_advantage.std()
    gain = torch.minimum(ratio * standardised, ratio.clamp(1 - EPS, 1 + EPS) * standardised)
    return -gain[keep].sum() / keep.sum(), keep


@pytest.mark.parametrize("side", SIDES)
def test_sd_ppo_with_the_quantile_criterion_is_the_masked_equation(side):
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor, n=64)
    loss = SDClipPPOLoss(
        actor, critic, delta=QuantileThreshold(0.75), side=side, normalize_advantage=True
    )
    out = loss(batch)
    expected, keep = clipped_objective_by_hand(
        actor,
        batch,
        lambda r, a: quantile_mask_by_hand(r.log(), 0.75, side, torch.ones(64, dtype=torch.bool)),
    )
    assert 0 < int(keep.sum()) < 64
    torch.testing.assert_close(out["loss_objective"], expected)
    torch.testing.assert_close(out["kept_fraction"], keep.float().mean())


def test_sd_ppo_with_the_variance_criterion_is_the_masked_equation():
    """The criterion ranks r A with A standardised over the valid samples (here: all)."""
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor, n=64, log_prob_noise=1.0)
    loss = SDClipPPOLoss(
        actor, critic, delta=VarianceTargetThreshold(1.0), normalize_advantage=True
    )
    out = loss(batch)

    def keep_of(r, advantage):
        standardised = (advantage - advantage.mean()) / advantage.std()
        return variance_mask_by_hand(
            r.log(), standardised, 1.0, "both", torch.ones(64, dtype=torch.bool)
        )

    expected, keep = clipped_objective_by_hand(actor, batch, keep_of)
    assert 0 < int(keep.sum()) < 64
    torch.testing.assert_close(out["loss_objective"], expected)


def test_adaptive_threshold_moves_and_resumes_with_the_loss_state():
    actor = make_actor("normal")
    batches = [make_batch(actor, seed=seed, log_prob_noise=0.8) for seed in range(6)]

    def make_loss():
        criterion = AdaptiveThreshold(0.05, target=0.9)
        return SDESPOLoss(make_actor("normal"), make_critic(), delta=criterion)

    loss = make_loss()
    deltas = []
    for batch in batches[:3]:
        # each minibatch drops more than 1.5 times the 10% target: delta grows by the factor
        assert float(loss(batch)["kept_fraction"]) < 1 - 1.5 * 0.1
        deltas.append(float(loss.delta.delta))
    assert deltas == pytest.approx([0.05 * 1.5, 0.05 * 1.5**2, 0.05 * 1.5**3])
    assert "delta.delta" in loss.state_dict()

    resumed = make_loss()
    resumed.load_state_dict(loss.state_dict())
    assert float(resumed.delta.delta) == deltas[-1]
    for batch in batches[3:]:
        a, b = loss(batch), resumed(batch)
        assert torch.equal(a["loss_objective"], b["loss_objective"])
        assert torch.equal(loss.delta.delta, resumed.delta.delta)


@pytest.mark.parametrize(
    "make_criterion",
    [
        lambda: QuantileThreshold(0.8),
        lambda: VarianceTargetThreshold(1.0),
        lambda: AdaptiveThreshold(0.2, target=0.9),
        lambda: AdaptiveThreshold(0.2, target=1.0, measure="surrogate_variance"),
    ],
    ids=["quantile", "variance", "adaptive_kept", "adaptive_variance"],
)
def test_compiled_step_with_a_criterion_equals_the_eager_step(make_criterion, recwarn):
    def make(compile):
        loss = SDClipPPOLoss(
            make_actor("normal"), make_critic(), delta=make_criterion(), functional=False
        )
        optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
        return loss, MinibatchStep(loss, optimizer, max_grad_norm=0.5, compile=compile)

    (eager_loss, eager), (compiled_loss, compiled) = make(False), make(True)
    for seed in range(3):
        batch = make_batch(eager_loss.actor_network, seed=seed, log_prob_noise=0.8)
        a, b = eager(batch.clone()), compiled(batch.clone())
        assert torch.equal(a["kept_fraction"], b["kept_fraction"])
        torch.testing.assert_close(a["loss_objective"], b["loss_objective"], rtol=1e-5, atol=1e-6)
    for p, q in zip(eager_loss.parameters(), compiled_loss.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(
        dict(eager_loss.named_buffers()), dict(compiled_loss.named_buffers())
    )
    assert not [w for w in recwarn if "falls back" in str(w.message)], "the step must trace whole"


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: AdaptiveThreshold(0.0, target=0.9), "initial must be a positive"),
        (
            lambda: AdaptiveThreshold(0.5, target=1.0),
            r"target must be a number in \(0, 1\), got 1.0",
        ),
        (lambda: AdaptiveThreshold(0.5, target=0.9, measure="kl"), "measure must be one of"),
        (lambda: AdaptiveThreshold(0.5, target=0.9, factor=0.5), "factor must be greater"),
        (
            lambda: AdaptiveThreshold(0.5, target=0.9, factor=float("inf")),
            "factor must be greater than 1, got inf",
        ),
        (
            lambda: AdaptiveThreshold(0.5, target=0.9, tolerance=0.5),
            "tolerance must be at least 1, got 0.5",
        ),
        (
            lambda: AdaptiveThreshold(0.5, target=0.9, tolerance="2"),
            "tolerance must be at least 1, got '2'",
        ),
        (lambda: VarianceTargetThreshold(-1.0), "target must be a positive"),
        (lambda: QuantileThreshold(0.0), r"q must be a number in \(0, 1\]"),
    ],
)
def test_criteria_refuse_bad_settings_by_name(make, message):
    with pytest.raises(ValueError, match=message):
        make()
