"""Where runs are: run directories and run records, found at any depth, and the archive.

A record is one compressed file per finished run that the report reads like its directory: it
keeps, verbatim, the three files of a run directory that the report reads (``config.yaml``,
``summary.json``, ``metrics.csv``), the path the run had, and the machine and git commit that the
run's summary names (else those of the machine writing the record). It is a gzip-compressed JSON
object, named ``<run>.run.json.gz``.
"""

from __future__ import annotations

import datetime
import gzip
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchrl_sd.run_schema import (
    CONFIG_FILE,
    METRICS_FILE,
    SUMMARY_FILE,
    git_commit,
    machine_description,
)

RECORD_SUFFIX = ".run.json.gz"
RECORD_FORMAT = "torchrl_sd run record"
RECORD_VERSION = 1
#: The files of a run directory kept in a record.
RECORD_FILES: tuple[str, ...] = (CONFIG_FILE, SUMMARY_FILE, METRICS_FILE)
#: Above this size the archive warns: a record should stay a few hundred kB.
RECORD_SIZE_WARNING = 500 * 1024
#: Directories never searched for runs: Hydra's and W&B's own ``config.yaml`` live there.
_SKIPPED_DIRS = {"wandb", "checkpoints", "__pycache__"}


def is_record(path: str | Path) -> bool:
    """Whether ``path`` names a run record (by its suffix).

    Examples:
        >>> is_record("runs/algo=ppo,seed=0.run.json.gz"), is_record("runs/config.yaml")
        (True, False)
    """
    return str(path).endswith(RECORD_SUFFIX)


def _natural_key(path: Path) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", str(path))]


def find_run_dirs(root: str | Path) -> list[Path]:
    """The runs under ``root``: run directories (holding a ``config.yaml``) and run records.

    ``root`` itself when it is a run directory or a record. Searches at any depth; does not descend
    into a run directory, hidden directories (``.hydra``) or ``wandb``/``checkpoints`` directories.
    Sorted with numbers in numeric order.
    """
    root = Path(root)
    if is_record(root):
        return [root]
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        if CONFIG_FILE in filenames:
            found.append(Path(dirpath))
            dirnames[:] = []
            continue
        found.extend(Path(dirpath) / name for name in filenames if is_record(name))
        dirnames[:] = [d for d in dirnames if not d.startswith(".") and d not in _SKIPPED_DIRS]
    return sorted(found, key=_natural_key)


def make_record(run_dir: Path) -> dict[str, Any]:
    """The record of a run directory (its files as text; a file it lacks is ``None``)."""
    files = {
        name: (run_dir / name).read_bytes().decode("utf-8", errors="replace")
        if (run_dir / name).exists()
        else None
        for name in RECORD_FILES
    }
    try:
        summary = json.loads(files[SUMMARY_FILE] or "{}")
    except ValueError:  # a torn summary.json: the archiving machine's description instead
        summary = {}
    return {
        "format": RECORD_FORMAT,
        "version": RECORD_VERSION,
        "source": str(run_dir),
        "files": files,
        "machine": summary.get("machine") or machine_description(),
        "git": summary.get("code") or git_commit(run_dir),
        "archived_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def read_record(path: str | Path) -> dict[str, Any]:
    """A record as written by :func:`write_record`.

    Raises:
        ValueError: the file is not a run record (or of a newer version).
    """
    try:
        record = json.loads(gzip.decompress(Path(path).read_bytes()))
    except (OSError, EOFError, ValueError) as error:
        raise ValueError(f"{path}: not a run record ({error})") from error
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        raise ValueError(f"{path}: not a run record (no format {RECORD_FORMAT!r})")
    if record.get("version", 0) > RECORD_VERSION:
        raise ValueError(f"{path}: record version {record['version']} is newer than this report's")
    return record


def write_record(record: dict[str, Any], path: Path) -> int:
    """Write ``record`` compressed to ``path`` (through a rename); returns its size in bytes."""
    data = gzip.compress(json.dumps(record, sort_keys=True).encode(), compresslevel=9, mtime=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_bytes(data)
    os.replace(temporary, path)
    return len(data)


def record_name(run_dir: Path, root: Path) -> str:
    """The file name of a run's record: its path below ``root``, ``/`` as ``__``, made safe.

    Examples:
        >>> record_name(Path("multirun/a/algo=ppo,seed=0"), Path("multirun"))
        'a__algo=ppo,seed=0.run.json.gz'
        >>> record_name(Path("runs/my run"), Path("runs/my run"))
        'my_run.run.json.gz'
    """
    relative = run_dir.relative_to(root) if run_dir != root else Path(run_dir.name)
    name = "__".join(relative.parts) or "run"
    return re.sub(r"[^A-Za-z0-9._=,+-]+", "_", name) + RECORD_SUFFIX


def archive(roots: Sequence[str | Path], to: Path) -> tuple[list[tuple[Path, int]], list[str]]:
    """Write a record of every finished run (with ``summary.json``) under ``roots`` into ``to``.

    Returns:
        The records written with their sizes, and notes (runs skipped, large records).

    Raises:
        ValueError: two runs would get the same record name.
    """
    written, notes, names = [], [], {}
    for root in map(Path, roots):
        for run_dir in find_run_dirs(root):
            if is_record(run_dir):
                notes.append(f"{run_dir}: already a record, skipped")
                continue
            if not (run_dir / SUMMARY_FILE).exists():
                notes.append(f"{run_dir}: unfinished (no {SUMMARY_FILE}), not archived")
                continue
            name = record_name(run_dir, root)
            if name in names:
                raise ValueError(f"{run_dir} and {names[name]} both give the record name {name}")
            names[name] = run_dir
            size = write_record(make_record(run_dir), to / name)
            written.append((to / name, size))
            if size > RECORD_SIZE_WARNING:
                notes.append(f"{to / name}: {size / 1024:.0f} kB, more than a record should hold")
    return written, notes
