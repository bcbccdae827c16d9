"""What a TorchRL user meets when swapping the class name: the losses behave as their parents.

A shared actor-critic trunk (TorchRL's ``ActorValueOperator``), per-token log-ratios, a mask
that drops nothing, every keyword the TorchRL parent takes (read from its signature, so that a
TorchRL release that adds one shows up here), misspelled keywords, ``delta`` handled as TorchRL
handles ``clip_epsilon``, and one line to log every diagnostic.
"""

from __future__ import annotations

import copy
import inspect
import math
from pathlib import Path

import pytest
import torch
from conftest import make_actor, make_batch, make_critic
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from test_torchrl_parity import assert_torchrl_outputs, per_token_batch
from torchrl.modules import ActorValueOperator, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss, KLPENPPOLoss, PPOLoss
from torchrl.objectives.llm import GRPOLoss
from torchrl.objectives.multiagent import IPPOLoss, MAPPOLoss

from torchrl_sd import (
    QuantileThreshold,
    SDClipPPOLoss,
    SDESPOLoss,
    SDGRPOLoss,
    SDIPPOLoss,
    SDKLPENPPOLoss,
    SDMAPPOLoss,
    SDTRPOLoss,
    VarianceTargetThreshold,
)

TORCHRL_PARENTS = {
    SDClipPPOLoss: ClipPPOLoss,
    SDESPOLoss: PPOLoss,
    SDTRPOLoss: PPOLoss,
    SDKLPENPPOLoss: KLPENPPOLoss,
    SDMAPPOLoss: MAPPOLoss,
    SDIPPOLoss: IPPOLoss,
    SDGRPOLoss: GRPOLoss,
}


def shared_trunk_agent(seed: int = 0) -> tuple[TensorDictModule, TensorDictModule]:
    """TorchRL's shared actor-critic: the heads read the trunk's ``"hidden"``."""
    torch.manual_seed(seed)
    common = TensorDictModule(torch.nn.Linear(3, 8), in_keys=["observation"], out_keys=["hidden"])
    head = TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(8, 4), NormalParamExtractor()),
        in_keys=["hidden"],
        out_keys=["loc", "scale"],
    )
    policy = ProbabilisticActor(
        head, in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True
    )
    value = ValueOperator(torch.nn.Linear(8, 1), in_keys=["hidden"])
    agent = ActorValueOperator(common, policy, value)
    return agent.get_policy_operator(), agent.get_value_head()


def shared_trunk_batch(actor: TensorDictModule, n: int = 32) -> TensorDict:
    generator = torch.Generator().manual_seed(3)
    with torch.no_grad():
        data = actor(TensorDict({"observation": torch.randn(n, 3, generator=generator)}, [n]))
    data["action_log_prob"] += 0.3 * torch.randn(n, generator=generator)
    data["advantage"] = torch.randn(n, 1, generator=generator)
    data["value_target"] = torch.randn(n, 1, generator=generator)
    # as a collector that keeps only what the loss reads: the trunk's output is not stored
    return data.exclude("hidden", "loc", "scale")


@pytest.mark.parametrize(
    ("make_sd", "torchrl_class"),
    [
        (lambda a, c: SDClipPPOLoss(a, c, delta=None), ClipPPOLoss),
        (lambda a, c: SDESPOLoss(a, c, delta=None), PPOLoss),
    ],
    ids=["SDClipPPOLoss", "SDESPOLoss"],
)
def test_no_dropout_is_torchrl_with_a_shared_trunk(make_sd, torchrl_class):
    actor, critic = shared_trunk_agent()
    batch = shared_trunk_batch(actor)
    # the critic reads the trunk's output of the actor's pass: the trunk is in both modules
    ref_actor, ref_critic = copy.deepcopy((actor, critic))
    assert_torchrl_outputs(
        make_sd(actor, critic),
        torchrl_class(ref_actor, ref_critic),
        batch,
        (actor, critic),
        (ref_actor, ref_critic),
    )


def test_dropout_trains_with_a_shared_trunk():
    actor, critic = shared_trunk_agent()
    batch = shared_trunk_batch(actor)
    loss = SDClipPPOLoss(actor, critic, delta=0.2)
    out = loss(batch)
    assert 0 < out["kept_fraction"] < 1
    (out["loss_objective"] + out["loss_critic"]).backward()
    trunk = actor.module[0].module  # the ActorValueOperator's common module
    assert trunk.weight.grad is not None and trunk.weight.grad.abs().sum() > 0


