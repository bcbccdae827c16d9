"""Running ``recipes/train.py`` as a subprocess and reading what it leaves behind."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml
from recipe_train import compose_config, presets

from torchrl_sd.training.run_files import METRIC_COLUMNS

TRAIN = Path(__file__).resolve().parents[1] / "recipes" / "train.py"


def tiny(total_frames: int = 2048) -> tuple[str, ...]:
    """Overrides for a tiny run: one batch by default, no evaluation, no progress bar, a
    checkpoint every iteration."""
    return (
        f"total_frames={total_frames}",
        "progress=false",
        "eval.interval_frames=0",
        "checkpoint.interval_iterations=1",
    )


#: The longest a single recipe command may take before the test gives up on it.
TIMEOUT_S = 300

#: Every ``conf/algo`` preset, from the files: a new preset cannot escape the tests.
ALGOS = tuple(presets("algo"))
_FAMILY = {algo: compose_config(f"algo={algo}").algo.family for algo in ALGOS}
ESPO_ALGOS = frozenset(algo for algo in ALGOS if _FAMILY[algo] == "espo")
TRPO_ALGOS = frozenset(algo for algo in ALGOS if _FAMILY[algo] == "trpo")

#: Columns every algorithm fills with a finite number.
ALWAYS_FINITE = (
    "iteration",
    "frames",
    "wall_time",
    "train_episodes",
    "learning_rate",
    "loss_objective",
    "loss_critic",
    "kept_fraction",
    "ratio_max",
    "ratio_min",
    "ratio_mean_bias",
    "ratio_deviation",
    "optimizer_steps",
)
TRPO_COLUMNS = ("kl", "line_search_steps", "step_accepted")
#: Filled only with diagnostics.after_step=true.
AFTER_STEP_COLUMNS = ("ratio_max_after", "ratio_min_after", "ratio_deviation_after")


def recipe_env() -> dict[str, str]:
    """The environment of a recipe subprocess: one OpenMP thread, wandb offline."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline"}
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def command(*overrides: str) -> list[str]:
    """The recipe's command line; ``compile=false`` unless given, since compiling the loss costs
    seconds that these short runs never win back (tests/test_recipes.py covers compile=true)."""
    if not any(o.startswith("compile=") for o in overrides):
        overrides = (*overrides, "compile=false")  # after flags such as -m, as Hydra wants
    return [sys.executable, str(TRAIN), *overrides]


def run_recipe(cwd: Path, *overrides: str) -> subprocess.CompletedProcess[str]:
    """``python recipes/train.py OVERRIDES`` in ``cwd`` (where runs/ and multirun/ land)."""
    return subprocess.run(
        command(*overrides),
        cwd=cwd,
        env=recipe_env(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


def start_recipe(cwd: Path, *overrides: str) -> subprocess.Popen[str]:
    """Like :func:`run_recipe`, without waiting (finish with :func:`finish`)."""
    return subprocess.Popen(
        command(*overrides),
        cwd=cwd,
        env=recipe_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(process: subprocess.Popen[str]) -> subprocess.CompletedProcess[str]:
    try:
        stdout, stderr = process.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        stdout, stderr = process.communicate()
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def describe(result: subprocess.CompletedProcess[str], tail: int = 4000) -> str:
    """The command, its exit code and the end of its output, for an assertion message."""
    args = " ".join(str(arg) for arg in result.args[2:])
    return (
        f"\n$ train.py {args}\nexit code {result.returncode}\n"
        f"--- stdout (tail) ---\n{result.stdout[-tail:]}\n"
        f"--- stderr (tail) ---\n{result.stderr[-tail:]}"
    )


def stderr_lines(result: subprocess.CompletedProcess[str]) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.strip()]


def run_dirs(root: Path) -> list[Path]:
    """The Hydra job directories under ``root`` (those with a ``.hydra`` folder), sorted."""
    if not root.exists():
        return []
    return sorted(path.parent for path in root.rglob(".hydra") if path.is_dir())


def files_under(root: Path) -> list[Path]:
    return sorted(path for path in root.rglob("*") if path.is_file()) if root.exists() else []


def read_csv(run_dir: Path) -> tuple[list[str], list[dict[str, str]]]:
    """Header and rows of ``metrics.csv``, values as written."""
    with open(run_dir / "metrics.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        rows = list(reader)
        return list(reader.fieldnames or ()), rows


def read_summary(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "summary.json").read_text())


def read_config(run_dir: Path) -> dict[str, Any]:
    return yaml.safe_load((run_dir / "config.yaml").read_text())


def number(row: dict[str, str], column: str) -> float:
    """The finite value of ``column`` (an assertion error names the column otherwise)."""
    text = row[column]
    assert text not in ("", None), f"{column} is empty in {row}"
    value = float(text)
    assert math.isfinite(value), f"{column} is not finite: {text}"
    return value


def check_completed_run(
    run_dir: Path,
    *,
    algo: str,
    env_name: str,
    seed: int = 0,
    frames: int = 2048,
    frames_per_batch: int = 2048,
) -> list[dict[str, str]]:
    """Assert a finished run's files follow ``torchrl_sd.training.run_files``; return the metric rows."""
    assert (run_dir / "checkpoints" / "last.pt").is_file(), "no checkpoints/last.pt"

    config = read_config(run_dir)
    assert config["algo"]["name"] == algo
    assert config["env"]["name"] == env_name
    assert config["seed"] == seed
    assert config["algo"]["frames_per_batch"] == frames_per_batch

    header, rows = read_csv(run_dir)
    assert tuple(header) == METRIC_COLUMNS
    iterations = frames // frames_per_batch
    assert len(rows) == iterations, rows
    for index, row in enumerate(rows, start=1):
        for column in ALWAYS_FINITE:
            number(row, column)
        assert number(row, "iteration") == index
        assert number(row, "frames") == index * frames_per_batch
        assert number(row, "optimizer_steps") > 0
        assert number(row, "train_episodes") >= 0
        assert number(row, "learning_rate") > 0
        assert 0 <= number(row, "kept_fraction") <= 1
        assert number(row, "ratio_min") <= number(row, "ratio_max")
        if algo in ESPO_ALGOS:
            assert 1 <= number(row, "early_stop_step") <= number(row, "optimizer_steps")
        else:
            assert row["early_stop_step"] == "", "early_stop_step outside ESPO"
        if algo in TRPO_ALGOS:
            assert number(row, "kl") >= 0
            assert number(row, "line_search_steps") >= 0
            assert number(row, "step_accepted") in (0.0, 1.0)
        else:
            for column in TRPO_COLUMNS:
                assert row[column] == "", f"{column} outside TRPO"
    for row in rows:
        for column in AFTER_STEP_COLUMNS:
            assert row[column] == "", f"{column} without diagnostics.after_step"
    assert number(rows[-1], "frames") == frames

    summary = read_summary(run_dir)
    assert summary["status"] == "completed", summary
    assert summary["algo"] == algo
    assert summary["env"] == env_name
    assert summary["seed"] == seed
    assert summary["frames"] == frames
    assert summary["iterations"] == iterations
    assert 50 < summary["peak_rss_mib"] < 4096, summary  # MiB: torch alone is above 50
    return rows
