"""The recipe's ``dropout_mask`` option: the mask from the loss or from the replay buffer."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from recipe_helpers import describe, read_csv, run_recipe, stderr_lines, tiny
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import OneHotCategorical, ProbabilisticActor

from torchrl_sd import SDClipPPOLoss
from torchrl_sd.training.builders import make_replay_buffer


def test_buffer_with_the_mask_writes_the_ratio_mask_at_sampling():
    torch.manual_seed(0)
    actor = ProbabilisticActor(
        TensorDictModule(torch.nn.Linear(3, 4), in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"],
        distribution_class=OneHotCategorical,
        return_log_prob=True,
    )
    loss = SDClipPPOLoss(actor, critic_network=None, critic_coeff=0.0, delta=0.2)
    with torch.no_grad():
        data = actor(TensorDict({"observation": torch.randn(32, 3)}, batch_size=[32]))
    # behaviour log-probabilities moved by -0.3..0.3: ratios from 0.74 to 1.35
    data["action_log_prob"] = data["action_log_prob"] + torch.linspace(-0.3, 0.3, 32)
    algo = SimpleNamespace(frames_per_batch=32, minibatch_size=32)
    plain = make_replay_buffer(algo, loss)
    plain.extend(data)
    assert "sample_dropout_mask" not in plain.sample().keys()
    buffer = make_replay_buffer(algo, loss, dropout_mask="buffer")
    buffer.extend(data)
    minibatch = buffer.sample()
    with torch.no_grad():
        log_prob = actor.get_dist(minibatch).log_prob(minibatch["action"])
    ratio = (log_prob - minibatch["action_log_prob"]).exp()
    expected = (ratio - 1).abs() < 0.2  # SD's two-sided mask, by hand
    assert 0 < expected.sum() < 32
    assert torch.equal(minibatch["sample_dropout_mask"], expected)
    with pytest.raises(ValueError, match="'sampler'"):
        make_replay_buffer(algo, loss, dropout_mask="sampler")


def test_mask_in_buffer_gives_the_losses_metrics(tmp_path: Path) -> None:
    # The transform computes the mask on the sampled minibatch with the parameters before the
    # step on it, as the loss does, with the same operations: eager runs agree to the bit.
    # delta=0.05 drops samples (kept_fraction < 1), so the mask matters.
    short_run = (
        "algo=sd_ppo",
        "env=hopper",
        "algo.frames_per_batch=1024",
        "algo.minibatch_size=256",
        "algo.epochs=4",
        "algo.dropout.delta=0.05",
        *tiny(4096),
    )
    rows = {}
    for where in ("loss", "buffer"):
        result = run_recipe(tmp_path, *short_run, f"dropout_mask={where}", f"hydra.run.dir={where}")
        assert result.returncode == 0, describe(result)
        header, rows[where] = read_csv(tmp_path / where)
    assert len(rows["loss"]) == 4
    assert min(float(row["kept_fraction"]) for row in rows["loss"]) < 1
    for from_loss, from_buffer in zip(rows["loss"], rows["buffer"], strict=True):
        for column in header:
            if column != "wall_time":
                assert from_buffer[column] == from_loss[column], column


@pytest.mark.parametrize(
    ("overrides", "pattern"),
    [
        (("dropout_mask=sampler",), r"dropout_mask\b.*'sampler'"),
        (("dropout_mask=buffer", "algo=sd_trpo"), r"dropout_mask='buffer'.*'sd_trpo'.*TRPO"),
        (("dropout_mask=buffer", "algo=ppo"), r"dropout_mask='buffer'.*'ppo'.*delta=null"),
    ],
    ids=["unknown", "trpo", "no_dropout"],
)
def test_bad_dropout_mask_is_one_error_line(
    tmp_path: Path, overrides: tuple[str, ...], pattern: str
) -> None:
    result = run_recipe(tmp_path, *overrides, "progress=false")
    assert result.returncode == 2, describe(result)
    lines = stderr_lines(result)
    assert len(lines) == 1, describe(result)
    assert re.match(r"error: " + pattern, lines[0]), lines[0]
