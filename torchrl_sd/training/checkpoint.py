"""The checkpoint of a training run: loadable without running code, checked before it is used.

``checkpoints/last.pt`` is a ``torch.save`` file that :func:`torch.load` reads with
``weights_only=True``: tensors, numbers, strings, bytes and plain containers, no pickled objects.
Unpickling an arbitrary object can run code, and run directories are shared, downloaded and
copied between accounts; a file holding anything else is refused before any of it is used.

Besides the training state it records:

* ``format``: :data:`CHECKPOINT_FORMAT`; a file without it (from an older version of the recipe,
  whose environment state was pickled) is refused, never unpickled;
* ``identity``: what makes the run this run (:func:`run_identity`): the algorithm, the env, the
  seed and the configuration fields that change the result, with their hash;
* ``metrics_sha256``: the hash of ``metrics.csv`` up to the checkpoint's iteration, so a resumed
  run continues the rows the checkpoint was written after, not others;
* ``checksum``: the SHA-256 of everything else (:func:`state_checksum`); a changed byte of a
  weight, of the optimizer state or of the environment state is refused.
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
from collections import deque
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_sd.training.run_files import RunDirError, atomic_write_bytes

CHECKPOINT_FORMAT = "torchrl_sd.checkpoint.v2"

#: Configuration fields that do not change what a run computes (output, speed, bookkeeping):
#: left out of the identity, so a resume may change them. Every other field is part of it.
NON_RESULT_FIELDS: tuple[str, ...] = (
    "progress",
    "threads",
    "resume",
    "compile",
    "device",
    "collector",
    "dropout_mask",
    "logger",
    "checkpoint",
)


# -- environment state: NumPy arrays <-> tensors ---------------------------------------------------


def arrays_to_tensors(state: Any) -> Any:
    """``state`` with every NumPy array as a tensor (the same bits), NumPy scalars as numbers.

    Plain containers (dict with string keys, list, tuple; a deque becomes a list) are walked;
    anything else but ``None``, bools, numbers, strings and bytes raises ``TypeError``: it
    could not be loaded with ``weights_only=True``.
    """
    if isinstance(state, np.ndarray):
        return torch.from_numpy(np.array(state, copy=True))
    if isinstance(state, np.generic):
        return state.item()
    if state is None or isinstance(state, (bool, int, float, str, bytes)):
        return state
    if isinstance(state, Mapping):
        if not all(isinstance(key, str) for key in state):
            raise TypeError(f"state dictionary keys must be strings, got {list(state)!r}")
        return {key: arrays_to_tensors(value) for key, value in state.items()}
    if isinstance(state, (list, deque)):
        return [arrays_to_tensors(value) for value in state]
    if isinstance(state, tuple):
        return tuple(arrays_to_tensors(value) for value in state)
    raise TypeError(f"{type(state).__qualname__} cannot be saved in a checkpoint as plain data")


def tensors_to_arrays(state: Any) -> Any:
    """The inverse of :func:`arrays_to_tensors`: every tensor back to a NumPy array."""
    if isinstance(state, torch.Tensor):
        return state.numpy().copy()
    if isinstance(state, dict):
        return {key: tensors_to_arrays(value) for key, value in state.items()}
    if isinstance(state, list):
        return [tensors_to_arrays(value) for value in state]
    if isinstance(state, tuple):
        return tuple(tensors_to_arrays(value) for value in state)
    return state


# -- identity and checksum ------------------------------------------------------------------------


def run_identity(config: Mapping[str, Any]) -> dict[str, Any]:
    """What identifies a run: algorithm, env, seed, and its result-changing fields and their hash.

    Args:
        config: the resolved configuration as plain containers
            (``OmegaConf.to_container(cfg, resolve=True)``).
    """
    fields = {key: value for key, value in config.items() if key not in NON_RESULT_FIELDS}
    canonical = json.dumps(fields, sort_keys=True, separators=(",", ":"), default=str)
    return {
        "algo": config["algo"]["name"],
        "env": config["env"]["name"],
        "seed": config["seed"],
        "config_sha256": hashlib.sha256(canonical.encode()).hexdigest(),
        "config": fields,
    }


def _flatten(prefix: str, value: Any) -> Iterator[tuple[str, Any]]:
    if isinstance(value, Mapping):
        for key, item in value.items():
            yield from _flatten(f"{prefix}.{key}" if prefix else str(key), item)
    else:
        yield prefix, value


def identity_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """``key: saved -> current`` for each configuration field that differs, dotted keys."""
    old, new = dict(_flatten("", saved["config"])), dict(_flatten("", current["config"]))
    return [
        f"{key}: {old.get(key, '<unset>')!r} -> {new.get(key, '<unset>')!r}"
        for key in sorted(old.keys() | new.keys())
        if old.get(key, "<unset>") != new.get(key, "<unset>")
    ]


def _feed(digest: Any, value: Any) -> None:
    """Hash ``value`` with its type and structure, so that no two states share a byte stream."""
    if isinstance(value, torch.Tensor):
        tensor = value.detach().cpu().contiguous()
        digest.update(f"T{tensor.dtype}{tuple(tensor.shape)}".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, Mapping):
        digest.update(f"D{len(value)}".encode())
        for key, item in value.items():
            _feed(digest, key)
            _feed(digest, item)
    elif isinstance(value, (list, tuple)):
        digest.update(f"{'L' if isinstance(value, list) else 'U'}{len(value)}".encode())
        for item in value:
            _feed(digest, item)
    elif isinstance(value, bytes):
        digest.update(b"B%d:" % len(value) + value)
    elif isinstance(value, str):
        encoded = value.encode()
        digest.update(b"S%d:" % len(encoded) + encoded)
    elif isinstance(value, float):
        digest.update(b"F" + struct.pack("<d", value))
    elif value is None or isinstance(value, (bool, int)):
        digest.update(f"{type(value).__name__}{value}".encode())
    else:
        raise TypeError(f"{type(value).__qualname__} has no checksum")


def state_checksum(state: Mapping[str, Any]) -> str:
    """SHA-256 of ``state`` without its ``checksum`` entry: every tensor's bytes, every value."""
    digest = hashlib.sha256()
    _feed(digest, {key: value for key, value in state.items() if key != "checksum"})
    return digest.hexdigest()


