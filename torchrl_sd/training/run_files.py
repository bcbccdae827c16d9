"""The layout of a training run directory, shared by the train recipe and the report.

A run directory (one Hydra job) holds:

* ``config.yaml``: the resolved configuration of the run (``algo``, ``env``, ``seed``, ...).
* ``metrics.csv``: one row per training iteration, with the columns of :data:`METRIC_COLUMNS`
  (a value that does not apply to the algorithm, such as ``kl`` for PPO, is left empty).
* ``checkpoints/last.pt``: the latest checkpoint, from which a run resumes
  (:mod:`torchrl_sd.training.checkpoint`).
* ``summary.json``: written when the run ends, with :data:`SUMMARY_FIELDS`; ``status`` is
  ``"completed"`` or ``"failed"`` (then ``error`` holds the message). A run directory without it
  is still running or was killed.
* ``run.lock``: locked by the process running in the directory (:class:`RunLock`).

Every file is replaced atomically (:func:`atomic_write_bytes`); ``metrics.csv`` grows by one
synced append per row.

A sweep directory (Hydra multirun, ``multirun/`` by default) holds one run directory per job, named
after the job's overrides (``algo=sd_ppo,seed=0``), so that the same sweep command resumes.
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import io
import json
import math
import os
import platform
import socket
import subprocess
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.csv"
SUMMARY_FILE = "summary.json"
CHECKPOINT_FILE = "checkpoints/last.pt"

#: Columns of ``metrics.csv``, in order. Diagnostics are averaged over the iteration's
#: optimizer steps (see docs/theory.md); returns are undiscounted episode returns.
METRIC_COLUMNS: tuple[str, ...] = (
    "iteration",
    "frames",
    "wall_time",
    "train_return",
    "train_episodes",
    "eval_return",
    "learning_rate",
    "loss_objective",
    "loss_critic",
    "entropy",
    "kept_fraction",
    "surrogate_variance",
    "ratio_max",
    "ratio_min",
    "ratio_mean_bias",
    "ratio_deviation",
    "kl_approx",
    "clip_fraction",
    "ESS",
    "early_stop_step",
    "optimizer_steps",
    "kl",
    "line_search_steps",
    "step_accepted",
    "ratio_max_after",
    "ratio_min_after",
    "ratio_deviation_after",
)

#: Fields of ``summary.json``.
SUMMARY_FIELDS: tuple[str, ...] = (
    "status",
    "algo",
    "env",
    "seed",
    "frames",
    "iterations",
    "wall_time",
    "final_return",
    "final_eval_return",
    "peak_rss_mib",
    "error",
    "code",  # {"commit": ..., "dirty": ...} of the recipe's checkout, or None outside git
    "machine",  # CPU model, cores, platform and Python of the run's last segment
)


#: How many ``train_return`` values the final return averages.
FINAL_WINDOW = 10


def _finite(values: Iterable[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(v)]


def final_return(train_return: Iterable[float | None], window: int = FINAL_WINDOW) -> float | None:
    r"""The final return of a run: the mean of the last ``window`` values of its ``train_return``.

    .. math::

        R_\text{final} = \frac{1}{k} \sum_{i=m-k+1}^{m} R_i, \qquad k = \min(\text{window}, m)

    where :math:`R_1, \dots, R_m` are the rows of ``metrics.csv`` whose ``train_return`` has a
    value (an empty, NaN or infinite cell is skipped: an iteration in which no episode ended).
    ``summary.json``'s ``final_return`` and the report both use this definition.

    Args:
        train_return: the ``train_return`` column, one value (or ``None``) per iteration.
        window: how many values the mean takes (at most).

    Returns:
        The mean, or ``None`` when no row has a value.

    Examples:
        >>> final_return([None, 1.0, 2.0, None, 4.0], window=2)
        3.0
        >>> final_return([None, float("nan")]) is None
        True
    """
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")
    values = _finite(train_return)[-window:]
    return sum(values) / len(values) if values else None


def final_eval_return(eval_return: Iterable[float | None]) -> float | None:
    """The final evaluation return of a run: ``eval_return`` of the last row, if it has one.

    An earlier evaluation is not taken instead: it was at fewer frames.

    Args:
        eval_return: the ``eval_return`` column, one value (or ``None``) per iteration.

    Returns:
        The last row's value, or ``None`` when it is empty, NaN or infinite.

    Examples:
        >>> final_eval_return([None, 5.0, 7.0]), final_eval_return([5.0, None])
        (7.0, None)
    """
    values = list(eval_return)
    last = values[-1] if values else None
    return float(last) if last is not None and math.isfinite(last) else None


def cpu_model() -> str:
    """The CPU model: ``model name`` of ``/proc/cpuinfo``, else ``platform.processor()``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_description() -> dict[str, Any]:
    """This machine: CPU model, logical cores, platform and Python (no host name)."""
    return {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
    }


