"""Conformance of the LLM off-policy corrections with the rules their sources define.

Each expected value is written out from the method's rule on plain Python floats (never from
the code under test). Padding is in every batch: padded positions hold nan, +-inf or huge values,
which must reach no output, and one sequence is only padding.
"""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules.distributions import LLMMaskedCategorical
from torchrl.objectives.llm import GRPOLoss

from torchrl_sd import corrections as c

NAN, INF = float("nan"), float("inf")

# three sequences of four tokens: the first has two padded tokens, the last is only padding
LOG_M = [
    [math.log(0.5), math.log(5.0), NAN, INF],
    [math.log(0.4), 0.0, math.log(6.0), math.log(1.2)],
    [-INF, 1e30, NAN, 0.0],
]
VALID = [
    [True, True, False, False],
    [True, True, True, True],
    [False, False, False, False],
]


def batch() -> tuple[torch.Tensor, torch.Tensor]:
    return torch.tensor(LOG_M), torch.tensor(VALID)


def valid_values(rows=LOG_M, valid=VALID) -> list[list[float]]:
    """The log-ratios of each sequence's valid tokens."""
    return [
        [x for x, v in zip(row, keep, strict=True) if v]
        for row, keep in zip(rows, valid, strict=True)
    ]


def per_token(rows, valid, keep_token) -> list[list[bool]]:
    """A token rule applied to valid tokens only; padding is never kept."""
    return [
        [v and keep_token(x) for x, v in zip(row, keep, strict=True)]
        for row, keep in zip(rows, valid, strict=True)
    ]


def per_sequence(rows, valid, keep_sequence) -> list[list[bool]]:
    """A sequence rule on the valid log-ratios, broadcast to the valid tokens."""
    out = []
    for row, keep in zip(rows, valid, strict=True):
        kept = (
            keep_sequence([x for x, v in zip(row, keep, strict=True) if v]) if any(keep) else False
        )
        out.append([v and kept for v in keep])
    return out


def below(x: float) -> float:
    """The float32 just below ``x`` (just outside a lower end)."""
    t = torch.tensor(x)
    return float(torch.nextafter(t, torch.tensor(-INF)))


def above(x: float) -> float:
    t = torch.tensor(x)
    return float(torch.nextafter(t, torch.tensor(INF)))


def f32(x: float) -> float:
    return float(torch.tensor(x))


# -- the ratios --------------------------------------------------------------------------------


def test_drift_mismatch_and_combined_ratios():
    """Drift log r = log pi_theta - log pi_old, mismatch log m = log pi_old,trainer - log
    pi_sampler, combined log(r m) = log pi_theta - log pi_sampler = log r + log m; 0 on padding."""
    log_theta = [[-1.0, -2.0, NAN], [-0.5, -0.25, 0.0]]
    log_old = [[-1.5, -1.0, -INF], [-0.5, -0.75, INF]]
    log_sampler = [[-1.25, -1.5, 0.0], [-1.0, -0.75, NAN]]
    valid = [[True, True, False], [True, True, False]]
    tv = torch.tensor(valid)
    theta = torch.tensor(log_theta, requires_grad=True)

    def expected(a, b):
        return [
            [x - y if v else 0.0 for x, y, v in zip(*rows, strict=True)]
            for rows in zip(a, b, valid, strict=True)
        ]

    drift = c.drift_log_ratio(theta, torch.tensor(log_old), tv)
    mismatch = c.mismatch_log_ratio(torch.tensor(log_old), torch.tensor(log_sampler), tv)
    combined = c.combined_log_ratio(theta, torch.tensor(log_sampler), tv)
    assert drift.tolist() == expected(log_theta, log_old)
    assert mismatch.tolist() == expected(log_old, log_sampler)
    assert combined.tolist() == expected(log_theta, log_sampler)
    torch.testing.assert_close(combined, drift + mismatch)
    with_grad = [torch.tensor(x, requires_grad=True) for x in (log_old, log_sampler)]
    assert not c.mismatch_log_ratio(*with_grad, tv).requires_grad
    drift.sum().backward()
    assert theta.grad.tolist() == [[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]]