def assert_same_torchrl_outputs(sd_out: TensorDict, ref_out: TensorDict) -> None:
    """Every TorchRL output, with TorchRL's shape and (up to rounding) value."""
    for key in ref_out.keys(True, True):
        assert sd_out[key].shape == ref_out[key].shape, (key, sd_out[key].shape)
        torch.testing.assert_close(sd_out[key], ref_out[key], msg=key)


@pytest.mark.parametrize(("sd_class", "torchrl_class"), [(SDClipPPOLoss, ClipPPOLoss)])
def test_a_mask_that_drops_nothing_changes_no_torchrl_output(sd_class, torchrl_class):
    actor, critic = shared_trunk_agent()
    batch = shared_trunk_batch(actor)
    ref_actor, ref_critic = copy.deepcopy((actor, critic))
    sd_loss = sd_class(actor, critic, delta=1e6, normalize_advantage=True)
    assert bool(sd_loss.dropout_mask(batch).all())
    torch.manual_seed(0)  # the same Monte-Carlo entropy sample (TanhNormal) for both
    sd_out = sd_loss(batch.clone())
    torch.manual_seed(0)
    ref_out = torchrl_class(ref_actor, ref_critic, normalize_advantage=True)(batch.clone())
    assert_same_torchrl_outputs(sd_out, ref_out)


@pytest.mark.parametrize(
    ("sd_class", "torchrl_class"), [(SDClipPPOLoss, ClipPPOLoss), (SDESPOLoss, PPOLoss)]
)
def test_per_token_statistics_keep_torchrl_shape_under_dropout(sd_class, torchrl_class):
    actor, batch = per_token_batch(tokens=3)
    settings = dict(entropy_bonus=False, normalize_advantage=False, critic_coeff=None)
    ref_out = ClipPPOLoss(copy.deepcopy(actor), None, **settings)(batch.clone())
    assert ref_out["ESS"].shape == (3,), "TorchRL: one ESS per token, over the batch"
    # a mask that drops nothing: TorchRL's outputs unchanged, ESS included
    nothing_dropped = sd_class(actor, None, delta=1e6, **settings)(batch.clone())
    parent_out = torchrl_class(copy.deepcopy(actor), None, **settings)(batch.clone())
    assert_same_torchrl_outputs(nothing_dropped, parent_out)
    # a mask that drops some tokens: ESS is still TorchRL's, from every token's ratio
    out = sd_class(actor, None, delta=0.2, **settings)(batch.clone())
    assert 0 < out["kept_fraction"] < 1
    with torch.no_grad():
        log_ratio = actor.get_dist(batch).log_prob(batch["action"]) - batch["action_log_prob"]
    ratio = log_ratio.exp()  # [batch, tokens]
    expected = ratio.sum(0) ** 2 / (ratio.shape[0] * (ratio**2).sum(0))
    torch.testing.assert_close(out["ESS"], expected)
    kept = ratio[(ratio - 1).abs() < 0.2]
    torch.testing.assert_close(out["kept_ESS"], kept.sum() ** 2 / (kept.numel() * (kept**2).sum()))


# -- keywords ------------------------------------------------------------------------------


def torchrl_keywords(torchrl_class: type) -> dict[str, object]:
    """Every keyword of the TorchRL constructors ``torchrl_class`` chains to, with its default."""
    keywords = {}
    for base in torchrl_class.__mro__:
        if not base.__module__.startswith("torchrl.") or "__init__" not in base.__dict__:
            continue
        for name, parameter in inspect.signature(base.__init__).parameters.items():
            kinds = (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY)
            if parameter.kind in kinds and parameter.default is not parameter.empty:
                keywords.setdefault(name, parameter.default)
    # the positional networks, and their aliases, are given positionally below
    for name in ("actor_network", "critic_network", "actor", "critic"):
        keywords.pop(name, None)
    return keywords


def networks(sd_class: type) -> tuple:
    if sd_class is SDGRPOLoss:
        return (torch.nn.Linear(1, 1),)
    return make_actor("normal"), make_critic()


@pytest.mark.parametrize("sd_class", list(TORCHRL_PARENTS), ids=lambda c: c.__name__)
def test_every_keyword_of_the_torchrl_parent_is_accepted(sd_class):
    keywords = torchrl_keywords(TORCHRL_PARENTS[sd_class])
    assert len(keywords) >= 10, "the parent's signature was read"
    loss = sd_class(*networks(sd_class), **keywords)
    assert isinstance(loss, TORCHRL_PARENTS[sd_class])


