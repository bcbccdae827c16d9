"""SD-GRPO: the ratio criterion on GRPO's tokens, on synthetic token log-probabilities."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules.distributions import LLMMaskedCategorical
from torchrl.objectives.llm import GRPOLoss

from torchrl_sd import QuantileThreshold, SDGRPOLoss

BATCH, TOKENS, VOCABULARY = 4, 6, 5
EPS = 0.2


class TokenPolicy(torch.nn.Module):
    """One free logit vector per sequence position: the smallest policy GRPO accepts."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        self.logits = torch.nn.Parameter(
            torch.randn(BATCH, TOKENS, VOCABULARY, generator=generator)
        )

    def get_dist(self, tensordict, logits_key="logits"):
        return LLMMaskedCategorical(self.logits, tensordict["mask"])


def token_batch(policy: TokenPolicy, noise: float = 0.5) -> TensorDict:
    """Sampled tokens, the first two positions of each sequence padded (prompt), perturbed log-probs."""
    generator = torch.Generator().manual_seed(1)
    mask = torch.ones(BATCH, TOKENS, dtype=torch.bool)
    mask[:, :2] = False
    tokens = torch.randint(VOCABULARY, (BATCH, TOKENS), generator=generator)
    tokens = torch.where(mask, tokens, -100)
    with torch.no_grad():
        log_prob = LLMMaskedCategorical(policy.logits, mask).log_prob(tokens)
    log_prob = log_prob + noise * torch.randn(BATCH, TOKENS, generator=generator)
    advantage = torch.randn(BATCH, 1, 1, generator=generator).expand(BATCH, TOKENS, 1)
    return TensorDict(
        {
            "mask": mask,
            ("tokens", "full"): tokens,
            ("log_probs", "full"): torch.where(mask, log_prob, 0.0),
            "advantage": advantage.clone(),
        },
        batch_size=[BATCH],
    )


def hand_ratio(policy, batch):
    log_prob = LLMMaskedCategorical(policy.logits, batch["mask"]).log_prob(batch["tokens", "full"])
    return (log_prob - batch["log_probs", "full"]).exp()


def hand_objective(ratio, keep, advantage):
    gain = torch.minimum(ratio * advantage, ratio.clamp(1 - EPS, 1 + EPS) * advantage)
    return -(gain * keep).sum() / keep.sum()


def test_no_dropout_is_torchrl_grpo():
    policy = TokenPolicy()
    batch = token_batch(policy)
    torch.manual_seed(0)
    out = SDGRPOLoss(policy, delta=None, kl_to_inference_coeff=0.1)(batch.clone())
    out_grads = torch.autograd.grad(out.loss_objective + out.loss_kl_to_inference, policy.logits)
    torch.manual_seed(0)
    ref = GRPOLoss(policy, kl_to_inference_coeff=0.1)(batch.clone())
    ref_grads = torch.autograd.grad(ref.loss_objective + ref.loss_kl_to_inference, policy.logits)
    out, ref = out.to_tensordict(), ref.to_tensordict()
    assert set(out.keys()) == set(ref.keys()) and len(ref.keys()) >= 7
    for key, value in ref.items():
        assert torch.equal(out[key], value), key
    assert torch.equal(out_grads[0], ref_grads[0])


@pytest.mark.parametrize("side", ["both", "left", "right"])
def test_token_dropout_matches_hand_equations(side):
    policy = TokenPolicy()
    batch = token_batch(policy)
    delta = 0.3
    loss = SDGRPOLoss(policy, delta=delta, side=side, entropy_bonus=False)
    out = loss(batch)

    ratio = hand_ratio(policy, batch)
    r = ratio.detach()
    deviation = {"both": (r - 1).abs(), "left": 1 - r, "right": r - 1}[side]
    keep = (deviation < delta) & batch["mask"]
    assert 0 < keep.sum() < batch["mask"].sum(), "some tokens of GRPO's mask are dropped"
    expected = hand_objective(ratio, keep, batch["advantage"].squeeze(-1))
    torch.testing.assert_close(out.loss_objective, expected)
    torch.testing.assert_close(loss.dropout_mask(batch), keep)
    kept_r = r[keep]
    torch.testing.assert_close(out.ESS, kept_r.sum() ** 2 / (kept_r.numel() * (kept_r**2).sum()))
    got = torch.autograd.grad(out.loss_objective, policy.logits)[0]
    want = torch.autograd.grad(expected, policy.logits)[0]
    torch.testing.assert_close(got, want)


