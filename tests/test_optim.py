"""MinibatchStep, eager and compiled, against the textbook loop: backward, clip_grad_norm_, Adam."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import make_actor, make_batch, make_critic

from torchrl_sd import SDClipPPOLoss, SDESPOLoss
from torchrl_sd.optim import MinibatchStep, clip_by_total_norm

LOSS_KEYS = ("loss_objective", "loss_critic", "loss_entropy")


def make_sd_loss(loss_class=SDClipPPOLoss):
    return loss_class(
        make_actor(), make_critic(), delta=0.3, normalize_advantage=True, functional=False
    )


def textbook_step(loss, optimizer, minibatch, max_grad_norm):
    out = loss(minibatch)
    optimizer.zero_grad()
    sum(out[key] for key in LOSS_KEYS if key in out.keys()).backward()
    torch.nn.utils.clip_grad_norm_(list(loss.parameters()), max_grad_norm)
    optimizer.step()
    return out.detach()


def minibatches(loss, count):
    """Minibatches whose ratios spread around 1, so that the mask drops some samples."""
    batches = [make_batch(loss.actor_network, seed=seed) for seed in range(count)]
    assert 0 < loss.dropout_mask(batches[0]).float().mean() < 1
    return batches


def test_clip_by_total_norm_matches_the_equation():
    grads = [torch.tensor([3.0, 0.0]), torch.tensor([[4.0]])]  # total norm 5
    clipped = clip_by_total_norm(grads, 1.0)
    torch.testing.assert_close(clipped[0], torch.tensor([3.0, 0.0]) / (5 + 1e-6))
    torch.testing.assert_close(clipped[1], torch.tensor([[4.0]]) / (5 + 1e-6))
    unchanged = clip_by_total_norm(grads, 10.0)  # below the bound: scale 1
    assert all(torch.equal(a, b) for a, b in zip(unchanged, grads, strict=True))


def test_eager_step_is_the_textbook_loop_exactly():
    loss, reference = make_sd_loss(), make_sd_loss()
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    reference_optimizer = torch.optim.Adam(reference.parameters(), lr=1e-2)
    step = MinibatchStep(loss, optimizer, max_grad_norm=0.5)
    for minibatch in minibatches(loss, 3):
        out = step(minibatch)
        expected = textbook_step(reference, reference_optimizer, minibatch, 0.5)
        assert torch.equal(out["loss_objective"], expected["loss_objective"])
    for p, q in zip(loss.parameters(), reference.parameters(), strict=True):
        assert torch.equal(p, q)


def test_eager_step_takes_any_optimizer():
    loss, reference = make_sd_loss(), make_sd_loss()
    step = MinibatchStep(loss, torch.optim.SGD(loss.parameters(), lr=0.1), max_grad_norm=0.5)
    reference_optimizer = torch.optim.SGD(reference.parameters(), lr=0.1)
    minibatch = minibatches(loss, 1)[0]
    step(minibatch)
    textbook_step(reference, reference_optimizer, minibatch, 0.5)
    for p, q in zip(loss.parameters(), reference.parameters(), strict=True):
        assert torch.equal(p, q)


@pytest.mark.parametrize("loss_class", [SDClipPPOLoss, SDESPOLoss])
def test_compiled_step_equals_the_textbook_loop(loss_class):
    loss, reference = make_sd_loss(loss_class), make_sd_loss(loss_class)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2, eps=1e-5)
    reference_optimizer = torch.optim.Adam(reference.parameters(), lr=1e-2, eps=1e-5)
    step = MinibatchStep(loss, optimizer, max_grad_norm=0.5, compile=True)
    by_hand = make_sd_loss(loss_class)  # and Adam from its equations, independent of torch's
    hand = HandAdam(by_hand.parameters(), lr=1e-2, eps=1e-5, max_grad_norm=0.5)
    batches = minibatches(loss, 4)
    for i, minibatch in enumerate(batches):
        if i == 2:  # a learning-rate schedule writes the group's lr; the graph reads it
            for group in (*optimizer.param_groups, *reference_optimizer.param_groups):
                group["lr"] = 5e-3
            hand.lr = 5e-3
            torch.compiler.set_stance("fail_on_recompile")
        try:
            out = step(minibatch)
        finally:
            torch.compiler.set_stance("default")
        hand_step(by_hand, hand, minibatch, LOSS_KEYS)
        expected = textbook_step(reference, reference_optimizer, minibatch, 0.5)
        for key in ("loss_objective", "loss_critic", "kept_fraction"):
            torch.testing.assert_close(out[key], expected[key], rtol=1e-5, atol=1e-6)
        assert not out["loss_objective"].requires_grad
    initial = make_sd_loss(loss_class).parameters()
    for p, q, p0 in zip(loss.parameters(), reference.parameters(), initial, strict=True):
        assert not torch.equal(p, p0), "the steps must move every parameter"
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for p, q in zip(loss.parameters(), by_hand.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for p, q in zip(loss.parameters(), reference.parameters(), strict=True):
        state, reference_state = optimizer.state[p], reference_optimizer.state[q]
        assert float(state["step"]) == float(reference_state["step"]) == len(batches)
        torch.testing.assert_close(state["exp_avg_sq"], reference_state["exp_avg_sq"])


def test_a_loss_dynamo_cannot_trace_whole_falls_back_to_the_compiled_forward():
    # TorchRL's OneHotCategorical (the Atari policy's distribution) stops Dynamo's full trace
    def one_hot_loss():
        actor, critic = make_actor("one_hot"), make_critic()
        return SDClipPPOLoss(actor, critic, delta=0.3, normalize_advantage=True, functional=False)

    loss, reference = one_hot_loss(), one_hot_loss()
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    reference_optimizer = torch.optim.Adam(reference.parameters(), lr=1e-2)
    step = MinibatchStep(loss, optimizer, max_grad_norm=0.5, compile=True)
    batches = minibatches(loss, 2)
    with pytest.warns(UserWarning, match="cannot be traced as one graph"):
        out = step(batches[0])
    expected = textbook_step(reference, reference_optimizer, batches[0], 0.5)
    torch.testing.assert_close(out["loss_objective"], expected["loss_objective"])
    step(batches[1])
    textbook_step(reference, reference_optimizer, batches[1], 0.5)
    for p, q in zip(loss.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_compiled_step_resumes_from_a_loaded_optimizer_state():
    loss = make_sd_loss()
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    step = MinibatchStep(loss, optimizer, max_grad_norm=0.5, compile=True)
    first, second = minibatches(loss, 2)
    step(first)
    saved = copy.deepcopy((loss.state_dict(), optimizer.state_dict()))
    step(second)

    restored = make_sd_loss()
    restored_optimizer = torch.optim.Adam(restored.parameters(), lr=1e-2)
    restored.load_state_dict(saved[0])
    restored_optimizer.load_state_dict(saved[1])  # new state tensors: read at every call
    MinibatchStep(restored, restored_optimizer, max_grad_norm=0.5, compile=True)(second)
    for p, q in zip(loss.parameters(), restored.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(
    ("make_optimizer", "error", "message"),
    [
        (lambda ps: torch.optim.SGD(ps, lr=0.1), TypeError, "SGD"),
        (lambda ps: torch.optim.Adam(ps, amsgrad=True), ValueError, "amsgrad"),
        (
            lambda ps: torch.optim.Adam([{"params": ps[:1]}, {"params": ps[1:]}]),
            ValueError,
            "got 2",
        ),
    ],
    ids=["not-adam", "amsgrad", "two-groups"],
)
def test_an_unsupported_optimizer_is_refused_by_name(make_optimizer, error, message):
    loss = make_sd_loss()
    with pytest.raises(error, match=message):
        MinibatchStep(loss, make_optimizer(list(loss.parameters())), compile=True)


def test_a_functional_loss_is_refused_when_compiled():
    loss = SDClipPPOLoss(make_actor(), make_critic(), delta=0.3)  # functional=True by default
    with pytest.raises(ValueError, match="functional=False"):
        MinibatchStep(loss, torch.optim.Adam(loss.parameters()), compile=True)


def test_parameters_outside_the_loss_are_refused():
    loss = make_sd_loss()
    stranger = torch.nn.Parameter(torch.zeros(2))
    with pytest.raises(ValueError, match=r"\[0\]"):
        MinibatchStep(loss, torch.optim.Adam([stranger]), compile=True)


# -- against Adam written out from its equations ----------------------------------------------


class HandAdam:
    """Adam from Kingma and Ba's equations, after clipping by the total gradient norm.

    ``g <- g min(1, c / (||g|| + 1e-6))``; ``m <- b1 m + (1 - b1) g``; ``v <- b2 v + (1 - b2) g^2``;
    ``theta <- theta - lr (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)``.
    """

    def __init__(self, parameters, *, lr, eps=1e-8, betas=(0.9, 0.999), max_grad_norm=None):
        self.parameters = list(parameters)
        self.lr, self.eps, (self.b1, self.b2) = lr, eps, betas
        self.max_grad_norm = max_grad_norm
        self.m = [torch.zeros_like(p) for p in self.parameters]
        self.v = [torch.zeros_like(p) for p in self.parameters]
        self.t = 0

    @torch.no_grad()
    def step(self, grads):
        if self.max_grad_norm is not None:
            norm = torch.sqrt(sum((g.double() ** 2).sum() for g in grads)).float()
            scale = torch.clamp(self.max_grad_norm / (norm + 1e-6), max=1.0)
            grads = [g * scale for g in grads]
        self.t += 1
        for p, g, m, v in zip(self.parameters, grads, self.m, self.v, strict=True):
            m.mul_(self.b1).add_((1 - self.b1) * g)
            v.mul_(self.b2).add_((1 - self.b2) * g * g)
            m_hat = m / (1 - self.b1**self.t)
            v_hat = v / (1 - self.b2**self.t)
            p.sub_(self.lr * m_hat / (v_hat.sqrt() + self.eps))


def hand_step(loss, hand, minibatch, loss_keys):
    out = loss(minibatch)
    total = sum(out[key] for key in loss_keys if key in out.keys())
    grads = torch.autograd.grad(total, hand.parameters)
    hand.step(grads)


def recipe_optimizer(loss, critic, **algo):
    """The recipe's own optimizer and minibatch step (``recipes/train.py``'s make_optimizer)."""
    from omegaconf import OmegaConf
    from recipe_train import load_recipe

    cfg = OmegaConf.create({"algo": algo, "compile": algo.pop("compile")})
    return load_recipe().make_optimizer(cfg, loss, critic)


def test_the_recipe_s_fused_adam_step_is_adam_s_equations():
    """PPO and ESPO in the recipe: fused Adam on every parameter, gradients clipped at 0.5."""
    loss, reference = make_sd_loss(), make_sd_loss()
    optimizer, step = recipe_optimizer(
        loss,
        loss.critic_network,
        family="ppo",
        lr=1e-2,
        adam_eps=1e-5,
        max_grad_norm=0.5,
        compile=False,
    )
    assert optimizer.defaults["fused"]
    hand = HandAdam(reference.parameters(), lr=1e-2, eps=1e-5, max_grad_norm=0.5)
    for minibatch in minibatches(loss, 3):
        step(minibatch)
        hand_step(reference, hand, minibatch, LOSS_KEYS)
    for p, q in zip(loss.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
def test_the_recipe_s_trpo_critic_step_moves_the_critic_only(compile):
    """TRPO in the recipe: fused Adam on the critic's parameters, on loss_critic, no clipping."""
    from torchrl_sd import SDTRPOLoss

    def trpo_loss():
        return SDTRPOLoss(make_actor(), make_critic(), rho=0.01, functional=False)

    loss, reference = trpo_loss(), trpo_loss()
    actor_before = [p.detach().clone() for p in loss.actor_network.parameters()]
    optimizer, step = recipe_optimizer(
        loss, loss.critic_network, family="trpo", critic_lr=1e-2, compile=compile
    )
    assert optimizer.defaults["fused"]
    # with its own parameters only: on Atari's shared torso, Adam would move the policy too
    critic_ids = {id(p) for p in loss.critic_network.parameters()}
    assert {id(p) for p in optimizer.param_groups[0]["params"]} == critic_ids
    hand = HandAdam(reference.critic_network.parameters(), lr=1e-2)
    for minibatch in [make_batch(loss.actor_network, seed=seed) for seed in range(3)]:
        step(minibatch)
        hand_step(reference, hand, minibatch, ("loss_critic",))
    for p, q in zip(
        loss.critic_network.parameters(), reference.critic_network.parameters(), strict=True
    ):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for p, p0 in zip(loss.actor_network.parameters(), actor_before, strict=True):
        assert torch.equal(p, p0)