# -- save and load -------------------------------------------------------------------------------


def save_checkpoint(state: Mapping[str, Any], path: str | Path) -> None:
    """Write ``state`` (plain data and tensors) with its format tag and checksum, atomically."""
    full = {"format": CHECKPOINT_FORMAT, **state}
    full["checksum"] = state_checksum(full)
    buffer = io.BytesIO()
    torch.save(full, buffer)
    atomic_write_bytes(Path(path), buffer.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True`` and check its format and checksum.

    Raises:
        RunDirError: one line saying what is wrong and how to go on: a file that is not a
            checkpoint or holds objects that are not plain data (never unpickled), one of an
            older format, or one whose bytes changed after it was written.
    """
    path = Path(path)
    restart = "delete the run directory, or start it afresh with resume=false"
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except OSError:
        raise
    except Exception as error:
        first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise RunDirError(
            f"{path} is not a checkpoint that loads as plain data ({first_line[:200]}); it was "
            f"not unpickled. Restore it from a copy you trust, or {restart}."
        ) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise RunDirError(
            f"{path} is a checkpoint of an older format (its environment state is pickled, "
            "and unpickling can run code), so it is not loaded. Resume it with the version of "
            f"torchrl_sd that wrote it, or {restart}."
        )
    if state.get("checksum") != state_checksum(state):
        raise RunDirError(
            f"{path} changed after it was written (its checksum does not match its content). "
            f"Restore it from a copy you trust, or {restart}."
        )
    return state
