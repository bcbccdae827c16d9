"""From submitit's requeue signal on, a SLURM job ignores SIGTERM, and so does the scontrol it
then starts (torchrl_sd.training.slurm.ignore_sigterm_once_requeued); tests/test_slurm.py runs it
on SLURM."""

from __future__ import annotations

import subprocess
import sys

import pytest

#: In a fresh interpreter, as in a submitit job: a SIGUSR2 handler that starts a shell which
#: SIGTERMs itself (the scontrol of a requeue). Then the function, one shell before the signal,
#: the signal; prints whether the function applied and each shell's exit code and output.
CHILD = """
import os, signal, subprocess
from torchrl_sd.training.slurm import ignore_sigterm_once_requeued

def self_terminating_shell():
    shell = ["sh", "-c", "kill -TERM $$; echo outlived"]
    done = subprocess.run(shell, capture_output=True, text=True)
    return f"{done.returncode}:{done.stdout.strip()}"

in_handler = []
signal.signal(signal.SIGUSR2, lambda signum, frame: in_handler.append(self_terminating_shell()))
applied = ignore_sigterm_once_requeued()
before = self_terminating_shell()
os.kill(os.getpid(), signal.SIGUSR2)
print(applied, before, *in_handler)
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


def test_in_a_slurm_job_the_requeue_outlives_sigterm_and_nothing_before_it_does() -> None:
    assert run_child("slurm") == ["True", "-15:", "0:outlived"]


@pytest.mark.parametrize("executor", [None, "local"])
def test_elsewhere_the_handler_is_left_alone(executor: str | None) -> None:
    assert run_child(executor) == ["False", "-15:", "-15:"]