# -- token-level masks -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("low", "high"),
    [(0.5, 5.0), (0.0, 3.0)],
    ids=["icepop", "trl-token-mask"],
)
def test_token_band_mask(low, high):
    """Token MIS, keep low <= m <= high: IcePop's [0.5, 5] (OpenRLHF's icepop option) and TRL's
    vllm_importance_sampling_mode="token_mask" with clip_min=0, clip_max=3."""
    log_m, valid = batch()
    expected = per_token(LOG_M, VALID, lambda x: low <= math.exp(x) <= high)
    assert c.token_band_mask(log_m, valid, low, high).tolist() == expected


def test_token_band_mask_ends_are_inclusive():
    """IcePop's band: a ratio exactly at 0.5 or 5 is kept, one float32 step outside is dropped
    (the comparison is log(low) <= log m <= log(high) in the log-ratio's dtype)."""
    lo, hi = f32(math.log(0.5)), f32(math.log(5.0))
    log_m = torch.tensor([[lo, hi, below(lo), above(hi)]])
    mask = c.token_band_mask(log_m, torch.ones(1, 4, dtype=torch.bool), 0.5, 5.0)
    assert mask.tolist() == [[True, True, False, False]]


def test_token_deviation_mask_is_the_papers_strict_indicator():
    """Sample dropout (Lin et al., arXiv:2302.02299, eq. dropout_indicator): keep |r - 1| < delta,
    strictly; a token whose deviation equals delta is dropped."""
    log_r = torch.tensor([[0.0, math.log(1.5), math.log(0.9), math.log(0.7), NAN]])
    valid = torch.tensor([[True, True, True, True, False]])
    deviation = float((log_r[0, 1].exp() - 1).abs())  # |r - 1| of r = 1.5, as float32 computes it
    expected = [
        [
            abs(math.exp(x) - 1) < 0.2 if v else False
            for x, v in zip(log_r[0], valid[0], strict=True)
        ]
    ]
    assert c.token_deviation_mask(log_r, valid, 0.2).tolist() == expected
    at_boundary = c.token_deviation_mask(log_r, valid, deviation)
    assert at_boundary[0, 1].item() is False
    assert c.token_deviation_mask(log_r, valid, above(deviation))[0, 1].item() is True


def test_kl_threshold_mask_is_torchrl_grpo_rule():
    """TorchRL GRPOLoss(kl_mask_threshold=tau), torchrl/objectives/llm/grpo.py: a token is kept
    when 0.5 * (log pi_theta - log pi_sampler)^2 <= tau (inclusive), i.e. |log r| <= sqrt(2 tau)."""
    tau = 0.125  # sqrt(2 tau) = 0.5 exactly
    rows = [[0.0, 0.5, -0.5, above(0.5)], [below(-0.5), 0.3, 1e30, NAN]]
    valid = [[True, True, True, True], [True, True, False, False]]
    expected = per_token(rows, valid, lambda x: abs(x) <= math.sqrt(2 * tau))
    assert expected[0] == [True, True, True, False]
    mask = c.kl_threshold_mask(torch.tensor(rows), torch.tensor(valid), tau)
    assert mask.tolist() == expected


class TokenPolicy(torch.nn.Module):
    """One free logit vector per token position: the smallest policy TorchRL's GRPOLoss takes."""

    def __init__(self, batch: int, tokens: int, vocabulary: int) -> None:
        super().__init__()
        generator = torch.Generator().manual_seed(0)
        self.logits = torch.nn.Parameter(
            torch.randn(batch, tokens, vocabulary, generator=generator)
        )

    def get_dist(self, tensordict, logits_key="logits"):
        return LLMMaskedCategorical(self.logits, tensordict["mask"])


