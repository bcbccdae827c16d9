"""The recipe's loggers: a one-batch run's scalars reach each logger's own files.

``metrics.csv`` is the reference; each logger must hold the same values at ``step = frames``:
TorchRL's CSV files, TensorBoard's event file (read with TensorBoard's own reader) and the
offline W&B run file (read record by record, as ``wandb sync`` would).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
from recipe_train import compose_config, train_in_process

from torchrl_sd.training.run_files import read_metrics

FRAMES = 64


def train_one_batch(run_dir: Path, backend: str) -> dict[str, float]:
    """Train one batch with ``logger=backend``; the logged scalars of its metrics.csv row."""
    cfg = compose_config(
        f"logger={backend}",
        "env=hopper",
        f"algo.frames_per_batch={FRAMES}",
        "algo.minibatch_size=32",
        "algo.epochs=1",
        f"total_frames={FRAMES}",
        "eval.interval_frames=0",
        "progress=false",
        "compile=false",
    )
    train_in_process(cfg, run_dir)
    (row,) = read_metrics(run_dir)
    assert row["frames"] == FRAMES
    scalars = {k: v for k, v in row.items() if v is not None and k not in ("iteration", "frames")}
    assert {"loss_objective", "loss_critic", "ratio_max", "wall_time"} <= scalars.keys()
    return scalars


def assert_logged(logged: dict[str, tuple[int, float]], expected: dict[str, float]) -> None:
    """``logged``: key -> (step, value). Every expected scalar, at step FRAMES, float32-close."""
    missing = expected.keys() - logged.keys()
    assert not missing, f"not in the logger's files: {sorted(missing)}"
    for key, value in expected.items():
        step, logged_value = logged[key]
        assert step == FRAMES, key
        assert logged_value == pytest.approx(value, rel=1e-6, abs=1e-6), key


def test_csv_logger_writes_every_scalar(tmp_path: Path) -> None:
    expected = train_one_batch(tmp_path, "csv")
    logged = {}
    for path in (tmp_path / "logs" / "scalars").glob("*.csv"):
        ((step, value),) = [line.split(",") for line in path.read_text().splitlines()]
        logged[path.stem] = (int(float(step)), float(value))
    assert_logged(logged, expected)


def test_tensorboard_logger_writes_every_scalar(tmp_path: Path) -> None:
    pytest.importorskip("tensorboard", reason="the tensorboard extra (in the test extra)")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    expected = train_one_batch(tmp_path, "tensorboard")
    (events_dir,) = {path.parent for path in tmp_path.rglob("events.out.tfevents.*")}
    events = EventAccumulator(str(events_dir))
    events.Reload()
    logged = {}
    for tag in events.Tags()["scalars"]:
        (event,) = events.Scalars(tag)
        logged[tag] = (event.step, event.value)
    assert_logged(logged, expected)


def wandb_history(run_file: Path) -> list[dict[str, object]]:
    """The history rows of an offline W&B run file.

    The file is a LevelDB-style log: a 7-byte header, then 32 KiB blocks of records, each a
    7-byte header (CRC-32, little-endian length, type: 1 full, 2 first, 3 middle, 4 last)
    and its piece of a serialised ``Record`` protobuf.
    """
    from wandb.proto import wandb_internal_pb2

    data, block, position = run_file.read_bytes(), 32768, 7
    assert data[:4] == b":W&B", data[:7]
    payloads, piece = [], b""
    while position + 7 <= len(data):
        left = block - position % block
        _, length, kind = struct.unpack("<IHB", data[position : position + 7])
        if left < 7 or (length == 0 and kind == 0):  # the block's zero padding
            position += left
            continue
        piece += data[position + 7 : position + 7 + length]
        position += 7 + length
        if kind in (1, 4):
            payloads.append(piece)
            piece = b""
    rows = []
    for payload in payloads:
        record = wandb_internal_pb2.Record()
        record.ParseFromString(payload)
        if record.WhichOneof("record_type") == "history":
            items = record.history.item
            rows.append({i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in items})
    return rows


def test_wandb_offline_logger_writes_every_scalar(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    expected = train_one_batch(tmp_path, "wandb")
    (run_file,) = tmp_path.glob("wandb/offline-run-*/run-*.wandb")
    logged = {}
    for row in wandb_history(run_file):
        for key, value in row.items():
            if not key.startswith("_") and key != "step":
                logged[key] = (row["step"], value)
    assert_logged(logged, expected)
