"""Every ``conf/algo`` x ``conf/env`` preset pair composes, validates and trains one iteration.

The pairs come from the files in ``conf/``, so that a new preset cannot escape the test. The
preset's own values are validated first; the short training run then shrinks the batch (16
frames from one simulator, one epoch or two critic steps) so that each pair takes about a second
(a DeepMind Control dog, whose checkpointed physics state is large, about three).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from recipe_train import compose_config, presets, train_in_process

from torchrl_sd.training.run_files import read_metrics
from torchrl_sd.training.validation import validate_config

PAIRS = list(itertools.product(presets("algo"), presets("env")))


def test_the_presets_are_discovered():
    assert {"ppo", "sd_trpo", "espo_mb"} <= set(presets("algo"))
    assert {"atari", "hopper", "dog_run"} <= set(presets("env"))
    assert len(PAIRS) == len(presets("algo")) * len(presets("env"))


@pytest.mark.parametrize(("algo", "env"), PAIRS, ids=[f"{a}-{e}" for a, e in PAIRS])
def test_every_preset_pair_validates_and_trains_one_iteration(
    tmp_path: Path, algo: str, env: str
) -> None:
    preset = compose_config(f"algo={algo}", f"env={env}")
    validate_config(preset)  # the preset's own values

    frames_per_batch = 16  # two minibatches of 8
    cfg = compose_config(
        f"algo={algo}",
        f"env={env}",
        "num_envs=1",  # each ALE simulator takes 0.4 s to load its game
        f"algo.frames_per_batch={frames_per_batch}",
        "algo.minibatch_size=8",
        "algo.epochs=1",
        f"total_frames={frames_per_batch}",
        "eval.interval_frames=0",
        "progress=false",
        "compile=false",
        *(["algo.critic_steps=2"] if preset.algo.family == "trpo" else []),
    )
    result = train_in_process(cfg, tmp_path)
    assert result["iterations"] == 1 and result["frames"] == frames_per_batch
    (row,) = read_metrics(tmp_path)
    assert row["optimizer_steps"] > 0