def test_kl_threshold_mask_reproduces_torchrl_grpo_loss():
    """GRPOLoss(kl_mask_threshold=tau) gives the loss and ESS of a plain GRPOLoss whose mask is
    ANDed with this token mask on log pi_theta - log pi_sampler (TorchRL's own comparison)."""
    batch, tokens, vocabulary, tau = 4, 6, 5, 0.05
    policy = TokenPolicy(batch, tokens, vocabulary)
    generator = torch.Generator().manual_seed(1)
    valid = torch.ones(batch, tokens, dtype=torch.bool)
    valid[:, :2] = False  # the prompt
    sampled = torch.where(
        valid, torch.randint(vocabulary, (batch, tokens), generator=generator), -100
    )
    with torch.no_grad():
        log_prob = LLMMaskedCategorical(policy.logits, valid).log_prob(sampled)
    sampler_log_prob = log_prob + 0.5 * torch.randn(batch, tokens, generator=generator)
    advantage = torch.randn(batch, 1, 1, generator=generator).expand(batch, tokens, 1)
    data = TensorDict(
        {
            "mask": valid,
            ("tokens", "full"): sampled,
            ("log_probs", "full"): torch.where(valid, sampler_log_prob, 0.0),
            "advantage": advantage.clone(),
        },
        batch_size=[batch],
    )
    kept = c.kl_threshold_mask(c.combined_log_ratio(log_prob, sampler_log_prob, valid), valid, tau)
    assert 0 < kept.sum() < valid.sum()
    reference = GRPOLoss(policy, kl_mask_threshold=tau)(data.clone())
    masked = data.clone()
    masked["mask"] = kept
    ours = GRPOLoss(policy)(masked)
    assert torch.equal(ours.loss_objective, reference.loss_objective)
    assert torch.equal(ours.ESS, reference.ESS)


# -- token-level weights -----------------------------------------------------------------------


def test_truncated_is_weight():
    """TIS, Yao et al., 'Your efficient RL framework secretly brings you off-policy RL training'
    (2025): the weight min(m, C), not a mask; every valid token keeps a weight, padding gets 0."""
    log_m, valid = batch()
    cap = 2.0
    weight = c.truncated_is_weight(log_m, valid, cap)
    expected = [
        [min(math.exp(x), cap) if v else 0.0 for x, v in zip(*r, strict=True)]
        for r in zip(LOG_M, VALID, strict=True)
    ]
    torch.testing.assert_close(weight, torch.tensor(expected))
    assert not weight.requires_grad


def test_truncated_is_weight_is_detached():
    log_m = torch.tensor([[0.0, 1.0]], requires_grad=True)
    assert not c.truncated_is_weight(log_m, torch.ones(1, 2, dtype=torch.bool), 2.0).requires_grad


def test_cispo_clipped_weight():
    """CISPO (MiniMax-M1, arXiv:2506.13585): the weight sg(clip(r, 1 - eps_low, 1 + eps_high)),
    detached; with no lower bound (the paper's setting) only large ratios are clipped."""
    rows = [[math.log(0.5), 0.0, math.log(2.0), INF], [math.log(1.1), math.log(0.9), NAN, NAN]]
    valid = [[True, True, True, False], [True, True, False, False]]
    log_r = torch.tensor(rows, requires_grad=True)
    for eps_low, eps_high in ((None, 0.28), (0.2, 0.28)):
        lo = 0.0 if eps_low is None else 1 - eps_low

        def rule(x, lo=lo, hi=1 + eps_high):
            return min(max(math.exp(x), lo), hi)

        expected = [
            [rule(x) if v else 0.0 for x, v in zip(*r, strict=True)]
            for r in zip(rows, valid, strict=True)
        ]
        weight = c.clipped_is_weight(log_r, torch.tensor(valid), eps_high, eps_low)
        torch.testing.assert_close(weight, torch.tensor(expected))
        assert not weight.requires_grad


# -- sequence-level ratios and masks -----------------------------------------------------------


def test_sequence_ratios_over_valid_tokens():
    """Product ratio sum_t log r (verl's seq_sum_k1) and GSPO's geometric mean
    (Zheng et al. 2025, arXiv:2507.18071): s_i = (prod_{t valid} r_t)^(1/|V_i|); a sequence of
    only padding has ratio 1."""
    log_m, valid = batch()
    sums = [sum(xs) for xs in valid_values()]
    products = [math.prod(math.exp(x) for x in xs) for xs in valid_values()]
    geometric = [
        p ** (1 / len(xs)) if xs else 1.0 for p, xs in zip(products, valid_values(), strict=True)
    ]
    torch.testing.assert_close(c.sequence_log_ratio_sum(log_m, valid), torch.tensor(sums))
    torch.testing.assert_close(
        c.sequence_log_ratio_mean(log_m, valid).exp(), torch.tensor(geometric)
    )


