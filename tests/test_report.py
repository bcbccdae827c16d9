"""The report tool on synthetic run directories with known returns (no training)."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import runpy
import shutil
import statistics
import sys
from pathlib import Path

import numpy as np
import pytest

from torchrl_sd.report import plots, stats, tables
from torchrl_sd.report.cells import atari_reference_scores, build_cells, read_packaged_text
from torchrl_sd.report.cli import Arguments, main, write_report
from torchrl_sd.report.runs import RECORD_SUFFIX, find_run_dirs, load_run, load_runs
from torchrl_sd.run_schema import cpu_model, final_eval_return, final_return

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

# Final returns (the value every run's last 10 train_return values average to).
FINAL = {
    ("HalfCheetah-v5", "ppo"): [1000.0, 1100.0, 1300.0],
    ("HalfCheetah-v5", "sd_ppo"): [1500.0, 1600.0, 1400.0],
    ("dog-run", "ppo"): [200.0, 220.0, 240.0],
    ("dog-run", "sd_ppo"): [150.0, 160.0, 170.0],
}
FAMILY = {"HalfCheetah-v5": "mujoco", "Pendulum-v1": "mujoco", "dog-run": "dmc"}
FAMILY["ALE/Pong-v5"] = "atari"
BASELINE = {"ppo": "ppo", "sd_ppo": "ppo", "sd_ppo_quantile": "ppo"}
COLUMNS = "iteration frames train_return eval_return kept_fraction surrogate_variance ratio_max "
COLUMNS += "ratio_min ratio_mean_bias"


def write_run(
    path: Path,
    env: str,
    algo: str,
    seed: int,
    final: float,
    status: str | None = "completed",
    eval_return: float | None = None,
    metrics: str | None = None,
    delta: float | None = 0.5,
    variance: float | None = None,
) -> Path:
    """A run of final return ``final``: one early return far off, ten ``final -/+ 1``, an empty."""
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(
        f"algo:\n  name: {algo}\n  baseline: {BASELINE.get(algo, algo)}\n"
        f"  dropout:\n    delta: {'null' if delta is None else delta}\n"
        f"env:\n  name: {env}\n  family: {FAMILY[env]}\nseed: {seed}\n"
    )
    (path / ".hydra").mkdir()  # Hydra's own copy: must not count as another run
    (path / ".hydra" / "config.yaml").write_text("algo: {name: ppo}\n")
    returns = [final - 5000.0] + [final + (-1.0) ** (i + 1) for i in range(10)] + [""]
    rows = [COLUMNS.replace(" ", ",")]
    for i, value in enumerate(returns):
        evaluation = "" if eval_return is None or i < len(returns) - 1 else eval_return
        variance_ = 0.1 * (i + 1) if variance is None else variance
        kept = 1.0 if algo == "ppo" else 0.9
        rows.append(f"{i},{2048 * (i + 1)},{value},{evaluation},{kept},{variance_},1.2,0.8,0.01")
    (path / "metrics.csv").write_text(metrics or "\n".join(rows) + "\n")
    if status is not None:
        error = "RuntimeError: loss is NaN" if status == "failed" else None
        summary = {"status": status, "algo": algo, "env": env, "seed": seed, "error": error}
        (path / "summary.json").write_text(json.dumps(summary))
    return path


def write_runs(root: Path, finals: dict[tuple[str, str], list[float]]) -> Path:
    """One run per (env, algo) and final return, its seed the index."""
    for (env, algo), values in finals.items():
        for seed, final in enumerate(values):
            write_run(root / f"{env.replace('/', '_')}_{algo}_{seed}", env, algo, seed, final)
    return root


def report_of(*dirs: Path, args: tuple[str, ...] = ()) -> Path:
    """The tables (no figures) of the report of ``dirs``, written beside the first."""
    out = dirs[0].parent / f"{dirs[0].name}_report"
    assert main([*map(str, dirs), "--out", str(out), "--no-figures", "--reps", "10", *args]) == 0
    return out


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A nested sweep: 2 envs x {ppo, sd_ppo} x 3 seeds, a failed, an unfinished, a corrupt run."""
    root = tmp_path_factory.mktemp("runs") / "multirun" / "2025-01-01"
    for index, ((env, algo), seed) in enumerate((key, s) for key in FINAL for s in range(3)):
        evaluation = FINAL[env, algo][seed] + 10.0 if env == "HalfCheetah-v5" else None
        path = root / "12-00-00" / str(index)
        write_run(path, env, algo, seed, FINAL[env, algo][seed], eval_return=evaluation)
    write_run(root / "13-00-00" / "0", "dog-run", "sd_ppo", 3, 9999.0, status="failed")
    unfinished = write_run(root / "13-00-00" / "1", "HalfCheetah-v5", "ppo", 3, 9999.0, status=None)
    with open(unfinished / "metrics.csv", "a") as handle:
        handle.write("12,26624,1.5,1e")  # a row cut short while being written
    write_run(root / "13-00-00" / "2", "dog-run", "ppo", 4, 9999.0, metrics="garbage\n\x00,1\n")
    return root.parent


