"""scripts/run_queue.sh: runs a queue, archives each finished run, skips it the next time."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from recipe_helpers import TIMEOUT_S, tiny

from torchrl_sd.report.runs import load_run
from torchrl_sd.training.validation import validate_config

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "run_queue.sh"
#: The ALGO of a queue line that runs benchmarks/single_file_ppo.py.
SINGLE_FILE = "single_file_ppo"
_spec = importlib.util.spec_from_file_location(
    SINGLE_FILE, ROOT / "benchmarks" / "single_file_ppo.py"
)
single_file_ppo = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(single_file_ppo)


def run_queue(queue: Path, runs: Path, records: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    return subprocess.run(
        ["bash", str(SCRIPT), str(queue), str(ROOT), str(runs), str(records), "1"],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env=env,
    )


def test_a_queue_runs_archives_and_skips_what_is_done(tmp_path: Path) -> None:
    queue = tmp_path / "queue.txt"
    overrides = " ".join([*tiny(), "compile=false", "algo.epochs=1"])
    queue.write_text(f"# seed env algo overrides\n0 hopper ppo {overrides}\n\n")
    runs, records = tmp_path / "runs", tmp_path / "records"
    result = run_queue(queue, runs, records)
    assert result.returncode == 0, result.stderr
    run_dir = runs / "hopper" / "ppo" / "seed_0"
    assert (run_dir / "summary.json").exists()
    record = records / "hopper" / "ppo" / "seed_0.run.json.gz"
    run = load_run(record)
    assert (run.status, run.algo, run.env, run.seed) == ("completed", "ppo", "Hopper-v5", 0)
    done = (runs / "done.txt").read_text().splitlines()
    assert len(done) == 1 and " rc=0 hopper ppo seed=0 " in done[0]

    assert run_queue(queue, runs, records).returncode == 0  # a finished run is skipped
    assert (runs / "done.txt").read_text().splitlines() == done
    # and so is one whose record alone is there (the sweep goes on on a new machine)
    shutil.rmtree(run_dir)
    assert run_queue(queue, runs, records).returncode == 0
    assert (runs / "done.txt").read_text().splitlines() == done and not run_dir.exists()
    # after STOP nothing new starts
    queue.write_text(f"0 hopper ppo {overrides}\n1 hopper ppo {overrides}\n")
    (runs / "STOP").touch()
    assert run_queue(queue, runs, records).returncode == 0
    assert (runs / "done.txt").read_text().splitlines() == done
    assert not (runs / "hopper" / "ppo" / "seed_1").exists()


def test_a_single_file_ppo_line_runs_the_single_file_baseline(tmp_path: Path) -> None:
    queue = tmp_path / "queue.txt"
    arguments = "--env-id InvertedPendulum-v5 --num-steps 64 --minibatch-size 32 --epochs 1"
    queue.write_text(f"3 inverted_pendulum single_file_ppo {arguments} --total-frames 768\n")
    runs, records = tmp_path / "runs", tmp_path / "records"
    result = run_queue(queue, runs, records)
    assert result.returncode == 0, result.stderr
    record = records / "inverted_pendulum" / "single_file_ppo" / "seed_3.run.json.gz"
    run = load_run(record)
    assert (run.status, run.algo, run.env, run.seed) == (
        "completed",
        "single_file_ppo",
        "InvertedPendulum-v5",
        3,
    )
    assert run.metrics["frames"][-1] == 768


def test_a_missing_queue_is_refused(tmp_path: Path) -> None:
    result = run_queue(tmp_path / "nope.txt", tmp_path / "runs", tmp_path / "records")
    assert result.returncode == 2 and "nope.txt does not exist" in result.stderr


CARRY = ROOT / "scripts" / "carry_runs.sh"


def fake_run(path: Path, *, finished: bool, checkpoint: bool = True) -> None:
    (path / ".hydra").mkdir(parents=True)
    (path / ".hydra" / "config.yaml").write_text("algo: {name: ppo}\n")
    (path / "config.yaml").write_text(f"seed: {path.name}\n")
    (path / "metrics.csv").write_text("iteration,frames\n0,2048\n")
    (path / "train.log").write_text("a log that need not travel\n")
    if checkpoint:
        (path / "checkpoints").mkdir()
        (path / "checkpoints" / "last.pt").write_bytes(bytes(range(256)))
    if finished:
        (path / "summary.json").write_text('{"status": "completed"}')


def test_carry_packs_unfinished_runs_and_unpacks_them_as_they_were(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    fake_run(runs / "hopper" / "ppo" / "seed_0", finished=True)
    fake_run(runs / "hopper" / "ppo" / "seed_1", finished=False)
    fake_run(runs / "hopper" / "sd_ppo" / "seed_0", finished=False, checkpoint=False)
    archive = tmp_path / "carry" / "in_progress.tar.gz"
    packed = subprocess.run(
        ["bash", str(CARRY), "pack", str(runs), str(archive)], capture_output=True, text=True
    )
    assert packed.returncode == 0, packed.stderr
    assert packed.stdout.splitlines() == ["carry_runs: packed hopper/ppo/seed_1"]

    elsewhere = tmp_path / "new_machine"
    unpacked = subprocess.run(
        ["bash", str(CARRY), "unpack", str(archive), str(elsewhere)], capture_output=True, text=True
    )
    assert unpacked.returncode == 0, unpacked.stderr
    assert "unpacked hopper/ppo/seed_1" in unpacked.stdout
    files = sorted(str(p.relative_to(elsewhere)) for p in elsewhere.rglob("*") if p.is_file())
    run = "hopper/ppo/seed_1"
    names = [".hydra/config.yaml", "checkpoints/last.pt", "config.yaml", "metrics.csv"]
    assert files == [f"{run}/{name}" for name in names]
    for name in names:
        assert (elsewhere / run / name).read_bytes() == (runs / run / name).read_bytes()

    (runs / run / "summary.json").write_text("{}")  # now every run is finished or never saved
    nothing = subprocess.run(
        ["bash", str(CARRY), "pack", str(runs), str(archive)], capture_output=True, text=True
    )
    assert nothing.returncode == 0 and "no unfinished run" in nothing.stdout
    assert not archive.exists()


QUEUES = sorted((ROOT / "docs" / "results").glob("*/queue*.txt"))


def queue_lines(queue: Path) -> list[list[str]]:
    lines = (line.split() for line in queue.read_text().splitlines())
    return [words for words in lines if words and not words[0].startswith("#")]


@pytest.mark.parametrize("queue", QUEUES, ids=lambda path: f"{path.parent.name}/{path.name}")
def test_every_line_of_a_committed_queue_is_a_valid_run(queue: Path) -> None:
    # a typo in a queue line would otherwise surface hours into a sweep, when its turn comes
    runs = queue_lines(queue)
    assert runs, f"{queue} has no runs"
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        for seed, env, algo, *overrides in runs:
            if algo == SINGLE_FILE:
                args = single_file_ppo.parse_args([*overrides, "--seed", seed])
                assert args.env_id == compose("config", overrides=[f"env={env}"]).env.name
                continue
            cfg = compose(
                "config", overrides=[f"seed={seed}", f"env={env}", f"algo={algo}", *overrides]
            )
            validate_config(cfg)
            assert cfg.algo.name == algo
    keys = [tuple(words[:3]) for words in runs]
    repeated = {key for key in keys if keys.count(key) > 1}
    assert not repeated, f"{queue}: run directories shared by two lines: {sorted(repeated)}"