def test_sequence_ratios_keep_a_finite_gradient():
    """GSPO differentiates its sequence ratio: d mean_t(log r) / d log r_t = 1/|V_i| on valid
    tokens, exactly 0 (not nan) on padding holding inf/nan."""
    log_m, valid = batch()
    log_m.requires_grad_(True)
    c.sequence_log_ratio_mean(log_m, valid).sum().backward()
    expected = [[1 / sum(v) if x else 0.0 for x in v] for v in VALID]
    torch.testing.assert_close(log_m.grad, torch.tensor(expected))


@pytest.mark.parametrize(
    ("low", "high"),
    [(0.0, 3.0), (1 / 3, 3.0)],
    ids=["trl-sequence-mask", "two-sided"],
)
def test_sequence_band_mask(low, high):
    """Sequence MIS (TRL's default vllm_importance_sampling_mode="sequence_mask", clip_max=3):
    keep every token of a sequence with low <= prod_t m_t <= high, nothing of the others."""
    rows = [[math.log(2.0), math.log(2.0), NAN, 1e30], [math.log(2.0), math.log(0.9), 0.0, 0.0]]
    rows += [[math.log(0.2), 0.0, 0.0, 0.0], [NAN, INF, -INF, 0.0]]
    valid = [[True, True, False, False], [True, True, True, False], [True, True, True, True]]
    valid += [[False] * 4]
    expected = per_sequence(rows, valid, lambda xs: low <= math.prod(map(math.exp, xs)) <= high)
    mask = c.sequence_band_mask(torch.tensor(rows), torch.tensor(valid), low, high)
    assert mask.tolist() == expected
    assert expected[0] == [False] * 4 and expected[1] == [True, True, True, False]


def test_sequence_band_mask_ends_are_inclusive():
    """A sequence whose product ratio is exactly 3 is kept; one float32 step above is dropped."""
    hi = f32(math.log(3.0))
    log_m = torch.tensor([[hi, 0.0], [above(hi), 0.0]])
    mask = c.sequence_band_mask(log_m, torch.ones(2, 2, dtype=torch.bool), 0.0, 3.0)
    assert mask.tolist() == [[True, True], [False, False]]


def test_geometric_sequence_mask_is_skyrls_default():
    """SkyRL off_policy_correction.sequence_mask_metric="geometric", band [0.99, 1.01]: keep a
    sequence when 0.99 <= exp(mean_{t valid} log m_t) <= 1.01 (the mean over valid tokens, not the
    sum, so a long sequence of small mismatches is kept)."""
    small = math.log(1.005)
    rows = [[small, small, small, NAN], [math.log(1.02), 0.0, INF, NAN], [small] * 4]
    rows += [[-INF, NAN, 1e30, 0.0]]
    valid = [[True, True, True, False], [True, True, False, False], [True] * 4, [False] * 4]

    def rule(xs):
        return 0.99 <= math.exp(sum(xs) / len(xs)) <= 1.01

    expected = per_sequence(rows, valid, rule)
    assert expected[:3] == [[True, True, True, False], [True, True, False, False], [True] * 4]
    mask = c.geometric_sequence_mask(torch.tensor(rows), torch.tensor(valid))
    assert mask.tolist() == expected


def test_geometric_sequence_mask_ends_are_inclusive():
    """The mean of two equal float32 log-ratios is exactly that value: at log(1.01) and
    log(0.99) kept, one step outside dropped."""
    hi, lo = f32(math.log(1.01)), f32(math.log(0.99))
    log_m = torch.tensor([[hi, hi], [above(hi)] * 2, [lo, lo], [below(lo)] * 2])
    mask = c.geometric_sequence_mask(log_m, torch.ones(4, 2, dtype=torch.bool))
    assert mask[:, 0].tolist() == [True, False, True, False]


def test_any_token_outside_mask():
    """SkyRL's outlier rule beside the geometric mask: a sequence is dropped when any valid
    token's ratio leaves [low, high]; padding (even inf) is never an outlier."""
    log_m, valid = batch()
    expected = per_sequence(LOG_M, VALID, lambda xs: all(0.5 <= math.exp(x) <= 5.0 for x in xs))
    assert expected[0] == [True, True, False, False]  # exactly 0.5 and 5 are inside
    assert c.any_token_outside_mask(log_m, valid, 0.5, 5.0).tolist() == expected