@pytest.mark.parametrize(
    ("build", "unknown", "nearest"),
    [
        (lambda **kw: SDTRPOLoss(make_actor(), make_critic(), **kw), "delta", "rho"),
        (lambda **kw: SDClipPPOLoss(make_actor(), make_critic(), **kw), "detla", "delta"),
        (lambda **kw: SDClipPPOLoss(make_actor(), make_critic(), **kw), "rho", "delta"),
        (lambda **kw: SDESPOLoss(make_actor(), make_critic(), **kw), "delta_es", "delta"),
        (lambda **kw: SDESPOLoss(make_actor(), make_critic(), **kw), "clip_epsilon", "delta"),
        (lambda **kw: SDKLPENPPOLoss(make_actor(), make_critic(), **kw), "dtrag", "dtarg"),
        (lambda **kw: SDMAPPOLoss(make_actor(), make_critic(), **kw), "entropy_coef", None),
        (lambda **kw: SDGRPOLoss(torch.nn.Linear(1, 1), **kw), "detla", "delta"),
    ],
)
def test_an_unknown_keyword_is_refused_with_the_nearest_name(build, unknown, nearest):
    suggestion = f"; did you mean {nearest!r}" if nearest else ""
    with pytest.raises(TypeError, match=f"unexpected keyword argument {unknown!r}{suggestion}"):
        build(**{unknown: 0.5})


# -- delta as clip_epsilon ------------------------------------------------------------------


def hand_kept(actor, batch, delta: float) -> torch.Tensor:
    with torch.no_grad():
        ratio = (actor.get_dist(batch).log_prob(batch["action"]) - batch["action_log_prob"]).exp()
    return (ratio - 1).abs() < delta


def test_delta_is_a_buffer_annealed_in_place_and_saved():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    loss = SDClipPPOLoss(actor, critic, delta=torch.tensor(0.5))
    assert isinstance(loss.delta, torch.Tensor) and "delta" in dict(loss.named_buffers())
    buffer = loss.delta
    loss.delta = 0.2  # a float, as clip_epsilon is scheduled
    assert loss.delta is buffer and float(loss.delta) == pytest.approx(0.2)
    assert torch.equal(loss.dropout_mask(batch), hand_kept(actor, batch, 0.2))
    loss.delta.fill_(0.3)
    assert torch.equal(loss.dropout_mask(batch), hand_kept(actor, batch, 0.3))
    state = loss.state_dict()
    assert float(state["delta"]) == pytest.approx(0.3)
    other = SDClipPPOLoss(make_actor("normal"), make_critic(), delta=1.0)
    other.load_state_dict(state)
    assert float(other.delta) == pytest.approx(0.3)
    # into TorchRL's parent: delta is the one key it does not know
    parent = ClipPPOLoss(make_actor("normal"), make_critic())
    result = parent.load_state_dict(state, strict=False)
    assert list(result.unexpected_keys) == ["delta"] and not result.missing_keys


@pytest.mark.parametrize("bad", [-3.0, 0.0, float("nan"), torch.tensor([0.1, 0.2]), "0.5", True])
def test_a_bad_delta_is_refused_on_assignment_as_at_construction(bad):
    with pytest.raises(ValueError) as at_construction:
        SDClipPPOLoss(make_actor("normal"), make_critic(), delta=bad)
    loss = SDClipPPOLoss(make_actor("normal"), make_critic(), delta=0.5)
    with pytest.raises(ValueError) as on_assignment:
        loss.delta = bad
    assert str(on_assignment.value) == str(at_construction.value)
    assert str(on_assignment.value).startswith("delta must be a positive finite number")
    assert float(loss.delta) == 0.5, "a refused value leaves delta as it was"


def test_delta_goes_from_a_number_to_a_criterion_and_back():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    loss = SDClipPPOLoss(actor, critic, delta=0.5)
    loss.delta = QuantileThreshold(0.5)
    assert isinstance(loss.delta, QuantileThreshold) and "delta" not in dict(loss.named_buffers())
    assert loss.dropout_mask(batch).float().mean() == pytest.approx(0.5, abs=0.05)
    loss.delta = 0.25
    assert "delta" in dict(loss.named_buffers()) and "delta" not in dict(loss.named_children())
    assert torch.equal(loss.dropout_mask(batch), hand_kept(actor, batch, 0.25))
    loss.delta = None
    assert bool(loss.dropout_mask(batch).all()) and "delta" not in loss.state_dict()
    loss.delta = 0.25
    assert torch.equal(loss.dropout_mask(batch), hand_kept(actor, batch, 0.25))


def test_rho_refuses_a_criterion_that_does_not_apply_to_the_kl_on_assignment():
    loss = SDTRPOLoss(make_actor("normal"), make_critic(), rho=0.01)
    with pytest.raises(ValueError, match="does not apply to SD-TRPO's per-state KL"):
        loss.rho = VarianceTargetThreshold(0.1)
    loss.rho = 0.02
    assert float(loss.rho) == pytest.approx(0.02)


