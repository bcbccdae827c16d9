"""The criteria presets of conf/algo: composed by Hydra, validated, built into the losses."""

from pathlib import Path

import pytest
from conftest import make_actor, make_critic
from hydra import compose, initialize_config_dir

from torchrl_sd import AdaptiveThreshold, QuantileThreshold, VarianceTargetThreshold
from torchrl_sd.training.builders import make_loss
from torchrl_sd.training.validation import ConfigError, validate_config

CONF = Path(__file__).resolve().parents[1] / "conf"


def composed(*overrides: str):
    # the recipe registers its resolvers on import; the ones these presets use are plain values
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose("config", overrides=["env=hopper", "compile=false", *overrides])


@pytest.mark.parametrize(
    ("preset", "criterion", "setting"),
    [
        ("sd_ppo_quantile", QuantileThreshold, ("q", 0.9)),
        ("sd_ppo_variance", VarianceTargetThreshold, ("target", 1.0)),
        ("sd_ppo_adaptive", AdaptiveThreshold, ("target", 0.95)),
    ],
)
def test_each_criterion_preset_builds_its_criterion(preset, criterion, setting):
    cfg = composed(f"algo={preset}")
    validate_config(cfg)
    assert cfg.algo.name == preset and cfg.algo.baseline == "ppo"
    loss = make_loss(cfg.algo, make_actor(), make_critic())
    assert isinstance(loss.delta, criterion)
    name, value = setting
    assert getattr(loss.delta, name) == value
    if criterion is AdaptiveThreshold:  # starts at the paper's MuJoCo delta
        assert float(loss.delta.delta) == cfg.env.sd_ppo_delta == 1.0
        assert "delta.delta" in loss.state_dict()


def test_the_fixed_criterion_is_the_paper_s_delta():
    cfg = composed("algo=sd_ppo")
    assert cfg.algo.dropout.criterion == "fixed"
    assert make_loss(cfg.algo, make_actor(), make_critic()).delta == 1.0


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("algo=sd_ppo", "algo.dropout.criterion=median"), r"algo\.dropout\.criterion.*'median'"),
        (("algo=sd_ppo_quantile", "algo.dropout.quantile=1.5"), r"algo\.dropout\.quantile.*1\.5"),
        (("algo=sd_ppo_quantile", "algo.dropout.quantile=0"), r"algo\.dropout\.quantile.*\b0\b"),
        (
            ("algo=sd_ppo_variance", "algo.dropout.variance_target=0"),
            r"algo\.dropout\.variance_target.*\b0\b",
        ),
        (
            ("algo=sd_ppo_adaptive", "algo.dropout.delta=null"),
            r"algo\.dropout\.delta, which is null",
        ),
        (
            ("algo=sd_ppo_adaptive", "algo.dropout.adaptive_target=1"),
            r"algo\.dropout\.adaptive_target.*\b1\b",
        ),
        (
            ("algo=sd_trpo", "algo.dropout.criterion=variance"),
            r"algo\.dropout\.criterion.*'variance'",
        ),
        (("algo=trpo", "algo.dropout.criterion=adaptive"), r"algo\.dropout\.rho, which is null"),
    ],
)
def test_bad_criterion_settings_are_one_line_errors(overrides, message):
    with pytest.raises(ConfigError, match=message) as error:
        validate_config(composed(*overrides))
    assert "\n" not in str(error.value)


def test_a_criterion_without_delta_may_compute_its_mask_in_the_buffer():
    validate_config(composed("algo=ppo", "algo.dropout.criterion=quantile", "dropout_mask=buffer"))
    with pytest.raises(ConfigError, match="dropout_mask='buffer' needs sample dropout"):
        validate_config(composed("algo=ppo", "dropout_mask=buffer"))


@pytest.mark.parametrize(
    ("criterion", "kind", "setting"),
    [
        ("quantile", QuantileThreshold, ("q", 0.9)),
        ("adaptive", AdaptiveThreshold, ("target", 0.95)),
    ],
)
def test_sd_trpo_takes_the_criteria_that_read_a_kl(criterion, kind, setting):
    cfg = composed("algo=sd_trpo", f"algo.dropout.criterion={criterion}")
    validate_config(cfg)
    loss = make_loss(cfg.algo, make_actor(), make_critic())
    assert isinstance(loss.rho, kind) and getattr(loss.rho, setting[0]) == setting[1]
    if kind is AdaptiveThreshold:  # starts at the env's rho
        assert float(loss.rho.delta) == pytest.approx(cfg.env.trpo.rho)
    assert make_loss(composed("algo=sd_trpo").algo, make_actor(), make_critic()).rho == 0.01