# -- padding in every path ---------------------------------------------------------------------

MASKS = {
    "token_band": lambda x, v: c.token_band_mask(x, v, 0.5, 5.0),
    "token_deviation": lambda x, v: c.token_deviation_mask(x, v, 0.2),
    "kl_threshold": lambda x, v: c.kl_threshold_mask(x, v, 0.1),
    "sequence_band": lambda x, v: c.sequence_band_mask(x, v, 0.0, 3.0),
    "geometric": lambda x, v: c.geometric_sequence_mask(x, v),
    "any_outside": lambda x, v: c.any_token_outside_mask(x, v, 0.5, 5.0),
}
WEIGHTS = {
    "tis": lambda x, v: c.truncated_is_weight(x, v, 2.0),
    "cispo": lambda x, v: c.clipped_is_weight(x, v, 0.28, 0.2),
}


@pytest.mark.parametrize("fill", [NAN, INF, -INF, 1e30])
@pytest.mark.parametrize("name", [*MASKS, *WEIGHTS])
def test_padding_never_reaches_the_output(name, fill):
    """Whatever the padded positions hold, the result equals the one with zeros there; masks are
    False and weights 0 on padding, and everything is finite."""
    fn = {**MASKS, **WEIGHTS}[name]
    log_m, valid = batch()
    clean = torch.where(valid, log_m, 0)
    out = fn(torch.where(valid, log_m, fill), valid)
    assert torch.equal(out, fn(clean, valid))
    assert not out[~valid].any()
    assert torch.isfinite(out.float()).all()


# -- the loss's normaliser ---------------------------------------------------------------------

VALUES = [[1.0, 3.0, NAN, INF], [4.0, 2.0, 6.0, -INF], [NAN, 1e30, 5.0, 0.0]]
KEPT = [[True, True, False, False], [True, False, True, False], [False, False, False, False]]


def test_token_mean_excludes_dropped_tokens():
    """Token mean over kept tokens: sum_{kept} x / #kept; dropped tokens leave the denominator
    (the fix of slime PR #657) and their nan/inf values reach neither the loss nor its gradient."""
    kept_values = [
        x
        for row, keep in zip(VALUES, KEPT, strict=True)
        for x, k in zip(row, keep, strict=True)
        if k
    ]
    values = torch.tensor(VALUES, requires_grad=True)
    loss = c.aggregate_token_loss(values, torch.tensor(KEPT))
    torch.testing.assert_close(loss, torch.tensor(sum(kept_values) / len(kept_values)))
    loss.backward()
    expected_grad = [[1 / len(kept_values) if k else 0.0 for k in keep] for keep in KEPT]
    torch.testing.assert_close(values.grad, torch.tensor(expected_grad))


def test_sequence_mean_and_constant_normalisers():
    """GRPO's sequence mean (mean over sequences with a kept token of each one's kept-token
    mean) and Dr. GRPO's constant normaliser (Liu et al., arXiv:2503.20783): sum_{kept} x / C."""
    per_sequence_means = []
    for row, keep in zip(VALUES, KEPT, strict=True):
        xs = [x for x, k in zip(row, keep, strict=True) if k]
        if xs:
            per_sequence_means.append(sum(xs) / len(xs))
    total = sum(
        x
        for row, keep in zip(VALUES, KEPT, strict=True)
        for x, k in zip(row, keep, strict=True)
        if k
    )
    values, kept = torch.tensor(VALUES), torch.tensor(KEPT)
    sequence = c.aggregate_token_loss(values, kept, normaliser="sequence")
    torch.testing.assert_close(
        sequence, torch.tensor(sum(per_sequence_means) / len(per_sequence_means))
    )
    constant = c.aggregate_token_loss(values, kept, normaliser="constant", constant=12.0)
    torch.testing.assert_close(constant, torch.tensor(total / 12.0))


@pytest.mark.parametrize("normaliser", ["token", "sequence", "constant"])
def test_normaliser_with_nothing_kept_is_zero(normaliser):
    constant = 4.0 if normaliser == "constant" else None
    values = torch.tensor(VALUES)
    loss = c.aggregate_token_loss(
        values, torch.zeros_like(values, dtype=torch.bool), normaliser=normaliser, constant=constant
    )
    assert loss.item() == 0.0