# -- one line to log everything -------------------------------------------------------------


def test_diagnostic_keys_select_every_statistic_once():
    actor, critic = make_actor("normal"), make_critic()
    loss = SDClipPPOLoss(actor, critic, delta=0.3)
    out = loss(make_batch(actor))
    logged = out.select(*loss.diagnostic_keys)
    expected = {
        *("entropy", "kl_approx", "clip_fraction", "ESS", "max_ratio", "mean_ratio"),
        *("kept_fraction", "kept_surrogate_variance", "kept_ratio_max", "kept_ratio_min"),
        *("kept_ESS", "kept_clip_fraction", "ratio_mean_bias", "ratio_deviation"),
    }
    assert set(logged.keys()) == expected
    assert all(value.numel() == 1 for value in logged.values())


# -- SD-GRPO's kept tokens ------------------------------------------------------------------


class CountingTokenPolicy(torch.nn.Module):
    """One logit vector per token (uniform over 4), counting the distributions it builds."""

    def __init__(self) -> None:
        super().__init__()
        self.logits = torch.nn.Parameter(torch.zeros(2, 4, 4))
        self.passes = 0

    def get_dist(self, tensordict, logits_key="logits"):
        from torchrl.modules.distributions import LLMMaskedCategorical

        self.passes += 1
        return LLMMaskedCategorical(self.logits, tensordict["mask"])


def grpo_batch() -> TensorDict:
    return TensorDict(
        {
            "mask": torch.ones(2, 4, dtype=torch.bool),
            ("tokens", "full"): torch.zeros(2, 4, dtype=torch.long),
            ("log_probs", "full"): torch.tensor([[-1.4, -1.4, -0.6, -1.4]]).expand(2, 4),
            "advantage": torch.ones(2, 4, 1),
        },
        batch_size=[2],
    )


def test_sd_grpo_reports_the_kept_tokens_from_the_pass_it_makes():
    # pi = 1/4 for every token: r = exp(log(1/4) - stored), 1.0138 thrice and 0.4556 once a row
    policy, reference = CountingTokenPolicy(), CountingTokenPolicy()
    loss = SDGRPOLoss(policy, delta=0.5, entropy_bonus=False)
    out = loss(grpo_batch())
    kept_ratio = math.exp(math.log(1 / 4) + 1.4)
    assert float(out.kept_fraction) == pytest.approx(0.75)
    assert float(out.kept_ratio_max) == pytest.approx(kept_ratio)
    assert float(out.kept_ratio_min) == pytest.approx(kept_ratio)
    GRPOLoss(reference, entropy_bonus=False)(grpo_batch())
    assert policy.passes == reference.passes == 1, "no forward beyond GRPO's own"
    assert {key: getattr(out, key) for key in loss.diagnostic_keys}.keys() == {
        "clip_fraction",
        "kl_approx",
        "ESS",
        "kept_fraction",
        "kept_ratio_max",
        "kept_ratio_min",
    }


# -- the recipe's losses with a shared trunk -------------------------------------------------


@pytest.mark.parametrize("algo", ["ppo", "sd_ppo", "espo", "sd_espo"])
def test_the_recipe_losses_train_a_shared_trunk(algo):
    # the recipe builds its losses from the configuration and stores only what they read
    # (minibatch_keys): the trunk's output is not among the stored entries
    from hydra import compose, initialize_config_dir

    from torchrl_sd.training.builders import make_loss, minibatch_keys

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base=None):
        cfg = compose("config", overrides=["env=hopper", "compile=false", f"algo={algo}"])
    actor, critic = shared_trunk_agent()
    loss = make_loss(cfg.algo, actor, critic)
    batch = shared_trunk_batch(actor).select(*minibatch_keys(loss), strict=False)
    assert "hidden" not in batch.keys()
    out = loss(batch)
    (out["loss_objective"] + out["loss_critic"]).backward()
    trunk = actor.module[0].module
    assert trunk.weight.grad is not None and trunk.weight.grad.abs().sum() > 0


def test_an_annealed_delta_reaches_the_compiled_forward_without_recompiling():
    actor, critic = make_actor("normal"), make_critic()
    batch = make_batch(actor)
    loss = SDClipPPOLoss(actor, critic, delta=0.5)
    compiled = torch.compile(loss)
    compiled(batch.clone())
    for delta in (0.2, 0.05):
        loss.delta = delta  # as a schedule anneals clip_epsilon
        torch.compiler.set_stance("fail_on_recompile")
        try:
            out = compiled(batch.clone())
        finally:
            torch.compiler.set_stance("default")
        kept = hand_kept(actor, batch, delta)
        torch.testing.assert_close(out["kept_fraction"], kept.float().mean())