def git_commit(path: Path) -> dict[str, Any] | None:
    """The commit of the git checkout holding ``path`` and whether it has changes; ``None`` if none."""
    where = path if path.is_dir() else path.parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(where), *args], capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def read_metrics(run_dir: str | Path) -> list[dict[str, float | None]]:
    """The rows of a run's ``metrics.csv`` as floats (``None`` for an empty cell)."""
    with open(Path(run_dir) / METRICS_FILE, newline="") as handle:
        return [
            {key: (float(value) if value not in ("", None) else None) for key, value in row.items()}
            for row in csv.DictReader(handle)
        ]


def read_summary(run_dir: str | Path) -> dict[str, Any] | None:
    """A run's ``summary.json``, or ``None`` when the run has not ended."""
    path = Path(run_dir) / SUMMARY_FILE
    if not path.exists():
        return None
    return json.loads(path.read_text())


class RunDirError(RuntimeError):
    """A run directory that cannot be used as it is; the message says why and how to go on."""


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _fsync_directory(directory: Path) -> None:
    """Make a rename in ``directory`` durable (a crash after it cannot undo it)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


#: Temporary files of :func:`atomic_write_bytes`: ``.<name>.<random>.tmp`` next to the file.
_TEMPORARY_GLOB = ".*.tmp"


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` all at once: a kill or a full disk leaves the old file or the new.

    ``data`` goes to a temporary file of a unique name in the same directory, which is synced
    and renamed over ``path``; the directory is synced after the rename. On an error the
    temporary file is removed and the error raised.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        try:
            os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 would hide the file from the group
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)


def remove_stale_temporaries(run_dir: str | Path) -> None:
    """Remove what :func:`atomic_write_bytes` left behind when a run was killed mid-write.

    Call it only with the run directory's lock held: then no other process is writing them.
    """
    run_dir = Path(run_dir)
    for directory in (run_dir, (run_dir / CHECKPOINT_FILE).parent):
        for path in directory.glob(_TEMPORARY_GLOB) if directory.is_dir() else ():
            path.unlink(missing_ok=True)


#: The lock file of a run directory (:class:`RunLock`).
LOCK_FILE = "run.lock"


class RunLock:
    """An exclusive lock on a run directory for the life of a run (``fcntl.flock``).

    The lock file holds the holder's pid and host. The lock belongs to the open file, so the
    kernel releases it when the holder dies (killed, preempted): a lock file left behind never
    blocks the next run.

    Raises:
        RunDirError: on entry, when another process holds the lock (named by its pid and host).
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._holder(fd)
            os.close(fd)
            raise RunDirError(
                f"{self.run_dir} is in use by another run ({holder}); wait for it to end, or "
                "give this run a directory of its own (hydra.run.dir=...)."
            ) from None
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        holder = json.dumps({"pid": os.getpid(), "host": socket.gethostname()}) + "\n"
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, holder.encode(), 0)
        except BaseException:
            self.release()
            raise
        return self

    @staticmethod
    def _holder(fd: int) -> str:
        try:
            holder = json.loads(os.pread(fd, 4096, 0).decode())
            return f"pid {int(holder['pid'])} on host {str(holder['host'])[:100]}"
        except (OSError, ValueError, KeyError, TypeError):
            return "a process that has not written its pid yet"

    def release(self) -> None:
        """Give the lock up (closing the file releases it)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __exit__(self, *exc_info: object) -> None:
        self.release()


def _csv_line(row: dict[str, Any] | None) -> bytes:
    """One line of ``metrics.csv`` (the header for ``None``), as ``csv.DictWriter`` writes it."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=METRIC_COLUMNS)
    if row is None:
        writer.writeheader()
    else:
        writer.writerow(row)
    return text.getvalue().encode()


