"""``torchrl_sd.training.trpo_anatomy``: TRPO's and SD-TRPO's updates on one batch, side by side.

Every expected value is computed here by hand from the policies after each update, which are
made by ``SDTRPOLoss.update_actor`` itself on copies of the actor.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest
import torch
from conftest import make_actor, make_batch, make_critic
from recipe_helpers import describe, run_recipe, tiny
from torch import distributions as d
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sd import SDTRPOLoss
from torchrl_sd.training.trpo_anatomy import main, trust_region_step_anatomy

MAX_KL = RHO = 0.01


def log_probs(actor, batch) -> torch.Tensor:
    with torch.no_grad():
        return actor.get_dist(batch.clone()).log_prob(batch["action"])


def flat(actor) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in actor.parameters()])


def test_the_anatomy_is_that_of_the_two_updates_update_actor_makes():
    torch.manual_seed(0)
    actor = make_actor("normal")
    with set_exploration_type(ExplorationType.RANDOM):
        batch = make_batch(actor, n=128)
    start = flat(actor)

    trpo_actor, sd_actor = copy.deepcopy(actor), copy.deepcopy(actor)
    SDTRPOLoss(trpo_actor, make_critic(), rho=None, max_kl=MAX_KL).update_actor(batch)
    sd_info = SDTRPOLoss(sd_actor, make_critic(), rho=RHO, max_kl=MAX_KL).update_actor(batch)
    kept = sd_info["sample_dropout_mask"]
    assert 0 < kept.sum() < len(kept)

    loss = SDTRPOLoss(actor, make_critic(), rho=RHO, max_kl=MAX_KL)
    anatomy = trust_region_step_anatomy(loss, batch)
    assert torch.equal(flat(actor), start)  # the parameters are restored

    advantage = batch["advantage"].squeeze(-1)
    advantage = (advantage - advantage.mean()) / advantage.std()
    stored = batch["action_log_prob"]
    old_ratio = (log_probs(actor, batch) - stored).exp()
    old_dist = actor.get_dist(batch.clone())
    assert anatomy["kept_fraction"] == pytest.approx(kept.float().mean().item())
    assert anatomy["abs_advantage_kept"] == pytest.approx(advantage[kept].abs().mean().item())
    assert anatomy["abs_advantage_dropped"] == pytest.approx(advantage[~kept].abs().mean().item())
    for name, updated in (("full", trpo_actor), ("masked", sd_actor)):
        gain = ((log_probs(updated, batch) - stored).exp() - old_ratio) * advantage
        with torch.no_grad():
            kl = d.kl_divergence(old_dist, updated.get_dist(batch.clone()))
        assert anatomy[f"{name}_accepted"] == 1.0
        for part, where in (("all", slice(None)), ("kept", kept), ("dropped", ~kept)):
            assert anatomy[f"{name}_gain_{part}"] == pytest.approx(
                gain[where].mean().item(), rel=1e-4, abs=1e-7
            ), (name, part)
        assert anatomy[f"{name}_kl_kept"] == pytest.approx(kl[kept].mean().item(), rel=1e-4)
        assert anatomy[f"{name}_kl_dropped"] == pytest.approx(kl[~kept].mean().item(), rel=1e-4)
    trpo_change, sd_change = flat(trpo_actor) - start, flat(sd_actor) - start
    cosine = (trpo_change @ sd_change / (trpo_change.norm() * sd_change.norm())).item()
    assert anatomy["step_cosine"] == pytest.approx(cosine, rel=1e-4)
    assert anatomy["step_cosine"] < 0.9999  # the two updates do differ
    # TRPO's update optimises the surrogate over all samples: it gains at least as much there
    assert anatomy["full_gain_all"] >= anatomy["masked_gain_all"]


def test_with_every_sample_kept_the_two_updates_are_one():
    actor = make_actor("normal")
    with set_exploration_type(ExplorationType.RANDOM):
        batch = make_batch(actor, n=64)
    anatomy = trust_region_step_anatomy(SDTRPOLoss(actor, make_critic(), rho=1e9), batch)
    assert anatomy["kept_fraction"] == 1.0
    assert anatomy["masked_gain_all"] == pytest.approx(anatomy["full_gain_all"], rel=1e-5)
    assert anatomy["step_cosine"] == pytest.approx(1.0, abs=1e-5)
    assert anatomy["full_gain_dropped"] == 0.0  # no sample dropped: an empty mean is 0


def test_the_anatomy_needs_a_threshold():
    actor = make_actor("normal")
    with pytest.raises(ValueError, match="rho set, got None"):
        trust_region_step_anatomy(SDTRPOLoss(actor, make_critic(), rho=None), make_batch(actor))


def test_bad_run_directories_are_refused_before_any_environment(tmp_path: Path, capsys):
    assert main([str(tmp_path / "nowhere")]) == 2
    assert "nowhere/config.yaml does not exist" in capsys.readouterr().err
    ppo_run = tmp_path / "ppo_run"
    (ppo_run / "checkpoints").mkdir(parents=True)
    (ppo_run / "checkpoints" / "last.pt").write_bytes(b"")
    (ppo_run / "config.yaml").write_text("algo:\n  name: ppo\n  family: ppo\n")
    assert main([str(ppo_run)]) == 2
    assert "a run of 'ppo', not of a TRPO preset" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(ppo_run), "--batches", "0"])
    assert "--batches must be at least 1, got 0" in capsys.readouterr().err


def test_a_trained_run_is_analysed_from_its_checkpoint(tmp_path: Path):
    result = run_recipe(tmp_path, "algo=sd_trpo", "hydra.run.dir=run", *tiny())
    assert result.returncode == 0, describe(result)
    out = tmp_path / "anatomy.json"
    assert main([str(tmp_path / "run"), "--batches", "2", "--out", str(out)]) == 0
    (analysed,) = json.loads(out.read_text())
    iterations = json.loads((tmp_path / "run" / "summary.json").read_text())["iterations"]
    assert (analysed["algo"], analysed["iteration"], analysed["rho"]) == (
        "sd_trpo",
        iterations,
        0.01,
    )
    assert len(analysed["batches"]) == 2
    assert analysed["trained_by"] == analysed["analysed_by"]  # one checkout, the same commit
    assert 0 < analysed["mean"]["kept_fraction"] < 1
    assert all(math.isfinite(value) for value in analysed["mean"].values())
    for key, value in analysed["mean"].items():
        expected = sum(batch[key] for batch in analysed["batches"]) / 2
        assert value == pytest.approx(expected), key


def test_the_table_gives_each_group_its_means_over_runs():
    from torchrl_sd.training.trpo_anatomy import anatomy_table

    def result(env, seed, iteration, full_gain, masked_gain, kept):
        mean = dict.fromkeys(
            (
                "abs_advantage_kept",
                "abs_advantage_dropped",
                "masked_gain_dropped",
                "step_cosine",
            ),
            0.5,
        )
        mean |= {"kept_fraction": kept, "full_gain_all": full_gain, "masked_gain_all": masked_gain}
        return {"env": env, "algo": "sd_trpo", "max_kl": 0.01, "rho": 0.01, "seed": seed,
                "iteration": iteration, "mean": mean}  # fmt: skip

    table = anatomy_table(
        [
            result("Walker2d-v5", 0, 976, 0.08, 0.02, 0.7),
            result("Walker2d-v5", 1, 977, 0.04, 0.04, 0.8),
            result("HalfCheetah-v5", 0, 976, 0.05, 0.05, 0.9),
        ]
    ).splitlines()
    other_rho = result("HalfCheetah-v5", 1, 976, 0.05, 0.05, 0.9) | {"rho": 0.02}
    assert "| 0.01 / 0.02 |" in anatomy_table([other_rho])
    assert len(table) == 4  # heading, rule and one row per task
    walker = next(line for line in table if line.startswith("| Walker2d-v5 "))
    cells = [cell.strip() for cell in walker.strip("|").split("|")]
    assert cells[:6] == ["Walker2d-v5", "`sd_trpo`", "0.01", "976-977", "2", "0.750"]
    assert cells[7] == "0.0600 / 0.0300"
    assert cells[8] == "0.50"  # the share of the mean gains, not the mean of the shares (0.625)


ANATOMY = Path(__file__).resolve().parents[1] / "docs" / "results" / "main1m" / "controls"
ANATOMY = ANATOMY / "trpo_anatomy"


@pytest.mark.parametrize("results", sorted(p.name for p in ANATOMY.glob("*.json")))
def test_each_committed_anatomy_table_is_its_results(results: str):
    from torchrl_sd.training.trpo_anatomy import anatomy_table

    analysed = json.loads((ANATOMY / results).read_text())
    assert anatomy_table(analysed) == (ANATOMY / results).with_suffix(".md").read_text()
    for result in analysed:  # every mean is that of its batches
        for key, value in result["mean"].items():
            batches = result["batches"]
            assert value == pytest.approx(sum(b[key] for b in batches) / len(batches)), key


def test_the_anatomy_rows_on_the_results_page_are_the_committed_tables():
    page = (ANATOMY.parents[3] / "results.md").read_text().splitlines()
    tables = sorted(ANATOMY.glob("*.md"))
    assert {"start.md", "end.md"} <= {table.name for table in tables}
    for table in tables:
        rows = table.read_text().splitlines()[2:]
        assert rows, table.name
        missing = [row for row in rows if row not in page]
        assert not missing, (table.name, missing)