def test_grpo_kl_mask_is_a_band_on_the_log_ratio():
    """GRPO's own KL-Mask keeps the tokens with 0.5 log(r)^2 <= tau: |log r| <= sqrt(2 tau)."""
    policy = TokenPolicy()
    batch = token_batch(policy)
    tau = 0.02
    out = GRPOLoss(policy, kl_mask_threshold=tau, entropy_bonus=False)(batch)
    ratio = hand_ratio(policy, batch)
    keep = (ratio.detach().log().abs() <= (2 * tau) ** 0.5) & batch["mask"]
    assert 0 < keep.sum() < batch["mask"].sum()
    torch.testing.assert_close(
        out.loss_objective, hand_objective(ratio, keep, batch["advantage"].squeeze(-1))
    )


def test_the_kl_mask_drops_tokens_on_top_of_the_ratio_mask():
    policy = TokenPolicy()
    batch = token_batch(policy)
    tau, delta = 0.02, 0.5
    out = SDGRPOLoss(policy, delta=delta, kl_mask_threshold=tau, entropy_bonus=False)(batch)
    ratio = hand_ratio(policy, batch)
    r = ratio.detach()
    keep = ((r - 1).abs() < delta) & (r.log().abs() <= (2 * tau) ** 0.5) & batch["mask"]
    torch.testing.assert_close(
        out.loss_objective, hand_objective(ratio, keep, batch["advantage"].squeeze(-1))
    )


def test_every_token_dropped_keep_all_is_grpo_and_skip_is_zero():
    policy = TokenPolicy()
    batch = token_batch(policy, noise=3.0)
    keep_all = SDGRPOLoss(policy, delta=1e-4, entropy_bonus=False)
    assert torch.equal(keep_all.dropout_mask(batch), batch["mask"])
    ref = GRPOLoss(policy, entropy_bonus=False)(batch.clone())
    torch.testing.assert_close(keep_all(batch.clone()).loss_objective, ref.loss_objective)

    skip = SDGRPOLoss(policy, delta=1e-4, on_empty="skip")
    out = skip(batch)
    assert not skip.dropout_mask(batch).any()
    assert out.loss_objective.item() == 0.0 and out.loss_entropy.item() == 0.0
    grad = torch.autograd.grad(out.loss_objective + out.loss_entropy, policy.logits)[0]
    assert torch.equal(grad, torch.zeros_like(grad))


def test_an_overflowing_token_ratio_is_dropped_without_nan():
    policy = TokenPolicy()
    batch = token_batch(policy, noise=0.0)
    batch["log_probs", "full"][0, 3] = -500.0  # r = exp(~500) = inf in float32
    out = SDGRPOLoss(policy, delta=0.3, entropy_bonus=False)(batch)
    grad = torch.autograd.grad(out.loss_objective, policy.logits)[0]
    assert torch.isfinite(out.loss_objective) and torch.isfinite(grad).all()


def test_a_criterion_reads_the_valid_token_ratios():
    policy = TokenPolicy()
    batch = token_batch(policy)
    loss = SDGRPOLoss(policy, delta=QuantileThreshold(0.5))
    kept = loss.dropout_mask(batch)
    assert kept.sum() == batch["mask"].sum() // 2
    assert not (kept & ~batch["mask"]).any()
    assert "delta" in dict(loss.named_children())


@pytest.mark.parametrize(
    "kwargs, name",
    [({"delta": -1.0}, "delta"), ({"side": "up"}, "side"), ({"on_empty": "never"}, "on_empty")],
)
def test_bad_grpo_arguments_name_themselves(kwargs, name):
    with pytest.raises(ValueError, match=name):
        SDGRPOLoss(TokenPolicy(), **kwargs)
