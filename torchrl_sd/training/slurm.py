"""SLURM sweeps without job accounting: the submitit launcher asks ``squeue`` instead of ``sacct``.

submitit learns a job's state from ``sacct``. On a cluster without accounting storage (no
slurmdbd, ``AccountingStorageType=accounting_storage/none``) every ``sacct`` call fails, and the
launcher prints ``Slurm accounting storage is disabled`` and ``Bypassing sacct error ...`` on
every poll of a sweep; a job killed without a result (``scancel``, out of memory) then keeps the
sweep waiting forever, its state unknown. :class:`SlurmAccountingCallback`, a Hydra callback
that ``conf/config.yaml`` enables, checks ``sacct`` once when a ``hydra/launcher=slurm`` sweep
starts; when it does not answer, it says so in one line and gives submitit a watcher that reads
``squeue`` (:class:`SqueueInfoWatcher`). With accounting, nothing changes.

A job that submitit requeues (time limit, preemption) runs ``scontrol requeue`` from its
``SIGUSR2`` handler, and the requeue makes SLURM send ``SIGTERM`` to every process of the job,
that ``scontrol`` too. submitit's own ``SIGTERM`` handler (it only logs) is a Python function,
which a child process does not inherit, so an ``scontrol`` still running when the signal lands
dies of it, and submitit reports the job as failed although SLURM requeued it.
:class:`SlurmRequeueCallback`, also enabled in ``conf/config.yaml``, makes the job ignore
``SIGTERM`` from the requeue signal on (:func:`ignore_sigterm_once_requeued`), which a child
does inherit.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
from types import FrameType
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

log = logging.getLogger(__name__)

#: The state given to a job that ``squeue`` no longer lists: it ended at least ``MinJobAge``
#: seconds ago (300 by default), so it is done, whether or not it left a result.
UNLISTED = "UNLISTED"


def sacct_problem() -> str | None:
    """Why ``sacct`` cannot report job states here (its error), or ``None`` when it can."""
    try:
        result = subprocess.run(
            ["sacct", "--noheader", "-X", "-o", "JobID", "-j", "1"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired) as error:
        return f"{type(error).__name__}: {error}"
    if result.returncode == 0:
        return None
    return result.stderr.strip() or f"sacct exited with status {result.returncode}"


def make_squeue_watcher(delay_s: int = 600) -> Any:
    """A submitit ``SlurmInfoWatcher`` that reads ``squeue`` (requires submitit)."""
    from submitit.slurm.slurm import SlurmInfoWatcher

    class SqueueInfoWatcher(SlurmInfoWatcher):
        """Job states from ``squeue --states=all``: pending, running and recently ended jobs."""

        def _make_command(self) -> list[str] | None:
            if not self._registered - self._finished:
                return None
            # all of this user's jobs: never an error, unlike --jobs with only ended ids
            return ["squeue", "--noheader", "--me", "--states=all", "--format=%i|%T|%N"]

        def read_info(self, string: bytes | str) -> dict[str, dict[str, str]]:
            if not isinstance(string, str):
                string = string.decode()
            info = super().read_info("JobID|State|NodeList\n" + string)
            for job_id in self._registered - self._finished:
                info.setdefault(job_id, {"JobID": job_id, "State": UNLISTED})
            return info

    return SqueueInfoWatcher(delay_s=delay_s)


class SlurmAccountingCallback(Callback):
    """Before a SLURM sweep: when ``sacct`` cannot answer, poll job states with ``squeue``."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        target = str(config.hydra.launcher.get("_target_", ""))
        if not target.endswith("submitit_launcher.SlurmLauncher"):
            return
        problem = sacct_problem()
        if problem is None:
            return
        from submitit.slurm.slurm import SlurmJob

        SlurmJob.watcher = make_squeue_watcher()
        log.info("sacct cannot report job states (%s); job states come from squeue", problem)


def ignore_sigterm_once_requeued() -> bool:
    """In a submitit SLURM job, make submitit's requeue signal handler ignore ``SIGTERM`` first.

    Returns whether it did (not outside a submitit SLURM job, nor where no handler is set).
    From the requeue signal on, ``SIGTERM`` is ignored, by the job and by the ``scontrol
    requeue`` it then starts (an ignored signal stays ignored across ``exec``); SLURM's
    ``SIGKILL``, ``KillWait`` seconds after its ``SIGTERM``, still ends the job. Before that
    signal nothing changes, so a worker process started by the run still ends at ``SIGTERM``.
    """
    if os.environ.get("SUBMITIT_EXECUTOR") != "slurm":
        return False
    from submitit.slurm.slurm import SlurmJobEnvironment

    requeue_signal = getattr(signal, "SIG" + SlurmJobEnvironment.USR_SIG)
    requeue = signal.getsignal(requeue_signal)
    if not callable(requeue):
        return False

    def ignore_sigterm_then_requeue(signum: int, frame: FrameType | None) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        requeue(signum, frame)

    signal.signal(requeue_signal, ignore_sigterm_then_requeue)
    return True


class SlurmRequeueCallback(Callback):
    """In each SLURM job, before the run: a requeue ignores ``SIGTERM``, so that it completes."""

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        ignore_sigterm_once_requeued()
