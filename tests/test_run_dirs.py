"""Run directories: nothing lost, nothing mixed, nothing executed (docs/resuming.md).

The recipe runs in this process (``recipes/train.py``'s :func:`run_reporting_errors`, what its
``main`` calls) on two 64-frame iterations of Hopper, so that a failure can be injected at each
single write, sync or rename of the run directory's files: ``run_files.os`` is replaced by a
proxy that counts those calls and fails the n-th.
"""

from __future__ import annotations

import copy
import csv
import errno
import functools
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from recipe_train import compose_config, load_recipe

from torchrl_sd.training import run_files
from torchrl_sd.training.checkpoint import CHECKPOINT_FORMAT, state_checksum

TINY = (
    "env=hopper",
    "algo.frames_per_batch=64",
    "algo.minibatch_size=32",
    "algo.epochs=1",
    "total_frames=128",
    "eval.interval_frames=0",
    "checkpoint.interval_iterations=1",
    "progress=false",
    "compile=false",
    "device=cpu",
)
COUNTED = ("write", "pwrite", "ftruncate", "fsync", "replace")


class Killed(BaseException):
    """Stands for SIGKILL: no ``except Exception`` of the recipe sees it."""


class FaultyOS:
    """``os`` for ``run_files``: records the counted calls, and from the ``fail_at``-th on raises."""

    def __init__(self, fail_at: int | None = None, error: BaseException | None = None) -> None:
        self.fail_at, self.error = fail_at, error
        self.calls: list[tuple[str, str]] = []
        self.pause_at: tuple[int, threading.Event, threading.Event] | None = None

    def __getattr__(self, name: str):
        target = getattr(os, name)
        if name not in COUNTED:
            return target

        def counted(*args, **kwargs):
            self.calls.append((name, str(args[1]) if name == "replace" else ""))
            if self.pause_at is not None and len(self.calls) == self.pause_at[0]:
                self.pause_at[1].set()
                assert self.pause_at[2].wait(60)
            if self.fail_at is not None and len(self.calls) >= self.fail_at:
                raise self.error
            return target(*args, **kwargs)

        return counted


@functools.cache
def _composed(overrides: tuple[str, ...]):
    return compose_config(*TINY, *overrides)


def cfg_of(*overrides: str):
    """The tiny run's configuration (composed once per set of overrides: Hydra is slow at it)."""
    return copy.deepcopy(_composed(overrides))


def run(run_dir: Path, *overrides: str, faults: FaultyOS | None = None) -> int:
    """The recipe on ``run_dir``; its exit status (``Killed`` propagates)."""
    recipe = load_recipe()
    saved = run_files.os
    run_files.os = faults if faults is not None else os
    try:
        return recipe.run_reporting_errors(cfg_of(*overrides), run_dir)
    finally:
        run_files.os = saved


