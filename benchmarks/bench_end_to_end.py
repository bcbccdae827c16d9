"""End-to-end frames per second: the recipe's SD-PPO pipeline vs the single-file PyTorch PPO.

    python benchmarks/bench_end_to_end.py                 # 3 settings x 2 implementations x 3
    python benchmarks/bench_end_to_end.py --eager         # and the recipe with compile=false
    python benchmarks/bench_end_to_end.py --smoke         # a few seconds, for CI

For each setting (1 env, minibatch 64; 1 env, minibatch 512, the paper's PPO; 8 envs x 256 steps,
minibatch 512) it trains SD-PPO (delta 1.0) on HalfCheetah-v5 for ``--frames`` frames with

* ``recipe``: the recipe's own ``train`` function (``recipes/train.py``, its configuration composed
  by Hydra from ``conf/`` with ``algo=sd_ppo env=halfcheetah``; metrics file, logger and
  checkpoints included, evaluation off, ``compile=true``, as the default ``auto`` has long
  runs; ``recipe-eager`` with ``compile=false``), with its collector wrapped in a timer so that
  collection and update are measured apart;
* ``single-file``: ``benchmarks/single_file_ppo.py`` with the same hyperparameters, networks,
  environments, frames and gradient steps, and ``--no-clip-action``: the recipe leaves the action
  bounds to the simulator, and HalfCheetah's control cost is computed on the action it is given,
  so CleanRL's ClipAction would change the rewards (it costs a few microseconds a step).

Each run is a fresh Python process with one torch thread; the implementations alternate order
from one repeat to the next, and the table gives medians over ``--repeats``. Collection is the
rollout (policy sampling, simulator steps, normalisation, storage); update is everything else in
an iteration (GAE, buffer, epochs, bookkeeping). Wall time starts at the first reset, after the
environments and networks are built, and includes compiling the loss; ``warm fps`` leaves out the
first two iterations (the compilation and one recompilation).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
SINGLE_FILE = HERE / "single_file_ppo.py"


@dataclass(frozen=True)
class Setting:
    """One benchmark setting: environments, steps per environment per batch, minibatch."""

    name: str
    num_envs: int
    num_steps: int
    minibatch_size: int

    @property
    def frames_per_batch(self) -> int:
        """``N``, the frames of one iteration."""
        return self.num_envs * self.num_steps


SETTINGS: tuple[Setting, ...] = (
    Setting("1 env, mb 64", 1, 2048, 64),
    Setting("1 env, mb 512", 1, 2048, 512),
    Setting("8 envs x 256, mb 512", 8, 256, 512),
)
RECIPES = ("recipe", "recipe-eager")
SMOKE_SETTINGS: tuple[Setting, ...] = (Setting("smoke: 2 envs x 64, mb 64", 2, 64, 64),)


# -- the recipe side (runs in a worker process) ------------------------------------------------


def load_recipe() -> ModuleType:
    """``recipes/train.py`` as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("recipe_train", ROOT / "recipes" / "train.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def recipe_config(
    setting: Setting,
    frames: int,
    *,
    epochs: int | None = None,
    seed: int = 0,
    algo: str = "sd_ppo",
    compile_loss: bool = True,
) -> Any:
    """The recipe's configuration for ``setting``, composed from ``conf/`` by Hydra."""
    from hydra import compose, initialize_config_dir

    overrides = [
        f"algo={algo}",
        "env=halfcheetah",
        f"num_envs={setting.num_envs}",
        f"algo.frames_per_batch={setting.frames_per_batch}",
        f"algo.minibatch_size={setting.minibatch_size}",
        f"total_frames={frames}",
        f"seed={seed}",
        "threads=1",
        "device=cpu",
        "collector=fast",
        "logger=csv",
        "progress=false",
        "resume=false",
        "eval.interval_frames=0",
        f"compile={compile_loss}",
    ]
    if epochs is not None:
        overrides.append(f"algo.epochs={epochs}")
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


class TimedCollector:
    """Wrap a collector and add up the time spent producing its batches."""

    def __init__(self, collector: Any) -> None:
        self.collector = collector
        self.seconds = 0.0

    def __iter__(self) -> Iterator[Any]:
        batches = iter(self.collector)
        while True:
            started = time.perf_counter()
            batch = next(batches, None)
            self.seconds += time.perf_counter() - started
            if batch is None:
                return
            yield batch

    def shutdown(self) -> None:
        """Shut the wrapped collector down."""
        self.collector.shutdown()


