"""What ``recipes/train.py`` shows on the terminal: its own lines, not TorchRL's information or
MuJoCo's compiler warnings (those go to the run directory's ``train.log``), a closing line with
``summary.json``'s numbers, and every real warning."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from recipe_helpers import TIMEOUT_S, TRAIN, describe, read_summary, recipe_env, run_recipe

#: One batch of HalfCheetah, whose XML has MuJoCo's deprecated ``settotalmass``, with one short
#: evaluation (a second environment built) at its end.
OVERRIDES = (
    "env=halfcheetah",
    "total_frames=2048",
    "eval.interval_frames=2048",
    "eval.episodes=1",
    "eval.max_steps=10",
    "checkpoint.interval_iterations=1",
    "hydra.run.dir=run",
)

SETTOTALMASS = "compiler attribute 'settotalmass' is deprecated"
STORAGE_INFO = "Initialized LazyTensorStorage"


def test_terminal_has_the_closing_line_and_train_log_the_third_party_output(
    tmp_path: Path,
) -> None:
    result = run_recipe(tmp_path, *OVERRIDES)
    assert result.returncode == 0, describe(result)
    terminal = result.stdout + result.stderr
    assert SETTOTALMASS not in terminal, describe(result)
    assert STORAGE_INFO not in terminal and "[torchrl][INFO]" not in terminal, describe(result)
    run_dir = tmp_path / "run"
    log = (run_dir / "train.log").read_text()
    # the training environment and the evaluation one each compile the model once
    assert log.count(SETTOTALMASS) == 2, log
    assert log.count(STORAGE_INFO) == 1, log
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()

    summary = read_summary(run_dir)
    seconds = round(summary["wall_time"])
    wall = f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"
    expected = (
        f"done: final return {summary['final_return']:.1f}, "
        f"last evaluation return {summary['final_eval_return']:.1f}, "
        f"wall time {wall}, run directory {run_dir}"
    )
    assert result.stdout.splitlines()[-1] == expected, describe(result)


#: ``recipes/train.py`` with a Python warning and a TorchRL warning given as the training
#: environment is built, where MuJoCo's warnings are being sent to the log.
WARNING_SCRIPT = """
import logging, runpy, sys, warnings
import torchrl_sd.training.envs as envs

make_env = envs.make_env

def make_env_warning(*args, **kwargs):
    warnings.warn("a real warning from the run", UserWarning)
    logging.getLogger("torchrl").warning("a real TorchRL warning")
    return make_env(*args, **kwargs)

envs.make_env = make_env_warning
sys.argv = [sys.argv[1], *sys.argv[2:]]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_real_warnings_still_reach_the_terminal(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-c", WARNING_SCRIPT, str(TRAIN), *OVERRIDES, "compile=false"],
        cwd=tmp_path,
        env=recipe_env(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert result.returncode == 0, describe(result)
    assert "UserWarning: a real warning from the run" in result.stderr, describe(result)
    terminal = result.stdout + result.stderr
    assert "a real TorchRL warning" in terminal, describe(result)
    assert SETTOTALMASS not in terminal, describe(result)
    assert "a real TorchRL warning" in (tmp_path / "run" / "train.log").read_text()