def metrics_without_wall_time(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        row.pop("wall_time")
    return rows


def error_lines(captured: str) -> list[str]:
    return [line for line in captured.splitlines() if line.startswith("error:")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> list[dict[str, str]]:
    """The metrics of an uninterrupted run."""
    run_dir = tmp_path_factory.mktemp("reference")
    assert run(run_dir) == 0
    rows = metrics_without_wall_time(run_dir)
    assert [row["iteration"] for row in rows] == ["1", "2"]
    return rows


@pytest.fixture(scope="module")
def partial(tmp_path_factory) -> Path:
    """A run killed right after its first checkpoint: one row, the checkpoint of iteration 1."""
    recorder = FaultyOS()
    assert run(tmp_path_factory.mktemp("count"), faults=recorder) == 0
    first_save = next(
        index
        for index, (name, target) in enumerate(recorder.calls)
        if name == "replace" and target.endswith("last.pt")
    )
    run_dir = tmp_path_factory.mktemp("partial")
    # the call after the rename is the directory's fsync; the one after it is iteration 2's
    with pytest.raises(Killed):
        run(run_dir, faults=FaultyOS(first_save + 3, Killed()))
    assert len(metrics_without_wall_time(run_dir)) == 1
    assert not (run_dir / "summary.json").exists()
    return run_dir


def copy_of(partial: Path, where: Path) -> Path:
    shutil.copytree(partial, where)
    return where


def resume_calls(partial: Path, where: Path) -> int:
    """How many counted calls a resume of ``partial`` to the end makes."""
    recorder = FaultyOS()
    assert run(copy_of(partial, where), faults=recorder) == 0
    return len(recorder.calls)


def test_a_kill_at_any_write_of_a_resume_then_a_rerun_equals_the_uninterrupted_run(
    tmp_path, partial, reference
):
    calls = resume_calls(partial, tmp_path / "count")
    assert calls >= 15  # lock, config.yaml, metrics.csv, a row, the checkpoint, summary.json
    for n in range(1, calls + 1):
        run_dir = copy_of(partial, tmp_path / f"kill{n}")
        with pytest.raises(Killed):
            run(run_dir, faults=FaultyOS(n, Killed()))
        assert run(run_dir) == 0, n
        assert metrics_without_wall_time(run_dir) == reference, n
        assert json.loads((run_dir / "summary.json").read_text())["status"] == "completed"


def test_temporary_files_a_kill_left_are_removed_by_the_next_run(tmp_path, partial, reference):
    run_dir = copy_of(partial, tmp_path / "run")
    # a SIGKILL between the temporary file's creation and its rename leaves it behind
    left = [run_dir / ".metrics.csv.k2x9a.tmp", run_dir / "checkpoints" / ".last.pt.q8z1b.tmp"]
    for path in left:
        path.write_bytes(b"half a file")
    assert run(run_dir) == 0
    assert not any(path.exists() for path in left)
    assert metrics_without_wall_time(run_dir) == reference


def test_a_full_disk_at_any_write_of_a_resume_is_one_error_line_and_resumable(
    tmp_path, partial, reference, capsys
):
    calls = resume_calls(partial, tmp_path / "count")
    for n in range(1, calls + 1):
        run_dir = copy_of(partial, tmp_path / f"full{n}")
        capsys.readouterr()
        full = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        assert run(run_dir, faults=FaultyOS(n, full)) == 2, n
        lines = error_lines(capsys.readouterr().err)
        assert len(lines) == 1 and "No space left on device" in lines[0], lines
        assert run(run_dir) == 0, n
        assert metrics_without_wall_time(run_dir) == reference, n


class Marker:
    """Unpickled, it would create ``path``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def test_a_checkpoint_that_would_run_code_is_refused_and_never_unpickled(tmp_path, partial, capsys):
    run_dir = copy_of(partial, tmp_path / "run")
    marker = tmp_path / "marker"
    checkpoint = run_dir / "checkpoints" / "last.pt"
    state = torch.load(checkpoint, weights_only=True)
    state["env"] = Marker(marker)
    torch.save(state, checkpoint)
    before = checkpoint.read_bytes()
    assert run(run_dir) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "not unpickled" in lines[0], lines
    assert not marker.exists()
    assert checkpoint.read_bytes() == before


def test_a_checkpoint_of_the_older_pickled_format_is_refused_with_how_to_go_on(
    tmp_path, partial, capsys
):
    run_dir = copy_of(partial, tmp_path / "run")
    checkpoint = run_dir / "checkpoints" / "last.pt"
    state = torch.load(checkpoint, weights_only=True)
    del state["format"], state["checksum"]
    torch.save(state, checkpoint)
    assert run(run_dir) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "older format" in line and "resume=false" in line


def test_changed_checkpoint_bytes_are_refused(tmp_path, partial, capsys):
    run_dir = copy_of(partial, tmp_path / "run")
    checkpoint = run_dir / "checkpoints" / "last.pt"
    state = torch.load(checkpoint, weights_only=True)
    assert state["format"] == CHECKPOINT_FORMAT and state["checksum"] == state_checksum(state)
    weight = next(value for key, value in state["loss"].items() if key.endswith("weight"))
    weight.view(-1)[0] += 1.0  # one weight of one matrix, the checksum left as it was
    torch.save(state, checkpoint)
    assert run(run_dir) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "checksum" in line

    raw = bytearray((partial / "checkpoints" / "last.pt").read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # a flipped byte anywhere: the container or a tensor
    checkpoint.write_bytes(bytes(raw))
    assert run(run_dir) == 2
    assert len(error_lines(capsys.readouterr().err)) == 1


@pytest.mark.parametrize(
    ("override", "named"),
    [("seed=1", "seed: 0 -> 1"), ("algo=ppo", "algo.name: 'sd_ppo' -> 'ppo'")],
)
def test_a_resume_with_another_configuration_is_refused_naming_what_differs(
    tmp_path, partial, capsys, override, named
):
    run_dir = copy_of(partial, tmp_path / "run")
    files = {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()}
    assert run(run_dir, override) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert named in line and "resume=false" in line, line
    after = {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()}
    del files[run_dir / "run.lock"], after[run_dir / "run.lock"]  # the pid of the last process
    assert after == files  # config.yaml included: still the run's own


def test_a_torn_last_row_is_dropped_and_written_again(tmp_path, partial, reference, capsys):
    run_dir = copy_of(partial, tmp_path / "run")
    metrics = run_dir / "metrics.csv"
    # iteration 2's row cut off after one byte: read as a row, it would be iteration 1's again
    metrics.write_bytes(metrics.read_bytes() + b"1")
    assert run(run_dir) == 0
    assert "dropped the last row" in capsys.readouterr().err
    assert metrics_without_wall_time(run_dir) == reference


def test_metrics_that_do_not_match_the_checkpoint_are_refused(tmp_path, partial, capsys):
    run_dir = copy_of(partial, tmp_path / "run")
    metrics = run_dir / "metrics.csv"
    header, row = metrics.read_bytes().splitlines(keepends=True)
    metrics.write_bytes(header + row.replace(b"1,64,", b"1,64,9", 1))  # its wall time edited
    assert run(run_dir) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "differ from those the checkpoint" in line

    metrics.write_bytes(header)  # the checkpoint's row lost
    assert run(run_dir) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "iterations 1 to 1" in line

    metrics.unlink()
    assert run(run_dir) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "metrics.csv is missing" in line


@pytest.mark.parametrize("summary", [b"", b'{"status": "compl', b"[]"])
def test_an_unreadable_summary_resumes_and_is_written_again(
    tmp_path, partial, reference, capsys, summary
):
    run_dir = copy_of(partial, tmp_path / "run")
    (run_dir / "summary.json").write_bytes(summary)
    assert run(run_dir) == 0
    assert "summary.json is unreadable" in capsys.readouterr().err
    assert metrics_without_wall_time(run_dir) == reference
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "completed"


def test_a_second_process_on_the_directory_is_refused_and_the_first_completes(
    tmp_path, reference, capsys
):
    run_dir = tmp_path / "run"
    first = FaultyOS()
    paused, go_on = threading.Event(), threading.Event()
    first.pause_at = (12, paused, go_on)  # mid-run: after the first row, in the checkpoint
    status: list[int] = []
    thread = threading.Thread(target=lambda: status.append(run(run_dir, faults=first)))
    thread.start()
    try:
        assert paused.wait(120)
        files = {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()}
        second = load_recipe().run_reporting_errors(cfg_of(), run_dir)
        after = {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()}
    finally:
        go_on.set()
        thread.join(120)
    assert second == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert f"pid {os.getpid()} on host {socket.gethostname()}" in line
    assert after == files  # the second wrote nothing
    assert status == [0]
    assert metrics_without_wall_time(run_dir) == reference  # unique rows, 1 and 2


def test_a_lock_left_by_a_killed_process_does_not_block(tmp_path, reference, capsys):
    run_dir = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from torchrl_sd.training.run_files import RunLock; "
            f"lock = RunLock({str(run_dir)!r}).__enter__(); print('locked', flush=True); "
            "sys.stdin.read()",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert run(run_dir) == 2
        (line,) = error_lines(capsys.readouterr().err)
        assert f"pid {holder.pid} on host" in line
    finally:
        holder.kill()  # SIGKILL: no chance to unlock
        holder.wait()
    assert (run_dir / "run.lock").exists()
    assert run(run_dir) == 0
    assert metrics_without_wall_time(run_dir) == reference


@pytest.fixture
def tmpfs(tmp_path) -> Iterator[Path]:
    """A small tmpfs (mounting needs root; skipped where the machine does not allow it)."""
    mount_point = tmp_path / "tmpfs"
    mount_point.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount_point)], capture_output=True
    )
    if mounted.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()[:200]}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


def remount(mount_point: Path, options: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{options}", str(mount_point)], check=True)


def test_a_read_only_directory_is_one_error_line_then_resumes(tmpfs, partial, reference, capsys):
    run_dir = copy_of(partial, tmpfs / "run")
    files = {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()}
    remount(tmpfs, "ro")
    assert run(run_dir) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "Read-only file system" in line and "resume" in line
    remount(tmpfs, "rw")
    assert {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()} == files
    assert run(run_dir) == 0
    assert metrics_without_wall_time(run_dir) == reference


def test_a_full_disk_is_one_error_line_then_resumes_once_there_is_space(
    tmpfs, partial, reference, capsys
):
    run_dir = copy_of(partial, tmpfs / "run")
    # room for a row, not for a second checkpoint beside the first
    free = os.statvfs(tmpfs).f_bavail * os.statvfs(tmpfs).f_frsize
    (tmpfs / "filler").write_bytes(bytes(free - 64 * 1024))
    checkpoint = (run_dir / "checkpoints" / "last.pt").read_bytes()
    assert run(run_dir) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "No space left on device" in line
    assert (run_dir / "checkpoints" / "last.pt").read_bytes() == checkpoint
    assert not list(run_dir.rglob(".*.tmp"))
    (tmpfs / "filler").unlink()
    assert run(run_dir) == 0
    assert metrics_without_wall_time(run_dir) == reference