def time_recipe(cfg: Any) -> dict[str, Any]:
    """Run the recipe's own ``train`` (in a scratch run directory) with a timed collector."""
    from torchrl_sd.training.run_files import read_metrics

    recipe = load_recipe()
    build = recipe.make_collector
    timed: list[TimedCollector] = []

    def make_timed_collector(*args: Any, **kwargs: Any) -> TimedCollector:
        timed.append(TimedCollector(build(*args, **kwargs)))
        return timed[-1]

    recipe.make_collector = make_timed_collector
    recipe.validate_config(cfg)
    with tempfile.TemporaryDirectory() as run_dir:
        result = recipe.train(cfg, Path(run_dir))
        metrics = recipe.final_summary(Path(run_dir))
        rows = read_metrics(run_dir)
    gradient_steps = sum(int(row["optimizer_steps"]) for row in rows)
    wall = result["wall_time"]
    # after the second iteration: without one-off costs (torch.compile compiles the loss in
    # the first and recompiles it once in the second; first allocations)
    warm_fps = (
        (rows[-1]["frames"] - rows[1]["frames"]) / (rows[-1]["wall_time"] - rows[1]["wall_time"])
        if len(rows) > 2
        else None
    )
    collect = timed[0].seconds
    return {
        "implementation": "recipe" if cfg.compile else "recipe-eager",
        "frames": result["frames"],
        "wall_seconds": wall,
        "fps": result["frames"] / wall,
        "warm_fps": warm_fps,
        "collect_seconds": collect,
        "update_seconds": wall - collect,
        "gradient_steps": gradient_steps,
        "iterations": result["iterations"],
        "final_return": metrics["final_return"],
    }


# -- the driver --------------------------------------------------------------------------------


def run_json(command: list[str]) -> dict[str, Any]:
    """Run ``command``; parse the JSON object on the last line of its output."""
    process = subprocess.run(command, capture_output=True, text=True)
    if process.returncode != 0:
        raise RuntimeError(
            f"{' '.join(command)} failed with exit code {process.returncode}:\n{process.stderr}"
        )
    return json.loads(process.stdout.strip().splitlines()[-1])


def command_for(
    implementation: str, setting: Setting, frames: int, epochs: int | None, seed: int
) -> list[str]:
    """The command line that runs one implementation once."""
    if implementation == "single-file":
        command = [
            sys.executable,
            str(SINGLE_FILE),
            f"--num-envs={setting.num_envs}",
            f"--num-steps={setting.num_steps}",
            f"--minibatch-size={setting.minibatch_size}",
            f"--total-frames={frames}",
            "--delta=1.0",
            "--no-clip-action",
            f"--seed={seed}",
            "--threads=1",
        ]
        return command + ([f"--epochs={epochs}"] if epochs is not None else [])
    command = [
        sys.executable,
        str(Path(__file__).resolve()),
        f"--worker={implementation}",
        f"--worker-setting={json.dumps(setting.__dict__)}",
        f"--frames={frames}",
        f"--seed={seed}",
    ]
    return command + ([f"--epochs={epochs}"] if epochs is not None else [])


def median(values: list[float]) -> float:
    """The median (of one value: that value)."""
    return statistics.median(values)


