"""Third-party chatter during a run goes to the run directory's log, not the terminal.

Two libraries write to the terminal while a run starts, and break its progress bar: TorchRL's
``torchrl`` logger says ``[torchrl][INFO] Initialized LazyTensorStorage ...`` when the replay
buffer first fills, and MuJoCo's C library prints ``WARNING: compiler attribute 'settotalmass' is
deprecated ...`` (and appends it to ``MUJOCO_LOG.TXT`` in the working directory) whenever it
compiles a model whose XML uses that attribute, as Gymnasium's HalfCheetah does. Neither says
anything a user can act on. :class:`RunLog` sends both to ``train.log`` instead (the file Hydra
writes in the run directory) and leaves everything else alone: TorchRL's warnings and errors,
Python :mod:`warnings` and tracebacks still reach the terminal.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType

#: The file Hydra's job log writes in the run directory (``${hydra.job.name}.log``).
RUN_LOG_FILE = "train.log"

#: Hydra's format for its job log, for a run without Hydra.
_FORMAT = "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"

#: The logger MuJoCo's compiler warnings are written to.
MUJOCO_LOGGER = "mujoco"


class RunLog:
    """While entered, ``torchrl`` below WARNING and the ``mujoco`` logger go to ``train.log`` only.

    :func:`mujoco_warnings_logged` puts MuJoCo's warnings on the ``mujoco`` logger.

    Hydra's file handler on the root logger is reused when it writes in ``run_dir``; without one
    (a run outside Hydra), ``run_dir / "train.log"`` is opened for appending.

    Args:
        run_dir: the run directory.

    Examples:
        >>> import logging, tempfile
        >>> import torchrl  # sets up its logger: information at INFO, to the console
        >>> from pathlib import Path
        >>> run_dir = Path(tempfile.mkdtemp())
        >>> with RunLog(run_dir):
        ...     logging.getLogger("torchrl").info("initialised")  # nothing on the terminal
        >>> "initialised" in (run_dir / "train.log").read_text()
        True
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self._own_handler: logging.FileHandler | None = None
        self._restore: list[tuple[logging.Handler, int]] = []
        self._handler: logging.Handler | None = None

    def _file_handler(self) -> logging.Handler:
        directory = self.run_dir.resolve()
        for handler in logging.getLogger().handlers:
            if (
                isinstance(handler, logging.FileHandler)
                and Path(handler.baseFilename).parent == directory
            ):
                return handler
        self._own_handler = logging.FileHandler(self.run_dir / RUN_LOG_FILE, encoding="utf-8")
        self._own_handler.setFormatter(logging.Formatter(_FORMAT))
        return self._own_handler

    def __enter__(self) -> RunLog:
        self._handler = self._file_handler()
        torchrl = logging.getLogger("torchrl")
        # TorchRL's own console handler keeps its warnings and errors on the terminal
        for handler in torchrl.handlers:
            self._restore.append((handler, handler.level))
            handler.setLevel(max(handler.level, logging.WARNING))
        torchrl.addHandler(self._handler)
        mujoco = logging.getLogger(MUJOCO_LOGGER)
        mujoco.addHandler(self._handler)
        mujoco.propagate = False  # not to Hydra's console handler on the root logger
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        for handler, level in self._restore:
            handler.setLevel(level)
        self._restore.clear()
        for name in ("torchrl", MUJOCO_LOGGER):
            logging.getLogger(name).removeHandler(self._handler)
        logging.getLogger(MUJOCO_LOGGER).propagate = True
        if self._own_handler is not None:
            self._own_handler.close()
            self._own_handler = None


@contextmanager
def mujoco_warnings_logged() -> Iterator[None]:
    """MuJoCo's warnings inside the block go to the ``mujoco`` logger, not the terminal.

    For building environments: a warning MuJoCo gives while simulating (an unstable simulation)
    is about the run, and keeps MuJoCo's own handling outside the block.
    """
    try:
        import mujoco
    except ImportError:  # DeepMind Control's and Atari's environments without MuJoCo installed
        yield
        return
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(logging.getLogger(MUJOCO_LOGGER).warning)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