# -- diagnostics -------------------------------------------------------------------------------


def linear_quantile(xs: list[float], q: float) -> float:
    """The linear-interpolation quantile: position q (n - 1) in the sorted values."""
    xs = sorted(xs)
    position = q * (len(xs) - 1)
    below_, frac = int(math.floor(position)), position - math.floor(position)
    above_ = min(below_ + 1, len(xs) - 1)
    return xs[below_] + frac * (xs[above_] - xs[below_])


def test_diagnostics_over_valid_tokens_only():
    """Kept fractions (tokens over valid tokens; sequences with a kept token over sequences with
    a valid one), mismatch log-ratio mean/std/extremes/quantiles, Schulman's k3 KL
    mean((r - 1) - log r), ESS (sum r)^2 / (n sum r^2) and Pearson's chi^2 mean((r - 1)^2), all
    over the valid tokens; padding holds nan/inf/1e30 and a stored kept mask that is True on
    padding must not push the kept fraction above 1."""
    log_m, valid = batch()
    kept = c.token_band_mask(log_m, valid, 0.5, 5.0) | ~valid  # True on padding too
    xs = [x for row in valid_values() for x in row]
    rs = [math.exp(x) for x in xs]
    n = len(xs)
    mean = sum(xs) / n
    kept_tokens = [
        [v and 0.5 <= math.exp(x) <= 5 for x, v in zip(*r, strict=True)]
        for r in zip(LOG_M, VALID, strict=True)
    ]
    expected = {
        "kept_fraction_tokens": sum(map(sum, kept_tokens)) / n,
        "kept_fraction_sequences": sum(any(k) for k in kept_tokens) / sum(any(v) for v in VALID),
        "log_ratio_mean": mean,
        "log_ratio_std": math.sqrt(sum((x - mean) ** 2 for x in xs) / n),
        "log_ratio_min": min(xs),
        "log_ratio_max": max(xs),
        "log_ratio_q10": linear_quantile(xs, 0.1),
        "log_ratio_q50": linear_quantile(xs, 0.5),
        "log_ratio_q90": linear_quantile(xs, 0.9),
        "kl_k3": sum(r - 1 - x for r, x in zip(rs, xs, strict=True)) / n,
        "ESS": sum(rs) ** 2 / (n * sum(r * r for r in rs)),
        "chi_square": sum((r - 1) ** 2 for r in rs) / n,
    }
    out = c.correction_diagnostics(log_m, valid, kept, quantiles=(0.1, 0.5, 0.9))
    assert set(out) == set(expected)
    for name, value in expected.items():
        torch.testing.assert_close(out[name], torch.tensor(value), msg=name)
    assert expected["kept_fraction_tokens"] == 4 / 6  # 10 / 6 if padding counted


def test_diagnostics_of_only_padding_are_zero_and_finite():
    log_m = torch.tensor([[NAN, INF, -INF]])
    out = c.correction_diagnostics(log_m, torch.zeros(1, 3, dtype=torch.bool))
    assert all(v.item() == 0.0 for v in out.values()), out


# -- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda x, v: c.token_band_mask(x, v, 5.0, 0.5), "low=5.0, high=0.5"),
        (lambda x, v: c.sequence_band_mask(x, v, -1.0, 3.0), "low=-1.0"),
        (lambda x, v: c.token_band_mask(x, v.float(), 0.5, 5.0), "boolean"),
        (lambda x, v: c.geometric_sequence_mask(x[:, :2], v), "shape"),
        (lambda x, v: c.truncated_is_weight(x, v, 0.0), "cap"),
        (lambda x, v: c.kl_threshold_mask(x, v, -0.1), "threshold"),
        (lambda x, v: c.aggregate_token_loss(x, v, normaliser="constant"), "constant"),
        (lambda x, v: c.aggregate_token_loss(x, v, normaliser="mean"), "normaliser"),
    ],
    ids=["band-order", "band-negative", "valid-dtype", "shape", "cap", "tau", "constant", "name"],
)
def test_bad_input_raises_a_clear_error(call, message):
    log_m, valid = batch()
    with pytest.raises(ValueError, match=message):
        call(log_m, valid)