def run_benchmark(
    settings: tuple[Setting, ...],
    implementations: list[str],
    *,
    frames: int,
    repeats: int,
    epochs: int | None,
    seed: int,
) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Every setting, every implementation, ``repeats`` times, alternating the order."""
    results: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for setting in settings:
        for repeat in range(repeats):
            shift = repeat % len(implementations)
            for implementation in implementations[shift:] + implementations[:shift]:
                result = run_json(command_for(implementation, setting, frames, epochs, seed))
                results.setdefault((setting.name, implementation), []).append(result)
                print(
                    f"  [{setting.name}] {implementation:<11} repeat {repeat + 1}/{repeats}: "
                    f"{result['fps']:.0f} frames/s",
                    file=sys.stderr,
                    flush=True,
                )
    return results


def report(
    settings: tuple[Setting, ...],
    implementations: list[str],
    results: dict[tuple[str, str], list[dict[str, Any]]],
) -> None:
    """The per-implementation table and the ratio table."""
    # imported here, not at the top: the recipe's worker processes run this file too
    sys.path.insert(0, str(HERE))
    from single_file_ppo import print_table

    rows = []
    medians: dict[tuple[str, str], dict[str, float]] = {}
    for setting in settings:
        for implementation in implementations:
            runs = results[(setting.name, implementation)]
            fps = [r["fps"] for r in runs]
            m = {
                key: median([r[key] for r in runs])
                for key in ("fps", "collect_seconds", "update_seconds", "wall_seconds")
            }
            warm = [r["warm_fps"] for r in runs if r.get("warm_fps") is not None]
            medians[(setting.name, implementation)] = m
            spread = (max(fps) - min(fps)) / m["fps"] if len(fps) > 1 else 0.0
            steps = runs[0].get("gradient_steps")
            final = [r["final_return"] for r in runs if r.get("final_return") is not None]
            rows.append(
                [
                    setting.name,
                    implementation,
                    f"{m['fps']:.0f}",
                    f"{median(warm):.0f}" if warm else "-",
                    f"{100 * spread:.0f}%",
                    f"{m['collect_seconds']:.2f}",
                    f"{m['update_seconds']:.2f}",
                    f"{runs[0]['frames'] / m['collect_seconds']:.0f}",
                    "-" if steps is None else str(steps),
                    f"{median(final):.1f}" if final else "-",
                ]
            )
    print_table(
        rows,
        [
            "setting",
            "implementation",
            "fps",
            "warm fps",
            "fps spread",
            "collect s",
            "update s",
            "collect fps",
            "grad steps",
            "final return",
        ],
    )
    print()
    print("ratios of medians (recipe / single-file; above 1: the recipe is faster)")
    ratio_rows = []
    for setting in settings:
        base = medians[(setting.name, "single-file")]
        for implementation in implementations:
            if implementation == "single-file":
                continue
            mine = medians[(setting.name, implementation)]
            ratio_rows.append(
                [
                    setting.name,
                    implementation,
                    f"{mine['fps'] / base['fps']:.2f}",
                    f"{base['collect_seconds'] / mine['collect_seconds']:.2f}",
                    f"{base['update_seconds'] / mine['update_seconds']:.2f}",
                ]
            )
    print_table(
        ratio_rows,
        ["setting", "implementation", "fps ratio", "collect speed ratio", "update speed ratio"],
    )


def print_machine() -> None:
    """The CPU, the cores and the library versions."""
    sys.path.insert(0, str(HERE))
    from single_file_ppo import machine_info

    info = machine_info()
    print(
        f"machine: {info['cpu']}, {info['usable_cpus']} usable of {info['logical_cpus']} logical "
        f"CPUs, load average {info['load_average']}; python {info['python']}, "
        f"torch {info['torch']}, gymnasium {info['gymnasium']}, numpy {info['numpy']}"
    )


def main(argv: list[str] | None = None) -> None:
    """Parse the command line; run a worker or the whole benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--frames", type=int, default=20480, help="frames per run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=None, help="override K (default: 10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--settings",
        default=None,
        help="comma-separated indices into the settings (0, 1, 2); default all",
    )
    parser.add_argument("--smoke", action="store_true", help="a tiny run that checks it works")
    parser.add_argument(
        "--eager",
        action="store_true",
        help="also time the recipe with compile=false (no torch.compile of the loss)",
    )
    parser.add_argument("--worker", choices=RECIPES, help=argparse.SUPPRESS)
    parser.add_argument("--worker-setting", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        setting = Setting(**json.loads(args.worker_setting))
        cfg = recipe_config(
            setting,
            args.frames,
            epochs=args.epochs,
            seed=args.seed,
            compile_loss=args.worker == "recipe",
        )
        print(json.dumps(time_recipe(cfg)))
        return

    settings = SETTINGS
    if args.smoke:
        settings, args.frames, args.repeats, args.epochs = SMOKE_SETTINGS, 256, 1, 2
    elif args.settings is not None:
        settings = tuple(SETTINGS[int(i)] for i in args.settings.split(","))
    implementations = ["recipe", *(["recipe-eager"] if args.eager else []), "single-file"]
    print_machine()
    print(
        f"SD-PPO (delta 1.0) on HalfCheetah-v5, {args.frames} frames per run, "
        f"{args.epochs or 10} epochs, 1 torch thread, median of {args.repeats}"
    )
    results = run_benchmark(
        settings,
        implementations,
        frames=args.frames,
        repeats=args.repeats,
        epochs=args.epochs,
        seed=args.seed,
    )
    print()
    report(settings, implementations, results)


if __name__ == "__main__":
    main()
