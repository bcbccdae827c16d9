"""Peak resident memory of training runs: ``recipes/train.py`` in a child process, sampled.

    python benchmarks/bench_memory.py                       # 1M-frame SD-PPO HalfCheetah, SD-PPO Pong
    python benchmarks/bench_memory.py --mujoco-frames 100000 --atari-frames 16384
    python benchmarks/bench_memory.py --override compile=false   # the same without compiling
    python benchmarks/bench_memory.py --smoke               # a few seconds, for CI

Each run is the recipe's own command (``python recipes/train.py ...``, evaluation and checkpoints
as configured) in a fresh process, its run directory a temporary one. The child's resident set
size is read from ``/proc/<pid>/status`` every ``--interval`` seconds; the table gives the peak
(``VmHWM``, the kernel's high-water mark, read at the last sample), the RSS after the first and
the last tenth of the run, and the wall time. Target: under 2 GB for 1M MuJoCo frames.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TARGET_MIB = 2048


@dataclass(frozen=True)
class MemoryRun:
    """One measured run: a name and the recipe's overrides."""

    name: str
    overrides: tuple[str, ...]


def read_status_kib(pid: int) -> dict[str, int]:
    """``VmRSS`` and ``VmHWM`` of ``pid`` in KiB (empty once the process has gone)."""
    values: dict[str, int] = {}
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                key, _, rest = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    values[key] = int(rest.split()[0])
    except (FileNotFoundError, ProcessLookupError):
        pass
    return values


def measure(run: MemoryRun, interval: float) -> dict[str, float]:
    """Run the recipe with ``run.overrides`` and sample its memory until it exits."""
    with tempfile.TemporaryDirectory() as run_dir:
        command = [
            sys.executable,
            str(ROOT / "recipes" / "train.py"),
            *run.overrides,
            "progress=false",
            "resume=false",
            f"hydra.run.dir={run_dir}",
        ]
        started = time.perf_counter()
        child = subprocess.Popen(command, cwd=run_dir, stdout=subprocess.DEVNULL)
        samples: list[tuple[float, int]] = []
        peak_kib = 0
        while child.poll() is None:
            status = read_status_kib(child.pid)
            if status:
                samples.append((time.perf_counter() - started, status["VmRSS"]))
                peak_kib = max(peak_kib, status["VmHWM"])
            time.sleep(interval)
        wall = time.perf_counter() - started
    if child.returncode != 0:
        raise SystemExit(f"{run.name}: {' '.join(command)} exited with {child.returncode}")
    if not samples:
        raise SystemExit(f"{run.name}: the run ended before its memory could be read")
    tenth = wall / 10

    def rss_near(moment: float) -> float:
        return min(samples, key=lambda sample: abs(sample[0] - moment))[1] / 1024

    return {
        "peak_mib": peak_kib / 1024,
        "rss_first_tenth_mib": rss_near(tenth),
        "rss_last_tenth_mib": rss_near(wall - tenth),
        "wall_seconds": wall,
        "samples": len(samples),
    }


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and measure each run."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--mujoco-frames", type=int, default=1_000_000)
    parser.add_argument("--atari-frames", type=int, default=65_536)
    parser.add_argument("--interval", type=float, default=0.5, help="seconds between samples")
    parser.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a recipe override added to every run, e.g. compile=false; repeatable",
    )
    parser.add_argument("--smoke", action="store_true", help="a tiny run that checks it works")
    args = parser.parse_args(argv)

    common = ("algo=sd_ppo", "threads=1", "device=cpu", *args.override)
    runs = [
        MemoryRun(
            f"SD-PPO HalfCheetah-v5, {args.mujoco_frames} frames",
            (*common, "env=halfcheetah", f"total_frames={args.mujoco_frames}"),
        ),
        MemoryRun(
            f"SD-PPO Pong (8 envs), {args.atari_frames} frames",
            (*common, "env=atari", "env.game=Pong", f"total_frames={args.atari_frames}"),
        ),
    ]
    if args.smoke:
        args.interval = 0.1
        runs = [
            MemoryRun(
                "smoke: SD-PPO Hopper-v5, 2 x 256 frames",
                (
                    *common,
                    "env=hopper",
                    "total_frames=512",
                    "algo.frames_per_batch=256",
                    "algo.minibatch_size=64",
                    "eval.interval_frames=0",
                ),
            )
        ]
    sys.path.insert(0, str(HERE))
    from single_file_ppo import machine_info, print_table

    info = machine_info()
    print(f"machine: {info['cpu']}, {info['usable_cpus']} usable CPUs, torch {info['torch']}")
    header = ["run", "peak RSS MiB", "RSS at 10% MiB", "RSS at 90% MiB", "wall s", "under 2 GB"]
    rows = []
    for run in runs:
        result = measure(run, args.interval)
        rows.append(
            [
                run.name,
                f"{result['peak_mib']:.0f}",
                f"{result['rss_first_tenth_mib']:.0f}",
                f"{result['rss_last_tenth_mib']:.0f}",
                f"{result['wall_seconds']:.0f}",
                "yes" if result["peak_mib"] < TARGET_MIB else "no",
            ]
        )
        print(f"  {run.name}: peak {result['peak_mib']:.0f} MiB", file=sys.stderr, flush=True)
    print_table(rows, header)


if __name__ == "__main__":
    main()
