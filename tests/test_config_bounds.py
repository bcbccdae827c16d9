"""Every numeric field of the recipe's configuration is refused outside its declared bound."""

from __future__ import annotations

import contextlib
import math

import pytest
from omegaconf import OmegaConf
from recipe_train import compose_config, load_recipe

from torchrl_sd.training.validation import BOUNDS, ConfigError, validate_config

#: A preset of each algorithm family: each bounded field is walked on one that has it.
FAMILY_PRESETS = {"ppo": "sd_ppo", "espo": "sd_espo", "trpo": "sd_trpo"}


@pytest.fixture(scope="module")
def configs():
    return {
        family: compose_config(f"algo={preset}", "env=hopper", "compile=false", "device=cpu")
        for family, preset in FAMILY_PRESETS.items()
    }


SIZES = ("total_frames", "num_envs", "algo.frames_per_batch", "algo.minibatch_size")


@contextlib.contextmanager
def with_value(cfg, key: str, value, accepted: bool):
    """``cfg`` with ``key`` set, the relational checks (batch multiples, budget) kept true; then
    restored (a copy of a composed config per value would take most of the test's time)."""
    changed = ("total_frames", key, *(SIZES if key in SIZES and accepted else ()))
    saved = {name: OmegaConf.select(cfg, name) for name in changed}
    OmegaConf.update(cfg, "total_frames", 10**9)
    if key in SIZES and accepted:  # a valid size: the others equal to it, a budget of one batch
        for other in SIZES:
            OmegaConf.update(cfg, other, value)
    OmegaConf.update(cfg, key, value)
    try:
        yield cfg
    finally:
        for name, original in saved.items():
            OmegaConf.update(cfg, name, original)


def outside_and_inside(bound) -> list[tuple[object, bool]]:
    """Values just outside each finite end (refused), at or just inside it (accepted)."""
    step = 1 if bound.integer else 1e-9
    cases: list[tuple[object, bool]] = []
    for end, open_, direction in (
        (bound.low, bound.low_open, 1),
        (bound.high, bound.high_open, -1),
    ):
        if not math.isfinite(end):
            continue
        if bound.integer:
            end = int(end)
        cases.append((end - direction * step, False))
        cases.append((end, not open_))
        cases.append((end + direction * step, True))
    cases += [(math.nan, False), (math.inf, False), ("abc", False), (True, False)]
    cases.append((None, bound.allow_none))
    if bound.integer:
        cases.append((bound.low + 0.5, False))
    return cases


@pytest.mark.parametrize("key", sorted(BOUNDS))
def test_each_end_of_each_declared_bound_is_refused_or_accepted(configs, key):
    bound = BOUNDS[key]
    families = bound.families or ("ppo", "trpo")
    for family in families:
        for value, accepted in outside_and_inside(bound):
            with with_value(configs[family], key, value, accepted) as cfg:
                if accepted:
                    validate_config(cfg)
                    continue
                with pytest.raises(ConfigError) as raised:
                    validate_config(cfg)
            assert str(raised.value).startswith(f"{key} must be"), (value, str(raised.value))


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("algo.max_grad_norm", -1),
        ("algo.critic_coeff", -3),
        ("algo.adam_eps", 0),
        ("algo.gamma", 2),
        ("eval.max_steps", 0),
        ("threads", 0),
    ],
)
def test_a_nonsense_value_stops_the_recipe_with_one_error_line_before_any_env(
    tmp_path, capsys, monkeypatch, key, value
):
    recipe = load_recipe()

    def no_env(*args, **kwargs):
        raise AssertionError("an environment was built")

    monkeypatch.setattr(recipe, "make_env", no_env)
    cfg = compose_config("env=hopper", "compile=false", "device=cpu", f"{key}={value}")
    assert recipe.run_reporting_errors(cfg, tmp_path / "run") == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert lines == [f"error: {key} must be {BOUNDS[key].describe()}, got {value!r}."]
    assert not (tmp_path / "run").exists()
