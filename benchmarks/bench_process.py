"""Whole processes: the recipe's command line with its defaults vs the single-file PPO.

    python benchmarks/bench_process.py                         # 102,400 frames, warm and cold cache
    python benchmarks/bench_process.py --frames 1000000 --cache warm --repeats 1
    python benchmarks/bench_process.py --smoke                 # seconds, for CI (compile=false)

What a user waits for: ``python recipes/train.py env=halfcheetah algo=sd_ppo`` (1 env, 2,048
frames a batch, minibatch 512, 10 epochs, ``compile=auto``, evaluation on, checkpoints, the CSV
logger, as configured in ``conf/``; ``auto`` compiles from 2,500 planned minibatch steps on, so the
102,400-frame runs train eagerly and the 1M-frame one compiles) against ``benchmarks/single_file_ppo.py`` with the same
settings and ``--delta 1.0 --no-clip-action`` (see ``bench_end_to_end.py``), each a fresh Python
process timed from its start to its exit: imports, building, compiling and the final summary
included. Runs alternate, one torch thread each; the table gives medians and the ratio of median
wall times (above 1: the recipe is faster).

Torch's compile cache (``TORCHINDUCTOR_CACHE_DIR``) is ``warm`` (one shared directory, filled by an
untimed recipe run first, as on a machine that has run the recipe before or a sweep that shares
the directory) or ``cold`` (an empty directory for every run, as on a new machine or a cluster job
with a private ``/tmp``). The single-file PPO compiles nothing, so only the recipe sees the cache.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent


def recipe_command(
    frames: int, seed: int, run_dir: Path, evaluation: bool, extra: list[str]
) -> list[str]:
    """The recipe's command line: its defaults, the frames, a scratch run directory."""
    command = [
        sys.executable,
        str(ROOT / "recipes" / "train.py"),
        "env=halfcheetah",
        "algo=sd_ppo",
        f"total_frames={frames}",
        f"seed={seed}",
        "progress=false",
        f"hydra.run.dir={run_dir}",
    ]
    return command + ([] if evaluation else ["eval.interval_frames=0"]) + extra


def single_file_command(frames: int, seed: int) -> list[str]:
    """The single-file PPO with the recipe's settings."""
    return [
        sys.executable,
        str(HERE / "single_file_ppo.py"),
        "--num-envs=1",
        "--num-steps=2048",
        "--minibatch-size=512",
        f"--total-frames={frames}",
        "--delta=1.0",
        "--no-clip-action",
        f"--seed={seed}",
        "--threads=1",
    ]


def timed(command: list[str], env: dict[str, str]) -> float:
    """Wall seconds of ``command`` from its start to its exit."""
    started = time.perf_counter()
    process = subprocess.run(command, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    if process.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{process.stderr[-3000:]}")
    return seconds


def final_return(run_dir: Path) -> float | None:
    """The recipe's final return from its ``summary.json``."""
    summary = run_dir / "summary.json"
    if not summary.exists():
        return None
    value = json.loads(summary.read_text()).get("final_return")
    return None if value is None else float(value)


def run(args: argparse.Namespace) -> dict[str, list[float]]:
    """Every (cache, implementation) ``args.repeats`` times, alternating the order."""
    base_env = {**os.environ, "OMP_NUM_THREADS": "1"}
    walls: dict[str, list[float]] = {}
    returns: list[float] = []
    with tempfile.TemporaryDirectory() as scratch:
        scratch_dir = Path(scratch)
        shared_cache = scratch_dir / "cache-shared"
        for cache in args.cache:
            if cache == "warm":
                warm_env = {**base_env, "TORCHINDUCTOR_CACHE_DIR": str(shared_cache)}
                timed(
                    recipe_command(
                        min(args.frames, 4096),
                        args.seed,
                        scratch_dir / "fill",
                        args.evaluation,
                        args.recipe_overrides,
                    ),
                    warm_env,
                )
            for repeat in range(args.repeats):
                order = ["recipe", "single-file"]
                if repeat % 2:
                    order.reverse()
                for implementation in order:
                    key = f"{implementation} ({cache} cache)"
                    if implementation == "single-file":
                        seconds = timed(single_file_command(args.frames, args.seed), base_env)
                    else:
                        cache_dir = (
                            shared_cache
                            if cache == "warm"
                            else scratch_dir / f"cache-cold-{repeat}"
                        )
                        run_dir = scratch_dir / f"run-{cache}-{repeat}"
                        env = {**base_env, "TORCHINDUCTOR_CACHE_DIR": str(cache_dir)}
                        command = recipe_command(
                            args.frames, args.seed, run_dir, args.evaluation, args.recipe_overrides
                        )
                        seconds = timed(command, env)
                        value = final_return(run_dir)
                        if value is not None:
                            returns.append(value)
                    walls.setdefault(key, []).append(seconds)
                    print(
                        f"  {key:<28} repeat {repeat + 1}/{args.repeats}: {seconds:.1f} s",
                        file=sys.stderr,
                        flush=True,
                    )
    if returns:
        walls["recipe final return"] = returns
    return walls


def report(walls: dict[str, list[float]], caches: list[str]) -> None:
    """Medians and ratios."""
    sys.path.insert(0, str(HERE))
    from single_file_ppo import print_table

    rows = [
        [key, str(len(values)), f"{statistics.median(values):.1f}", f"{min(values):.1f}"]
        for key, values in walls.items()
        if key != "recipe final return"
    ]
    print_table(rows, ["process", "runs", "median wall s", "least wall s"])
    print()
    ratio_rows = []
    for cache in caches:
        recipe = statistics.median(walls[f"recipe ({cache} cache)"])
        single = statistics.median(walls[f"single-file ({cache} cache)"])
        ratio_rows.append([cache, f"{single / recipe:.2f}"])
    print("ratio of median wall times, single-file / recipe (above 1: the recipe is faster)")
    print_table(ratio_rows, ["compile cache", "ratio"])
    if "recipe final return" in walls:
        values = ", ".join(f"{v:.1f}" for v in walls["recipe final return"])
        print(f"\nrecipe final returns (summary.json): {values}")


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--frames", type=int, default=102400)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--cache", choices=("warm", "cold"), action="append", help="default: warm, then cold"
    )
    parser.add_argument(
        "--no-evaluation",
        dest="evaluation",
        action="store_false",
        help="the recipe with eval.interval_frames=0",
    )
    parser.add_argument("--smoke", action="store_true", help="a tiny run that checks it works")
    args = parser.parse_args(argv)
    args.cache = args.cache or ["warm", "cold"]
    args.recipe_overrides = []
    if args.smoke:
        # checks that it runs, not what it measures: nothing to compile, no cache to fill
        args.frames, args.repeats, args.cache = 2048, 1, ["cold"]
        args.recipe_overrides = ["compile=false"]
    sys.path.insert(0, str(HERE))
    from bench_end_to_end import print_machine

    print_machine()
    print(
        f"SD-PPO on HalfCheetah-v5, whole processes, {args.frames} frames, "
        f"evaluation {'on' if args.evaluation else 'off'}, median of {args.repeats}"
    )
    walls = run(args)
    print()
    report(walls, args.cache)


if __name__ == "__main__":
    main()
