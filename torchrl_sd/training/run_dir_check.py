"""A run directory that cannot be written to is one ``error:`` line, before Hydra writes in it.

Hydra creates the run directory, opens its log file and writes ``.hydra/`` before the recipe
starts: a read-only directory, a full disk or a path too long for the file system would end
there in a traceback. :class:`RunDirCheckCallback`, which ``conf/config.yaml`` enables, tries
the directory first, when a single run starts (a sweep's jobs are checked by the recipe), and
stops with the recipe's ``error:`` line and exit status 2.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

#: What the check writes: more than a file system with almost no space left takes.
PROBE_BYTES = 64 * 1024


def check_writable(run_dir: Path) -> None:
    """Create ``run_dir`` and write, sync and remove a temporary file in it; ``OSError`` if not."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryFile(dir=run_dir) as probe:
        probe.write(bytes(PROBE_BYTES))
        probe.flush()
        os.fsync(probe.fileno())


class RunDirCheckCallback(Callback):
    """Refuse a run whose directory cannot be written, in one line (see the module)."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        run_dir = Path(config.hydra.run.dir)
        try:
            check_writable(run_dir)
        except OSError as error:
            print(
                f"error: {error} (run directory {run_dir}). Nothing was written: fix the cause "
                "and run the same command again.",
                file=sys.stderr,
            )
            sys.exit(2)
