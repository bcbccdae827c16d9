"""Runs read from run directories or records, and the archive of records (docs/reports.md)."""

from __future__ import annotations

import csv
import datetime
import gzip
import io
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_sd.run_schema import (
    CONFIG_FILE,
    METRICS_FILE,
    SUMMARY_FILE,
    final_eval_return,
    final_return,
    git_commit,
    machine_description,
)

RECORD_SUFFIX = ".run.json.gz"
RECORD_FORMAT = "torchrl_sd run record"
RECORD_VERSION = 1
#: Above this size (kB) the archive warns: a record should stay a few hundred kB.
RECORD_SIZE_WARNING = 500
#: Directories never searched for runs: Hydra's and W&B's own ``config.yaml`` live there.
_SKIPPED_DIRS = {"wandb", "checkpoints", "__pycache__"}
#: Environment families in the order of the report.
FAMILIES: tuple[str, ...] = ("mujoco", "dmc", "atari")
#: The name prefixes of the variants of a baseline, in column order.
VARIANT_PREFIXES: tuple[str, ...] = ("sd_", "lsd_", "rsd_")
COMPLETED, FAILED, UNFINISHED, INVALID = "completed", "failed", "unfinished", "invalid"


def find_run_dirs(root: str | Path) -> list[Path]:
    """The run directories and records under ``root``, numbers sorted numerically."""
    if str(root).endswith(RECORD_SUFFIX):
        return [Path(root)]
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        if CONFIG_FILE in filenames:
            found.append(Path(dirpath))
            dirnames[:] = []
            continue
        found.extend(Path(dirpath) / name for name in filenames if name.endswith(RECORD_SUFFIX))
        dirnames[:] = [d for d in dirnames if not d.startswith(".") and d not in _SKIPPED_DIRS]
    return sorted(
        found, key=lambda p: [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", str(p))]
    )


def _read_files(run_dir: Path) -> dict[str, str | None]:
    """The run's files as a record keeps them: text, ``None`` for a file it lacks."""
    paths = {name: run_dir / name for name in (CONFIG_FILE, SUMMARY_FILE, METRICS_FILE)}
    return {
        n: p.read_bytes().decode(errors="replace") if p.exists() else None for n, p in paths.items()
    }


def read_record(path: str | Path) -> dict[str, Any]:
    """A record as :func:`archive` writes it (``ValueError`` if the file is not one)."""
    try:
        record = json.loads(gzip.decompress(Path(path).read_bytes()))
    except (OSError, EOFError, ValueError) as error:
        raise ValueError(f"{path}: not a run record ({error})") from error
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        raise ValueError(f"{path}: not a run record (no format {RECORD_FORMAT!r})")
    if record.get("version", 0) > RECORD_VERSION:
        raise ValueError(f"{path}: record version {record['version']} is newer than this report's")
    return record


def record_name(run_dir: Path, root: Path) -> str:
    """The file name of a run's record: its path below ``root``, ``/`` as ``__``, made safe.

    >>> record_name(Path("multirun/a/algo=ppo,seed=0"), Path("multirun"))
    'a__algo=ppo,seed=0.run.json.gz'
    """
    relative = run_dir.relative_to(root) if run_dir != root else Path(run_dir.name)
    name = "__".join(relative.parts) or "run"
    return re.sub(r"[^A-Za-z0-9._=,+-]+", "_", name) + RECORD_SUFFIX


def archive(roots: Sequence[str | Path], to: Path) -> tuple[list[tuple[Path, int]], list[str]]:
    """Write a record of every finished run under ``roots`` into ``to``: (record, size)s, notes."""
    written, notes, names = [], [], {}
    for root in map(Path, roots):
        for run_dir in find_run_dirs(root):
            if str(run_dir).endswith(RECORD_SUFFIX):
                notes.append(f"{run_dir}: already a record, skipped")
                continue
            if not (run_dir / SUMMARY_FILE).exists():
                notes.append(f"{run_dir}: unfinished (no {SUMMARY_FILE}), not archived")
                continue
            name = record_name(run_dir, root)
            if name in names:
                raise ValueError(f"{run_dir} and {names[name]} both give the record name {name}")
            names[name] = run_dir
            files, now = _read_files(run_dir), datetime.datetime.now(datetime.timezone.utc)
            now = now.isoformat(timespec="seconds")
            try:
                summary = json.loads(files[SUMMARY_FILE] or "{}")
            except ValueError:  # a torn summary.json: the archiving machine's description instead
                summary = {}
            record = {"format": RECORD_FORMAT, "version": RECORD_VERSION, "source": str(run_dir)}
            record |= {"files": files, "machine": summary.get("machine") or machine_description()}
            record |= {"git": summary.get("code") or git_commit(run_dir), "archived_at": now}
            data = gzip.compress(json.dumps(record, sort_keys=True).encode(), mtime=0)
            to.mkdir(parents=True, exist_ok=True)
            (to / f"{name}.tmp").write_bytes(data)
            os.replace(to / f"{name}.tmp", to / name)  # never a torn record
            written.append((to / name, len(data)))
            if (size := len(data) / 1024) > RECORD_SIZE_WARNING:
                notes.append(f"{to / name}: {size:.0f} kB, more than a record should hold")
    return written, notes


def nested_get(config: Any, dotted: str) -> Any:
    """``config["a"]["b"]`` for ``"a.b"``; ``None`` where a key is missing."""
    for part in dotted.split("."):
        if not isinstance(config, dict) or part not in config:
            return None
        config = config[part]
    return config


def infer_family(env_name: str) -> str:
    """The family of an environment name without ``env.family``.

    >>> infer_family("ALE/Pong-v5"), infer_family("Ant-v5"), infer_family("dog-run")
    ('atari', 'mujoco', 'dmc')
    """
    if env_name.startswith("ALE/") or "NoFrameskip" in env_name:
        return "atari"
    return "mujoco" if re.search(r"-v\d+$", env_name) else "dmc"


def default_baseline(algo: str) -> str:
    """The baseline of an algorithm name without ``algo.baseline``.

    >>> default_baseline("sd_ppo"), default_baseline("rsd_espo"), default_baseline("my_algo")
    ('ppo', 'espo', 'my_algo')
    """
    prefix = next((p for p in VARIANT_PREFIXES if algo.startswith(p)), "")
    return algo[len(prefix) :]


def load_config(text: str | None) -> tuple[dict[str, Any], list[str]]:
    """``config.yaml`` as plain containers, read literally, and the keys holding an interpolation."""
    from omegaconf import OmegaConf

    if text is None:
        raise FileNotFoundError("no config.yaml")
    container = OmegaConf.to_container(OmegaConf.create(text), resolve=False)
    if not isinstance(container, dict):
        raise ValueError("config.yaml is not a mapping")

    def interpolated(node: Any, prefix: str) -> list[str]:
        if isinstance(node, dict):
            return [k for key, v in node.items() for k in interpolated(v, f"{prefix}{key}.")]
        if isinstance(node, list):
            return [k for i, v in enumerate(node) for k in interpolated(v, f"{prefix}{i}.")]
        return [prefix[:-1]] if isinstance(node, str) and "${" in node else []

    return container, interpolated(container, "")


def read_metrics_tolerant(text: str | None) -> tuple[dict[str, np.ndarray], list[str]]:
    """Columns of ``metrics.csv`` as float arrays and warnings (docs/reports.md, "Counted runs")."""
    if text is None:
        raise ValueError("metrics.csv missing")
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as error:
        raise ValueError(f"metrics.csv is not CSV ({error})") from error
    if not rows:
        raise ValueError("metrics.csv is empty")
    header, body, warnings = rows[0], [row for row in rows[1:] if row], []
    if missing := [name for name in ("frames", "train_return") if name not in header]:
        raise ValueError(f"metrics.csv has no {'/'.join(missing)} column")
    if body and len(body[-1]) < len(header):
        body.pop()
        warnings.append("metrics.csv: the last row is cut short, dropped")
    if not body:
        raise ValueError("metrics.csv has no rows")
    width = len(header)
    if wrong := sum(len(row) != width for row in body):
        warnings.append(f"metrics.csv: {wrong} row(s) with a wrong number of cells")
        body = [(row + [""] * width)[:width] for row in body]
    columns, bad = {}, 0
    for name, cells in zip(header, zip(*body, strict=True), strict=True):
        columns[name] = np.full(len(cells), np.nan)
        for index, cell in enumerate(cells):
            try:
                columns[name][index] = float(cell) if cell.strip() else np.nan
            except ValueError:  # not a number: empty
                bad += 1
    if bad:
        warnings.append(f"metrics.csv: {bad} cell(s) that are not numbers, read as empty")
    return columns, warnings


@dataclass
class Run:
    """One run, read: what the report needs of it."""

    path: Path
    status: str
    algo: str | None = None
    baseline: str | None = None
    env: str | None = None
    family: str | None = None
    seed: int | None = None
    config: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, np.ndarray] = field(default_factory=dict)
    #: Why the run cannot be counted (its files are missing or corrupt).
    problems: list[str] = field(default_factory=list)
    #: Things worth knowing that do not stop the run from being counted.
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    #: The run record it was read from (``None`` for a run directory).
    record: dict[str, Any] | None = None
    final_return: float | None = None
    final_eval_return: float | None = None
    final_frames: float | None = None
    #: The column of the run in the tables: ``algo``, plus ``[key=value]`` for ``--group-by`` keys.
    label: str | None = None

    def counted(self, include_unfinished: bool = False) -> bool:
        """Whether the run enters means, aggregates and curves."""
        ok_status = self.status == COMPLETED or (include_unfinished and self.status == UNFINISHED)
        return not self.problems and self.final_return is not None and ok_status

    def reason_not_counted(self, include_unfinished: bool = False) -> str | None:
        """Why the run is left out, or ``None`` when it is counted."""
        if self.counted(include_unfinished):
            return None
        failed = "failed" + (f": {self.error}" if self.error else "")
        known = {FAILED: [failed], UNFINISHED: ["unfinished (no summary.json)"], COMPLETED: []}
        return "; ".join(known.get(self.status, [f"status {self.status}"]) + self.problems)

    def column(self, name: str) -> np.ndarray:
        """A metrics column (all NaN when the run did not log it)."""
        return self.metrics.get(name, np.full(len(self.metrics.get("frames", [])), np.nan))


