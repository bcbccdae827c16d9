"""A run directory Hydra cannot write to is the recipe's one ``error:`` line, not a traceback."""

from __future__ import annotations

import subprocess

import pytest
from omegaconf import OmegaConf
from recipe_helpers import run_recipe, stderr_lines

from torchrl_sd.training.run_dir_check import RunDirCheckCallback


def test_a_name_too_long_for_the_file_system_is_one_error_line(tmp_path):
    """Through Hydra: the check runs before Hydra creates the directory."""
    result = run_recipe(tmp_path, "env=hopper", f"hydra.run.dir=runs/{'x' * 300}")
    assert result.returncode == 2, result.stderr[-2000:]
    (line,) = stderr_lines(result)
    assert line.startswith("error: [Errno 36] File name too long"), line


def test_a_read_only_directory_is_one_error_line(tmp_path, capsys):
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", str(tmp_path)], capture_output=True
    )
    if mounted.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()[:200]}")
    config = OmegaConf.create({"hydra": {"run": {"dir": str(tmp_path / "runs" / "seed_0")}}})
    try:
        with pytest.raises(SystemExit) as exited:
            RunDirCheckCallback().on_run_start(config=config)
    finally:
        subprocess.run(["umount", "-l", str(tmp_path)], check=False)
    assert exited.value.code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("error: [Errno 30] Read-only file system"), line