def metrics_prefix(
    path: str | Path, iteration: int, frames: int, expected_sha256: str | None
) -> tuple[list[bytes], str | None]:
    """The header and rows ``1..iteration`` of a ``metrics.csv``, checked against a checkpoint.

    Rows after ``iteration`` (written after the checkpoint) are left out. A last row without its
    line end (the run was killed while appending it) is left out too, and described in the
    second value returned.

    Raises:
        RunDirError: the file is missing, has another header, its rows up to ``iteration`` are
            not ``1..iteration`` each once ending at ``frames`` frames, or they are not the
            bytes the checkpoint was written after (``expected_sha256``).
    """
    path = Path(path)
    restart = "restore it, or start the run afresh with resume=false"
    if not path.exists():
        raise RunDirError(
            f"{path} is missing, but the checkpoint is at iteration {iteration}; {restart}."
        )
    lines = path.read_bytes().splitlines(keepends=True)
    header = _csv_line(None)
    if not lines or lines[0] != header:
        raise RunDirError(
            f"{path} does not start with the header of metrics.csv "
            f"({', '.join(METRIC_COLUMNS[:3])}, ...); {restart}."
        )
    rows, note = lines[1:], None
    if rows and not rows[-1].endswith(b"\n"):
        note = f"dropped the last row of {path}: it was cut off while it was written"
        rows = rows[:-1]
    kept = rows[:iteration]
    numbers = []
    for line in kept:
        try:
            record = next(csv.DictReader([header.decode(), line.decode()]))
            numbers.append((int(float(record["iteration"])), int(float(record["frames"]))))
        except (ValueError, TypeError, StopIteration, UnicodeDecodeError):
            numbers.append((None, None))
    if [n for n, _ in numbers] != list(range(1, iteration + 1)) or (
        iteration and numbers[-1][1] != frames
    ):
        found = ", ".join(str(n) for n, _ in numbers[:12]) or "none"
        raise RunDirError(
            f"{path} does not hold iterations 1 to {iteration} once each, up to {frames} "
            f"frames, as the checkpoint does (its first rows: iterations {found}); {restart}."
        )
    if expected_sha256 is not None:
        if hashlib.sha256(b"".join([header, *kept])).hexdigest() != expected_sha256:
            raise RunDirError(
                f"{path}: rows 1 to {iteration} differ from those the checkpoint was written "
                f"after; {restart}."
            )
    return [header, *kept], note


class MetricsWriter:
    """Writes ``metrics.csv``: a new file, or on resume the checkpoint's rows; then appends rows.

    The file is first written whole and atomically (:func:`atomic_write_bytes`): a kill while
    resuming leaves the old file. Each row is appended with one write and synced; a row cut off
    by a kill is dropped by the next resume (:func:`metrics_prefix`). :meth:`sha256` is the hash
    of the file so far, which the checkpoint records.

    Args:
        run_dir: the run directory.
        lines: the header and the rows to keep, from :func:`metrics_prefix`; ``None`` starts a
            new file.
    """

    def __init__(self, run_dir: str | Path, lines: list[bytes] | None = None) -> None:
        self.path = Path(run_dir) / METRICS_FILE
        data = b"".join(lines) if lines is not None else _csv_line(None)
        atomic_write_bytes(self.path, data)
        self._digest = hashlib.sha256(data)

    def write(self, row: dict[str, Any]) -> None:
        """Append one row; keys outside :data:`METRIC_COLUMNS` are an error, missing ones empty."""
        unknown = set(row) - set(METRIC_COLUMNS)
        if unknown:
            raise KeyError(f"metrics outside METRIC_COLUMNS: {sorted(unknown)}")
        line = _csv_line(row)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            _write_all(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
        self._digest.update(line)

    def sha256(self) -> str:
        """SHA-256 of every byte written to the file so far."""
        return self._digest.hexdigest()


def write_summary(run_dir: str | Path, summary: dict[str, Any]) -> None:
    """Write ``summary.json`` atomically (keys outside :data:`SUMMARY_FIELDS` are an error)."""
    unknown = set(summary) - set(SUMMARY_FIELDS)
    if unknown:
        raise KeyError(f"summary fields outside SUMMARY_FIELDS: {sorted(unknown)}")
    atomic_write_bytes(
        Path(run_dir) / SUMMARY_FILE, (json.dumps(summary, indent=2) + "\n").encode()
    )


def write_config(run_dir: str | Path, text: str) -> None:
    """Write ``config.yaml`` (the resolved configuration, as YAML text), atomically."""
    atomic_write_bytes(Path(run_dir) / CONFIG_FILE, text.encode())