def load_run(path: str | Path, group_by: tuple[str, ...] = ()) -> Run:
    """Read one run directory or record (named by its directory); bad files go to ``problems``."""
    path = Path(path)
    try:
        record = read_record(path) if str(path).endswith(RECORD_SUFFIX) else None
        files = record.get("files", {}) if record else _read_files(path)
    except (OSError, ValueError) as error:
        return Run(path=path, status=INVALID, problems=[str(error)])
    run = Run(path=Path(record["source"]) if record else path, status=UNFINISHED, record=record)
    if files.get(SUMMARY_FILE) is not None:
        try:
            run.summary = json.loads(files[SUMMARY_FILE])
            run.status = str(run.summary.get("status", INVALID))
            run.error = run.summary.get("error") or None
        except (ValueError, AttributeError) as error:
            run.status, run.summary = INVALID, {}
            run.problems.append(f"summary.json unreadable ({type(error).__name__})")
    try:
        run.config, interpolated = load_config(files.get(CONFIG_FILE))
    except Exception as error:
        run.problems.append(f"config.yaml unreadable ({type(error).__name__}: {error})")
        return run
    if interpolated:
        keys = ", ".join(interpolated)
        run.warnings.append(f"config.yaml: {keys} read literally (interpolations are not resolved)")
    algo, env = nested_get(run.config, "algo.name"), nested_get(run.config, "env.name")
    if algo is None or env is None:
        run.problems.append("config.yaml has no algo.name or env.name")
        return run
    run.algo, run.env = str(algo), str(env)
    run.baseline = str(nested_get(run.config, "algo.baseline") or default_baseline(run.algo))
    run.family = str(nested_get(run.config, "env.family") or infer_family(run.env))
    seed = nested_get(run.config, "seed")
    try:
        run.seed = int(seed) if seed is not None else None
    except (TypeError, ValueError):
        run.warnings.append(f"seed {seed!r} is not an integer")
    values = [(key.rsplit(".", 1)[-1], nested_get(run.config, key)) for key in group_by]
    parts = [f"{name}={value}" for name, value in values if value is not None]
    run.label = f"{run.algo}[{','.join(parts)}]" if parts else run.algo
    try:
        run.metrics, warnings = read_metrics_tolerant(files.get(METRICS_FILE))
    except ValueError as error:
        run.problems.append(str(error))
        return run
    run.warnings.extend(warnings)
    run.final_return = final_return(run.metrics["train_return"])
    if run.final_return is None:
        run.problems.append("metrics.csv has no train_return value")
    logged, final = run.summary.get("final_return"), run.final_return
    if isinstance(logged, int | float) and final is not None:
        if not math.isclose(logged, final, rel_tol=1e-6, abs_tol=1e-6):
            run.warnings.append(
                f"summary.json final_return {logged:g} differs from the report's {final:g}"
            )
    run.final_eval_return = final_eval_return(run.column("eval_return"))
    frames = run.metrics["frames"][np.isfinite(run.metrics["frames"])]
    run.final_frames = float(frames[-1]) if len(frames) else None
    return run


def load_runs(roots: list[str | Path], group_by: tuple[str, ...] = ()) -> list[Run]:
    """All runs under ``roots`` (each directory once, in the order found)."""
    seen, runs = set(), []
    for root in roots:
        for path in find_run_dirs(root):
            if path.resolve() not in seen:
                seen.add(path.resolve())
                runs.append(load_run(path, group_by))
    return runs
