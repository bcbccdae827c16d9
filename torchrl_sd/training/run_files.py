"""The layout of a training run directory, shared by the train recipe and the report.

A run directory (one Hydra job) holds:

* ``config.yaml``: the resolved configuration of the run (``algo``, ``env``, ``seed``, ...).
* ``metrics.csv``: one row per training iteration, with the columns of :data:`METRIC_COLUMNS`
  (a value that does not apply to the algorithm, such as ``kl`` for PPO, is left empty).
* ``checkpoints/last.pt``: the latest checkpoint (written atomically), from which a run resumes.
* ``summary.json``: written when the run ends, with :data:`SUMMARY_FIELDS`; ``status`` is
  ``"completed"`` or ``"failed"`` (then ``error`` holds the message). A run directory without it
  is still running or was killed.

A sweep directory (Hydra multirun, ``multirun/`` by default) holds one run directory per job, named
after the job's overrides (``algo=sd_ppo,seed=0``), so that the same sweep command resumes.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from torchrl_sd.run_schema import (  # noqa: F401 (the schema, re-exported for the recipes)
    CHECKPOINT_FILE,
    CONFIG_FILE,
    FINAL_WINDOW,
    METRIC_COLUMNS,
    METRICS_FILE,
    SUMMARY_FIELDS,
    SUMMARY_FILE,
    cpu_model,
    final_eval_return,
    final_return,
    git_commit,
    machine_description,
)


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


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` through a temporary file and a rename: a kill never leaves half a file."""
    import os

    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, temporary)
    os.replace(temporary, path)


class MetricsWriter:
    """Appends rows to ``metrics.csv``; on resume, first drops rows past the checkpoint.

    Args:
        run_dir: the run directory.
        keep_iterations: keep only rows with ``iteration <= keep_iterations`` (the resumed
            checkpoint's); ``None`` starts a new file.
    """

    def __init__(self, run_dir: str | Path, keep_iterations: int | None = None) -> None:
        self.path = Path(run_dir) / METRICS_FILE
        kept: list[dict[str, Any]] = []
        if keep_iterations is not None and self.path.exists():
            with open(self.path, newline="") as handle:
                kept = [
                    r for r in csv.DictReader(handle) if float(r["iteration"]) <= keep_iterations
                ]
        with open(self.path, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=METRIC_COLUMNS)
            writer.writeheader()
            writer.writerows(kept)

    def write(self, row: dict[str, Any]) -> None:
        """Append one row; keys outside :data:`METRIC_COLUMNS` are an error, missing ones empty."""
        unknown = set(row) - set(METRIC_COLUMNS)
        if unknown:
            raise KeyError(f"metrics outside METRIC_COLUMNS: {sorted(unknown)}")
        with open(self.path, "a", newline="") as handle:
            csv.DictWriter(handle, fieldnames=METRIC_COLUMNS).writerow(row)


def write_summary(run_dir: str | Path, summary: dict[str, Any]) -> None:
    """Write ``summary.json`` (keys outside :data:`SUMMARY_FIELDS` are an error)."""
    unknown = set(summary) - set(SUMMARY_FIELDS)
    if unknown:
        raise KeyError(f"summary fields outside SUMMARY_FIELDS: {sorted(unknown)}")
    (Path(run_dir) / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
