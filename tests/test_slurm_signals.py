"""A submitit SLURM job ignores SIGTERM, and the processes it starts inherit that
(torchrl_sd.training.slurm.ignore_sigterm_in_slurm_job); tests/test_slurm.py runs it on SLURM."""

from __future__ import annotations

import subprocess
import sys

import pytest

#: In a fresh interpreter: apply the function, then start a shell that SIGTERMs itself.
CHILD = """
import subprocess, sys
from torchrl_sd.training.slurm import ignore_sigterm_in_slurm_job
applied = ignore_sigterm_in_slurm_job()
shell = subprocess.run(["sh", "-c", "kill -TERM $$; echo outlived"], capture_output=True, text=True)
print(applied, shell.returncode, shell.stdout.strip())
"""


def run_child(executor: str | None) -> list[str]:
    env = {"PATH": "/usr/bin:/bin"}
    if executor is not None:
        env["SUBMITIT_EXECUTOR"] = executor
    done = subprocess.run(
        [sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


def test_in_a_slurm_job_a_child_outlives_sigterm() -> None:
    assert run_child("slurm") == ["True", "0", "outlived"]


@pytest.mark.parametrize("executor", [None, "local"])
def test_elsewhere_sigterm_still_kills_a_child(executor: str | None) -> None:
    assert run_child(executor) == ["False", "-15"]