@pytest.fixture(scope="module")
def report(sweep: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    assert main([str(sweep), "--out", str(out), "--reps", "1000"]) == 0
    return out


def read_csv(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


def result(report: Path, env: str, algo: str) -> dict[str, str]:
    return next(r for r in read_csv(report / "results.csv") if (r["env"], r["algo"]) == (env, algo))


def aggregates(report: Path, metric: str = "probability_of_improvement") -> dict[tuple, dict]:
    """The rows of aggregates.csv of ``metric``: (group, algo, baseline) -> row."""
    rows = read_csv(report / "aggregates.csv")
    return {(r["group"], r["algo"], r["baseline"]): r for r in rows if r["metric"] == metric}


def test_final_return_definition_and_config_read_literally(tmp_path: Path, monkeypatch):
    """The final returns' definitions; a config's ``${oc.env:...}`` read as text, never resolved."""
    run = load_run(write_run(tmp_path / "r", "dog-run", "ppo", 0, 123.0))
    assert run.final_return == pytest.approx(123.0) and run.warnings == []
    summary = json.loads((run.path / "summary.json").read_text()) | {"final_return": 100.0}
    (run.path / "summary.json").write_text(json.dumps(summary))
    assert "differs from the report's 123" in load_run(run.path).warnings[0]
    assert final_return([None, 100.0, *range(10), None]) == pytest.approx(4.5)
    assert final_return([1.0, float("nan"), 3.0, float("inf")]) == 2.0
    assert final_return([None]) is None
    with pytest.raises(ValueError, match="window must be at least 1, got 0"):
        final_return([1.0], window=0)
    assert final_eval_return([None, 5.0, 7.0]) == 7.0
    assert final_eval_return([5.0, None]) is None  # an earlier evaluation is at fewer frames
    assert final_eval_return([5.0, float("nan")]) is None and final_eval_return([]) is None
    assert main([str(run.path), "--no-figures", "--reps", "10"]) == 0  # default out: DIR/report
    assert (run.path / "report" / "results.md").exists()
    monkeypatch.setenv("SOME_VAR", "value-of-the-machine")
    run = write_run(tmp_path / "literal" / "a", "dog-run", "ppo", 0, 5.0)
    config = (run / "config.yaml").read_text().replace("name: ppo", "name: ${oc.env:SOME_VAR}")
    (run / "config.yaml").write_text(config + "logger:\n  project: x${oc.env:SOME_VAR}\n")
    out = report_of(tmp_path / "literal")
    texts = {path.name: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    assert len(texts) == 10 and not [n for n, t in texts.items() if b"value-of-the-machine" in t]
    assert result(out, "dog-run", "${oc.env:SOME_VAR}")["n_seeds"] == "1"
    assert "algo.name, logger.project read literally" in texts["results.md"].decode()


def test_results_by_hand_mark_pairs_and_runs_left_out(report: Path):
    for (env, algo), finals in FINAL.items():
        row = result(report, env, algo)
        assert (row["n_seeds"], row["baseline"]) == ("3", "ppo")
        assert float(row["mean"]) == pytest.approx(sum(finals) / 3)
        assert float(row["std"]) == pytest.approx(statistics.stdev(finals))
        # with 3 seeds each extreme resample (all three the lowest) has probability 1/27 > 2.5%
        assert (float(row["ci_low"]), float(row["ci_high"])) == (min(finals), max(finals))
    header = (report / "results.csv").read_text().splitlines()[0].split(",")
    assert header[:8] == "env algo baseline n_seeds mean std n_failed better_than_baseline".split()
    assert len(read_csv(report / "results.csv")) == 4
    better = [result(report, *cell)["better_than_baseline"] for cell in list(FINAL)[1:]]
    assert better == ["true", "", "false"]
    # n_failed: a failed status (sd_ppo), a corrupt metrics.csv (ppo)
    assert [result(report, "dog-run", algo)["n_failed"] for algo in ("ppo", "sd_ppo")] == ["1", "1"]
    cheetah_ppo = result(report, "HalfCheetah-v5", "ppo")
    assert (cheetah_ppo["n_failed"], cheetah_ppo["n_unfinished"]) == ("0", "1")
    assert float(result(report, "HalfCheetah-v5", "sd_ppo")["eval_mean"]) == pytest.approx(1510.0)
    assert result(report, "dog-run", "ppo")["eval_mean"] == ""
    text = (report / "results.md").read_text()
    # columns: env | ppo | sd_ppo; the better one bold; mean (the 3 seeds' range) (n=seeds, flags)
    parts = [
        "| HalfCheetah-v5 | 1133 (range 1000–1300) (n=3, 1 unfinished) | **1500** (range 1400–1600) (n=3) |",
        "| dog-run | **220.0** (range 200.0–240.0) (n=3, 1 failed) | 160.0 (range 150.0–170.0) (n=3, 1 failed) |",
    ]
    parts += ["last 10 train returns", "95% percentile interval", "## Final evaluation return"]
    parts += ["## Runs not counted", "the last row is cut short, dropped", "loss is NaN"]
    parts += ["unfinished (no summary.json)", "metrics.csv has no frames/train_return column"]
    assert not [part for part in parts if part not in text]
    runs = read_csv(report / "runs.csv")
    assert len(runs) == 15 and sum(row["counted"] == "true" for row in runs) == 12


def test_columns_include_unfinished_group_by_and_variants_order(sweep, tmp_path, monkeypatch):
    """--include-unfinished, --group-by; a baseline, then its two-sided, left, right variants."""
    row = result(report_of(sweep, args=("--include-unfinished",)), "HalfCheetah-v5", "ppo")
    assert row["n_seeds"] == "4" and float(row["mean"]) * 4 == pytest.approx(13399)  # 9999 too
    for seed, delta in enumerate([0.1, 0.5]):
        path = tmp_path / "runs" / str(seed)
        write_run(path, "dog-run", "sd_ppo", seed, 10.0 * (seed + 1), delta=delta)
    write_run(tmp_path / "runs" / "9", "dog-run", "ppo", 0, 12.0, delta=None)  # no suffix
    pooled = (report_of(tmp_path / "runs") / "results.md").read_text()
    assert "differ in algo.dropout.delta" in pooled
    out = report_of(tmp_path / "runs", args=("--group-by", "algo.dropout.delta"))
    rows = {row["algo"]: row for row in read_csv(out / "results.csv")}
    assert set(rows) == {"ppo", "sd_ppo[delta=0.1]", "sd_ppo[delta=0.5]"}
    split = rows["sd_ppo[delta=0.5]"]
    assert (split["baseline"], split["better_than_baseline"]) == ("ppo", "true")
    for algo in ("rsd_espo", "lsd_espo", "espo", "sd_espo"):
        monkeypatch.setitem(BASELINE, algo, "espo")
        write_run(tmp_path / "espo" / algo, "dog-run", algo, 0, 1.0)
    cells = build_cells(load_runs([tmp_path / "espo"]), reps=10)
    assert cells.labels == ["espo", "sd_espo", "lsd_espo", "rsd_espo"]


def test_estimators_by_hand_and_against_rliable():
    """By hand; rliable's P(X > Y); a resample's statistic as that of its runs repeated."""
    from rliable import metrics  # its Mann-Whitney form, one task: (runs, 1) arrays

    # IQM, 8 values: drop the lowest 2 and the highest 2, mean of 3, 4, 5, 6
    iqm = stats.aggregate_interval({"t": [7.0, 1.0, 100.0, 3.0, 5.0, 2.0, 6.0, 4.0]}, "iqm")
    scores = {"a": [0.0, 1.0], "b": [4.0], "c": [2.0, 3.0, 11.0]}  # pooled: 0 1 2 3 4 11
    assert (iqm[0], stats.aggregate_interval(scores, "median")[0]) == (4.5, 2.5)
    x, y = [5.0, 1.0, 3.0, 3.0], [3.0, 2.0, 4.0]
    theirs = metrics.probability_of_improvement(np.array([x]).T, np.array([y]).T)
    assert stats.probability_of_improvement({"a": x}, {"a": y})[0] == pytest.approx(theirs)
    with pytest.raises(ValueError, match="unknown statistic 'mode'"):
        stats.aggregate_interval(scores, "mode")
    with pytest.raises(ValueError, match="no task with scores for both"):
        stats.probability_of_improvement({"a": [1.0]}, {"b": [1.0]})
    direct = {"iqm": metrics.aggregate_iqm, "mean": np.mean, "median": np.median}
    # 7 runs: floor(7/4) = 1 trimmed at each end, where floor(8/4) would be 2
    strata = [np.array([0.3, 0.1, 0.9, 0.4]), np.array([0.5, 0.2]), np.array([0.7])]
    counts, _ = stats.resamples(strata, reps=1, seed=0)
    for name, statistic in stats.AGGREGATE_STATISTICS.items():
        for row, value in enumerate(statistic(strata, counts)):
            runs = np.concatenate(
                [np.repeat(s, c[row]) for s, c in zip(strata, counts, strict=True)]
            )
            assert value == pytest.approx(direct[name](runs), abs=1e-12), name


def test_resamples_exact_by_hand_and_drawn_seeded_by_the_data(monkeypatch):
    """Exact up to the limit; above it, drawn seeded by the runs (not their names or order)."""
    counts, probability = stats.resamples_of(5)
    assert len({tuple(row) for row in counts.tolist()}) == len(counts) == 126  # C(9, 5)
    assert (counts.sum(axis=1) == 5).all() and probability.sum() == pytest.approx(1.0, abs=1e-15)
    # one run each: 5! orderings of 5^5 draws
    assert probability[(counts == 1).all(axis=1)].tolist() == [pytest.approx(120 / 3125)]
    # runs 0, 0, 0, 0, 10: a resample's mean is 2k, k ~ Binomial(5, 1/5) the draws of the 10:
    # P(k <= 2) = (1024 + 1280 + 640) / 3125 = 0.942 < 97.5%, P(k <= 3) = 0.993: [0, 6]
    # (with every resample equally likely, 56 + 35 + 20 + 10 of 126 = 0.960 would give 8)
    interval = stats.bootstrap_mean_interval([0.0, 10.0, 0.0, 0.0, 0.0])
    assert [float(v) for v in interval] == [2.0, 0.0, 6.0]
    # P(X > Y), 2 runs each: 0.5 only at X {3,3} with Y {3,3} (1/16 > 2.5%), 1 at every Y {1,1}
    # and X {4,4} (7/16); were X not resampled, its lowest would be X {3,4} with Y {3,3}, 0.75
    assert stats.probability_of_improvement({"a": [3.0, 4.0]}, {"a": [1.0, 3.0]})[1] == 0.5
    with pytest.raises(ValueError, match=r"got \(0,\)"):
        stats.bootstrap_mean_interval([])
    monkeypatch.setattr(stats, "EXACT_LIMIT", 0)
    np.random.seed(7)
    expected_next = np.random.random()
    np.random.seed(7)
    scores = [0.1, 0.5, 0.9, 0.3, 0.7, 0.15]
    first = stats.aggregate_interval({"HalfCheetah-v5": scores}, "iqm", reps=300, seed=3)
    assert np.random.random() == expected_next  # the global generator is left alone
    assert stats.aggregate_interval({"mujoco": scores[::-1]}, "iqm", reps=300, seed=3) == first
    assert stats.aggregate_interval({"mujoco": scores}, "iqm", reps=300, seed=4) != first
    # the exact case above, by 20,000 draws
    drawn = stats.bootstrap_mean_interval([0.0, 10.0, 0.0, 0.0, 0.0], reps=20000)
    assert [float(v) for v in drawn] == [2.0, 0.0, 6.0]


def test_aggregates_and_atari_normalisation_by_hand(report: Path, tmp_path: Path):
    # HalfCheetah min-max over all counted runs: min 1000, max 1600; 3 values: nothing trimmed
    ppo, sd = ([(v - 1000) / 600 for v in FINAL[("HalfCheetah-v5", a)]] for a in ("ppo", "sd_ppo"))
    iqm = aggregates(report, "iqm")
    assert float(iqm["mujoco", "ppo", ""]["estimate"]) == pytest.approx(np.mean(ppo))
    assert float(iqm["mujoco", "sd_ppo", ""]["estimate"]) == pytest.approx(np.mean(sd))
    row = iqm["mujoco", "ppo", ""]
    assert float(row["ci_low"]) <= float(row["estimate"]) <= float(row["ci_high"])
    assert row["normalisation"] == "min-max normalised per task"
    # both tasks together: 6 scores, IQM = mean of the middle 4
    dog = [(v - 150) / 90 for v in FINAL[("dog-run", "ppo")]]
    both = float(iqm["mujoco+dmc", "ppo", ""]["estimate"])
    assert both == pytest.approx(np.mean(sorted(ppo + dog)[1:5]))
    # P(sd_ppo > ppo): 1 on HalfCheetah (all its resamples too), 0 on dog-run, both: 0.5
    poi = {group: row for (group, *_), row in aggregates(report).items()}
    assert float(poi["mujoco"]["estimate"]) == float(poi["mujoco"]["ci_low"]) == 1.0
    assert (float(poi["dmc"]["estimate"]), float(poi["all"]["estimate"])) == (0.0, 0.5)
    assert "IQM" in (report / "aggregates.md").read_text()
    _, random, human = atari_reference_scores()["pong"]
    assert (random, human) == (-20.7, 14.6)
    out = report_of(write_runs(tmp_path / "runs", {("ALE/Pong-v5", "ppo"): [10.0, 20.0]}))
    atari = aggregates(out, "iqm")["atari", "ppo", ""]  # mean score 15: (15 + 20.7) / (14.6 + 20.7)
    assert float(atari["estimate"]) == pytest.approx(35.7 / 35.3)
    assert atari["normalisation"] == "human-normalised"


def test_probability_of_improvement_per_task_and_versus_by_hand(tmp_path: Path):
    """P(X > Y) over all pairs of seeds, ties a half; per task, per family, and --versus X:Y."""
    finals = {
        ("HalfCheetah-v5", "ppo"): [1.0, 3.0],
        ("HalfCheetah-v5", "sd_ppo"): [2.0, 2.0],
        ("HalfCheetah-v5", "sd_ppo_quantile"): [2.0, 4.0],
        ("Pendulum-v1", "ppo"): [5.0],
        ("Pendulum-v1", "sd_ppo"): [4.0, 7.0, 6.0],
    }
    runs = write_runs(tmp_path / "runs", finals)
    out = report_of(runs, args=("--versus", "sd_ppo_quantile:sd_ppo", "--versus", "nope:ppo"))
    rows = aggregates(out).items()
    poi = {k: (float(r["estimate"]), int(r["n_tasks"]), int(r["n_runs"])) for k, r in rows}
    # HalfCheetah: 2 > 1, 2 < 3, twice: 2 of 4; Pendulum: 4 < 5, 7 > 5, 6 > 5: 2 of 3
    assert poi["HalfCheetah-v5", "sd_ppo", "ppo"] == (0.5, 1, 4)
    assert poi["Pendulum-v1", "sd_ppo", "ppo"] == (pytest.approx(2 / 3), 1, 4)
    assert poi["mujoco", "sd_ppo", "ppo"] == (pytest.approx((0.5 + 2 / 3) / 2), 2, 8)
    # --versus: 2 = 2 (a half) twice, 4 > 2 twice: 3 of 4, on the one task both ran
    assert poi["mujoco", "sd_ppo_quantile", "sd_ppo"] == (0.75, 1, 4)
    assert not [key for key in poi if "nope" in key]
    text = (out / "aggregates.md").read_text()
    assert "### Pendulum-v1: probability of improvement" in text
    assert "--versus nope:ppo: no run labelled nope" in text


@pytest.mark.skipif(not SHARED_DATA.exists(), reason="../shared/data is absent")
def test_packaged_data_equals_shared_data():
    for name in ("atari_reference_scores.csv", "paper_mujoco_dmc.csv", "paper_atari.csv"):
        assert read_packaged_text(name) == (SHARED_DATA / name).read_text(), name


def test_page_table_by_hand(tmp_path: Path):
    """Rows in declared order per task, each column's text, P(X > Y) against its baseline."""
    finals = {("dog-run", "ppo"): [10.0, 20.0, 30.0], ("dog-run", "sd_ppo"): [15.0, 25.0, 35.0]}
    finals |= {("dog-run", "sd_ppo_quantile"): [1000.0 * (k + 1) for k in range(5)]}
    declared = {"name": "t", "rows": {"SD": "sd_ppo", "PPO": "ppo", "Q": "sd_ppo_quantile"}}
    columns = ["algorithm", "n", "final return", "seeds' final returns", ["P(> PPO)", {"*": "ppo"}]]
    columns += [["P(> SD)", {"sd_ppo_quantile": {"dog-run": "sd_ppo"}}], "kept fraction"]
    declared["columns"] = columns + [["variance", "surrogate variance"], "mean |r − 1|"]
    (tmp_path / "tables.json").write_text(json.dumps([declared | {"digits": 1}]))
    args = ("--page-tables", str(tmp_path / "tables.json"), "--reps", "50")
    out = report_of(write_runs(tmp_path / "runs", finals), args=args)
    _, _, *rows = [line.split(" | ") for line in (out / "tables" / "t.md").read_text().splitlines()]
    # 3 runs: the mean and the runs' range; 5: the mean and its interval (the extremes of the
    # resample means, 1,000 and 5,000, have probability 5^-5 each, below 2.5%)
    assert rows[0][:3] == ["| SD", "3", "25.0 (range 15.0–35.0)"]
    assert rows[1][:3] == ["| PPO", "3", "20.0 (range 10.0–30.0)"]
    assert rows[2][:2] == ["| Q", "5"] and rows[2][2].startswith("3,000.0 [")
    assert rows[2][3] == "1,000.0; 2,000.0; 3,000.0; 4,000.0; 5,000.0"  # at the digits
    # P(sd_ppo > ppo): 15 beats 10; 25 beats 10, 20; 35 beats all three: 6 of 9 pairs
    assert rows[0][4].startswith("0.67 [") and rows[1][4] == "—" and rows[2][4].startswith("1.00")
    assert (rows[0][5], rows[1][5], rows[2][5][:4]) == ("—", "—", "1.00")
    # every run's kept fraction is 0.9 (1 for ppo) and surrogate variance 0.1 * (i + 1), i < 12
    assert (rows[0][6], rows[1][6], rows[0][7]) == ("0.9000", "1", "0.650")
    assert rows[0][8] == "— |"  # never logged


def test_diagnostics_by_hand_and_figures_written(report: Path):
    rows = read_csv(report / "diagnostics.csv")
    row = next(r for r in rows if r["env"] == "HalfCheetah-v5" and r["algo"] == "sd_ppo")
    assert (row["n_seeds"], row["early_stop_step_mean"]) == ("3", "")  # never logged
    # every run logs surrogate_variance 0.1 * (i + 1) for its 12 rows: mean 0.65, equal over seeds
    names = ("surrogate_variance", "log_ratio_max", "log_ratio_min", "kept_fraction")
    means = [float(row[f"{name}_mean"]) for name in names]
    assert means == pytest.approx([0.65, np.log(1.2), np.log(0.8), 0.9])
    text = (report / "diagnostics.md").read_text()
    assert "## HalfCheetah-v5" in text and "| sd_ppo | 3 | 0.65 [0.65, 0.65] |" in text
    kinds = ("returns", "diagnostics")
    names = {f"{e}_{kind}.png" for e in ("HalfCheetah-v5", "dog-run") for kind in kinds}
    assert {p.name for p in (report / "figures").iterdir()} == names
    for name in names:
        data = (report / "figures" / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 1000, name


def test_dropout_over_training_and_after_step_diagnostics_by_hand(tmp_path: Path):
    """Per part of a run's frames its kept fractions, ratio extremes and means, pooled over seeds;
    the after-step diagnostics' means over iterations, non-finite values skipped."""
    metrics = "iteration,frames,train_return,kept_fraction,ratio_max,ratio_min,ratio_max_after,"
    metrics += "ratio_min_after,ratio_deviation_after,surrogate_variance,ratio_deviation\n"
    metrics += "0,2048,1.0,1.0,1.1,0.9,1.2,0.8,0.1,0.5,0.05\n1,4096,2.0,0.5,1.5,0.7,1.6,0.65,0.3,0.6,0.25\n"
    metrics += "2,7500,3.0,1.0,1.2,0.8,1.3,0.75,,0.7,0.15\n3,8192,4.0,0.9,1.3,0.6,inf,,,0.8,0.2\n"
    write_run(tmp_path / "runs" / "a", "dog-run", "sd_ppo", 3, 1.0, metrics=metrics)
    write_run(tmp_path / "runs" / "b", "dog-run", "ppo", 0, 1.0)  # logs no after-step column
    out = report_of(tmp_path / "runs")
    rows = [r for r in read_csv(out / "dropout_over_training.csv") if r["algo"] == "sd_ppo"]
    parts = [(r["part"], r["frames_from"], r["frames_to"]) for r in rows[:3]]
    assert parts == [("1", "0", "819"), ("2", "819", "1638"), ("3", "1638", "2458")]
    part = {int(r["part"]): r for r in rows}
    # 10 parts of 8,192 frames: the iterations ending at 2,048, 4,096, 7,500, 8,192 fall in
    # parts 3, 5, 10 and 10 (the part p holds frames in ((p - 1) * 819.2, p * 819.2])
    assert [int(part[p]["iterations"]) for p in range(1, 11)] == [0, 0, 1, 0, 1, 0, 0, 0, 0, 2]
    assert part[5]["kept_fraction_mean"] == "0.5"
    extremes = ("ratio_min_min", "ratio_max_max", "ratio_max_after_max", "kept_fraction_min")
    assert [part[10][name] for name in extremes] == ["0.6", "1.3", "1.3", "0.9"]
    assert (part[5]["iterations_dropping"], part[3]["iterations_dropping"]) == ("1", "0")
    # not logged (inf, empty) in that part's iterations, or no iteration
    assert [part[10]["ratio_deviation_after_mean"], part[8]["kept_fraction_mean"]] == ["", ""]
    assert [part[1]["kept_fraction_mean"], part[1]["train_return_mean"]] == ["", ""]
    means = ("train_return", "surrogate_variance", "ratio_deviation", "ratio_deviation_after")
    assert [float(part[5][f"{n}_mean"]) for n in means] == pytest.approx([2.0, 0.6, 0.25, 0.3])
    assert [float(part[10][f"{n}_mean"]) for n in means[:3]] == pytest.approx([3.5, 0.75, 0.175])
    text = (out / "dropout_over_training.md").read_text()
    assert "kept ratio ranges (least ratio_min, largest ratio_max) are over the samples" in text
    row = "| sd_ppo | 1 | 3,277-4,096 | 2 | 0.6 | 0.25 | 0.3 | 0.5000 | 0.5000 | 1 of 1 |"
    assert f"{row} [0.7, 1.5] | [0.65, 1.6] |" in text and all(r["seed"] == "3" for r in rows)
    diagnostics = {r["algo"]: r for r in read_csv(out / "diagnostics.csv")}
    names = ("ratio_deviation", "log_ratio_max", "log_ratio_min")
    after = [float(diagnostics["sd_ppo"][f"{n}_after_mean"]) for n in names]
    logs = [np.log([1.2, 1.6, 1.3]).mean(), np.log([0.8, 0.65, 0.75]).mean()]  # inf left out
    assert after == pytest.approx([0.2, *logs])
    assert diagnostics["ppo"]["ratio_deviation_after_mean"] == ""
    assert "ratio_deviation_after" in (out / "diagnostics.md").read_text()
    # write_run's 12 rows end at 2,048 * (i + 1) frames, 24,576 in all: part 5 holds the frames in
    # (9,830.4, 12,288], rows i = 4 and 5, returns final - 1 and final + 1 and surrogate
    # variances 0.5 and 0.6 (means final and 0.55)
    sd_finals, ppo_finals = [0.0, 100.0, 200.0, 300.0, 400.0], [0.0, 30.0, 60.0]
    for algo, finals in (("sd_ppo", sd_finals), ("ppo", ppo_finals)):
        for seed, final in enumerate(finals):
            write_run(tmp_path / "seeds" / f"{algo}{seed}", "dog-run", algo, seed, final)
    out = report_of(tmp_path / "seeds")
    part5 = [r for r in read_csv(out / "dropout_over_training.csv") if r["part"] == "5"]
    assert [float(r["train_return_mean"]) for r in part5 if r["algo"] == "sd_ppo"] == sd_finals
    assert [float(r["surrogate_variance_mean"]) for r in part5] == pytest.approx([0.55] * 8)
    # the 5 ** 5 equally likely draws of 5 seeds: the 2.5% end is the smallest mean whose
    # cumulative share reaches 0.025 (the 79th of 3,125), the 97.5% end the 3,047th
    draws = sorted(float(np.mean(d)) for d in itertools.product(sd_finals, repeat=5))
    text = (out / "dropout_over_training.md").read_text()
    row = f"| sd_ppo | 5 | 9,830-12,288 | 200 [{draws[78]:,.0f}, {draws[3046]:,.0f}] | 0.55 [0.55, 0.55] |"
    assert row in text
    assert "| ppo | 3 | 9,830-12,288 | 30 (range 0–60) | 0.55 (range 0.55–0.55) |" in text


def test_curves_and_the_variance_ratio_panel_by_hand(tmp_path: Path):
    """Curves on a grid, their bands, the ratio panel: surrogate variance / the baseline's."""
    grid = np.array([0.0, 5.0, 10.0, 15.0])
    first = stats.interpolate_on_grid([0, 10], [0.0, 10.0], grid)
    second = stats.interpolate_on_grid([0, 10, 10], [2.0, 0.0, 12.0], grid)  # repeated frame
    curves = np.array([first, second])
    assert curves[1].tolist()[:3] == [2.0, 7.0, 12.0] and np.isnan(curves[0, 3])
    mean, low, high = stats.bootstrap_mean_interval(curves, reps=4000)
    assert mean[:3].tolist() == [1.0, 6.0, 11.0] and np.isnan(mean[3])
    assert (low[0], high[0]) == (0.0, 2.0)  # point 0: runs 0 and 2, resample means 0, 1, 2
    x, y = np.array([[2.0, 4.0], [2.0, 8.0]]), np.array([[1.0, 2.0], [1.0, 4.0]])
    ratio, low, high = stats.bootstrap_ratio_interval(x, y)
    # column 1, x and y resampled separately: means 4, 6, 8 and 2, 3, 4 (probabilities 1/4, 1/2,
    # 1/4); the extreme ratios 4 / 4 and 8 / 2 each have probability 1/16 > 2.5%
    assert (ratio.tolist(), low.tolist(), high.tolist()) == ([2.0, 2.0], [2.0, 1.0], [2.0, 4.0])
    with pytest.raises(ValueError, match="alike"):
        stats.bootstrap_ratio_interval(x, y[:, :1])
    for algo in ("ppo", "sd_ppo"):
        for seed in range(2):  # the baseline's variance 0.4, the variant's 0.1 and 0.3 (mean 0.2)
            variance = 0.4 if algo == "ppo" else 0.1 + 0.2 * seed
            write_run(tmp_path / f"{algo}{seed}", "dog-run", algo, seed, 1.0, variance=variance)
    cells = build_cells(load_runs([tmp_path]), reps=200)
    lines = plots._variance_ratio_lines(cells, "dog-run", cells.labels)
    [(label, grid, (ratio, low, high))] = lines
    assert label == "sd_ppo" and len(grid) == 12 and np.allclose(ratio, 0.5)
    # the variant's two seeds resampled: means 0.1, 0.2, 0.3 -> ratios 0.25, 0.5, 0.75
    assert np.allclose(low, 0.25) and np.allclose(high, 0.75)
    diagnostics = tables.diagnostics_table(cells).to_dict("records")
    row = next(r for r in diagnostics if r["algo"] == "sd_ppo")
    summary = [row[f"surrogate_variance_{s}"] for s in ("mean", "std", "ci_low", "ci_high")]
    assert summary == pytest.approx([0.2, statistics.stdev([0.1, 0.3]), 0.1, 0.3])


#: A command line with one bad input ({t}: the test's directory) and what its error line says.
BAD_INPUTS = {
    "missing": ("{t}/none", "{t}/none: no such file or directory"),
    "empty": ("{t}/empty", "{t}/empty: no run in it"),
    "script": ("{t}/none", "{t}/none: no such file or directory"),
    "script versus one": ("{t}/runs --versus sd_ppo --out {t}/none", "X:Y, got 'sd_ppo'"),
    "script versus three": ("{t}/runs --versus a:b:c --out {t}/none", "X:Y, got 'a:b:c'"),
    "page column": ("{t}/runs --page-tables {t}/column.json", "unknown column 'wall time'"),
    "page row": ("{t}/runs --page-tables {t}/row.json --out {t}/none", "sd_ppo_variance, ppo[x]"),
    "record name clash": ("archive {t}/runs {t}/b --to {t}/r", "the record name a.run.json.gz"),
    "rebuild unreadable": ("rebuild {t}/runs_report {t}/empty", "{t}/empty/arguments.json: cannot"),
    "rebuild input gone": ("rebuild {t}/gone_report", "its input {t}/gone does not exist"),
}


@pytest.mark.parametrize("kind", list(BAD_INPUTS))
def test_bad_input_exits_2_with_one_line_and_writes_nothing(
    tmp_path: Path, capsys, monkeypatch, kind
):
    for name in ("runs", "b", "gone"):
        write_run(tmp_path / name / "a", "dog-run", "ppo", 0, 1.0)
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    declared = {"name": "t", "rows": {"X": "ppo"}, "columns": ["n", "wall time"]}
    (tmp_path / "column.json").write_text(json.dumps([declared]))
    declared |= {"columns": [["P", {"*": "ppo[x]"}]], "rows": {"X": "sd_ppo_variance"}}
    (tmp_path / "row.json").write_text(json.dumps([declared]))
    reports = [report_of(tmp_path / "runs"), report_of(tmp_path / "gone")]
    for report in reports:
        (report / "results.csv").unlink()  # a rebuild that stops writes none of them again
    shutil.rmtree(tmp_path / "gone")
    argv, says = (text.format(t=tmp_path) for text in BAD_INPUTS[kind])
    capsys.readouterr()
    if kind.startswith("script"):
        monkeypatch.setattr(sys, "argv", ["report.py", *argv.split()])
        with pytest.raises(SystemExit) as exit_info:
            runpy.run_path(str(REPO / "recipes" / "report.py"), run_name="__main__")
        assert exit_info.value.code == 2
    else:
        assert main(argv.split()) == 2
    [err] = [line for line in capsys.readouterr().err.splitlines() if line[:1] not in "u "]
    assert err.startswith("report") and ": error: " in err  # after argparse's usage
    assert says in err and not (tmp_path / "none").exists()
    assert not [report for report in reports if (report / "results.csv").exists()]


def report_files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}


def test_a_report_from_records_equals_the_one_from_runs_and_rebuilds_moved(tmp_path: Path):
    """Archive runs, delete them, report from the records: the same; a copied tree rebuilds."""
    runs, tree = tmp_path / "sweep", tmp_path / "docs"
    for seed, final in enumerate([10.0, 20.0, 30.0]):
        path = runs / f"algo=ppo,seed={seed}"
        write_run(path, "dog-run", "ppo", seed, final, eval_return=final, delta=None)
        for delta, shift in ((0.1, 1.0), (0.3, 7.0)):
            path = runs / f"algo=sd_ppo,delta={delta},seed={seed}"
            write_run(path, "dog-run", "sd_ppo", seed, final + shift, delta=delta)
    write_run(runs / "algo=sd_ppo,seed=9", "dog-run", "sd_ppo", 9, 1.0, status="failed")
    summary = runs / "algo=ppo,seed=0" / "summary.json"
    summary.write_text(json.dumps(json.loads(summary.read_text()) | {"wall_time": 12.5}))
    args = ["--reps", "40", "--seed", "3", "--group-by", "algo.dropout.delta"]
    args += ["--versus", "sd_ppo[delta=0.3]:sd_ppo[delta=0.1]"]
    assert main([str(runs), "--out", str(tmp_path / "from_runs"), *args]) == 0
    records = tree / "results" / "runs"
    assert main(["archive", str(runs), "--to", str(records)]) == 0
    names = [p.name for p in records.iterdir()]
    assert len(names) == 10 and "algo=ppo,seed=0.run.json.gz" in names
    assert all(p.stat().st_size < 5000 for p in records.iterdir())  # compressed, compact
    shutil.rmtree(runs)
    out = tree / "results" / "report"
    assert main([str(records), "--out", str(out), *args]) == 0
    from_runs, written = report_files(tmp_path / "from_runs"), report_files(out)
    assert sorted(from_runs) == sorted(written) and b"sd_ppo[delta=0.3]" in written["results.md"]
    for name in set(from_runs) - {"runs.csv", "arguments.json"}:  # arguments: the inputs differ
        assert written[name] == from_runs[name], name
    # runs.csv: the same but for the machine and the commit, which only records know
    rows = [read_csv(path / "runs.csv") for path in (tmp_path / "from_runs", out)]
    without = [[row | {"machine": "", "commit": ""} for row in of] for of in rows]
    assert without[0] == without[1] and {row["machine"] for row in rows[0]} == {""}
    assert {row["machine"] for row in rows[1]} == {cpu_model()} != {""}
    assert next(r for r in rows[1] if r["path"].endswith("ppo,seed=0"))["wall_time"] == "12.5"
    expected = {"inputs": ["../runs"], "include_unfinished": False, "group_by": [args[5]]}
    expected |= {"versus": [args[-1]], "reps": 40, "seed": 3, "figures": True}
    assert list(json.loads(written["arguments.json"]).items()) == list(expected.items())
    moved = tmp_path / "elsewhere" / "results" / "report"  # the tree copied, the report bare
    shutil.copytree(tree, moved.parents[1], ignore=shutil.ignore_patterns("report"))
    moved.mkdir()
    (moved / "arguments.json").write_bytes(written["arguments.json"])
    assert main(["rebuild", str(moved)]) == 0 and report_files(moved) == written


def test_archive_skips_unfinished_and_lists_a_corrupt_record(tmp_path: Path, capsys):
    write_run(tmp_path / "a" / "run", "dog-run", "ppo", 0, 1.0)
    write_run(tmp_path / "a" / "busy", "dog-run", "ppo", 1, 1.0, status=None)
    assert main(["archive", str(tmp_path / "a"), "--to", str(tmp_path / "records")]) == 0
    assert "busy: unfinished (no summary.json), not archived" in capsys.readouterr().err
    assert [p.name for p in (tmp_path / "records").iterdir()] == ["run.run.json.gz"]
    (tmp_path / "records" / "bad.run.json.gz").write_bytes(b"not gzip")
    run = load_run(tmp_path / "records" / "bad.run.json.gz")
    assert run.status == "invalid" and "not a run record" in run.problems[0]
    out = report_of(tmp_path / "records")  # a corrupt record is listed, not fatal
    assert "not a run record" in (out / "results.md").read_text()
    assert result(out, "dog-run", "ppo")["n_seeds"] == "1"


DOCS_RESULTS = REPO / "docs" / "results"
#: Every committed report written from run records: a report*/ directory. The reports of the
#: 300k-frame sweeps, which predate run records, lie elsewhere.
COMMITTED_REPORTS = sorted(
    str(path.parent.relative_to(DOCS_RESULTS))
    for path in DOCS_RESULTS.glob("**/report*/results.csv")
)


@pytest.mark.parametrize("report_dir", COMMITTED_REPORTS)
def test_a_committed_report_rebuilds_from_its_records(report_dir: str, tmp_path: Path):
    """Its inputs: run records under docs/results/; every file but the figures from them again,
    numbers to 12 significant digits (a float's last digit can differ between CPUs)."""
    some = {"main1m/report", "main10m/report", "main1m/controls/report_espo_mb"}
    assert some <= set(COMMITTED_REPORTS)
    committed = DOCS_RESULTS / report_dir
    arguments = Arguments.read(committed)
    for path in arguments.dirs:
        runs = find_run_dirs(path)
        assert path.is_relative_to(DOCS_RESULTS) and runs, (report_dir, path)
        assert all(run.name.endswith(RECORD_SUFFIX) for run in runs), (report_dir, path)
    write_report(**vars(arguments) | {"out": tmp_path, "figures": False})
    rebuilt, files = report_files(tmp_path), report_files(committed)
    assert set(rebuilt) == {name for name in files if not name.startswith("figures/")}
    for name in sorted(set(rebuilt) - {"arguments.json"}):  # arguments: its inputs are relative
        if not name.endswith(".csv"):
            assert rebuilt[name] == files[name], name
            continue
        rows = [list(csv.reader(io.StringIO(of[name].decode()))) for of in (rebuilt, files)]
        assert [len(r) for r in rows[0]] == [len(r) for r in rows[1]], name
        for new, old in zip(sum(rows[0], []), sum(rows[1], []), strict=True):
            assert new == old or math.isclose(float(new), float(old), rel_tol=1e-12), (name, new)
