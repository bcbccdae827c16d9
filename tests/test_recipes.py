"""End-to-end runs of ``recipes/train.py``: every algorithm, the three env families, sweeps,
failures inside a sweep, configuration errors and determinism.

Each test runs the recipe as a subprocess in its own ``tmp_path`` (where ``runs/`` and
``multirun/`` land), on one batch of 2048 frames, so the whole file stays within a few minutes on
a two-core machine.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from recipe_helpers import (
    ALGOS,
    TRPO_ALGOS,
    check_completed_run,
    describe,
    files_under,
    finish,
    number,
    read_config,
    read_csv,
    read_summary,
    run_dirs,
    run_recipe,
    start_recipe,
    stderr_lines,
    tiny,
)

from torchrl_sd.training.checkpoint import load_checkpoint

# -- 1. every algorithm on Hopper ----------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_every_algo_trains_one_batch_on_hopper(tmp_path: Path, algo: str) -> None:
    result = run_recipe(tmp_path, f"algo={algo}", "env=hopper", "algo.epochs=2", *tiny())
    assert result.returncode == 0, describe(result)
    assert run_dirs(tmp_path / "runs") == [tmp_path / "runs" / "Hopper-v5" / algo / "seed_0"]
    # TRPO's batch on MuJoCo is the release's 1024 frames: 2048 frames are two iterations.
    check_completed_run(
        tmp_path / "runs" / "Hopper-v5" / algo / "seed_0",
        algo=algo,
        env_name="Hopper-v5",
        frames_per_batch=1024 if algo in TRPO_ALGOS else 2048,
    )


# -- 2. DeepMind Control, Atari, evaluation ------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "env_name", "slug"),
    [
        (("env=walker_walk", "algo.epochs=1"), "walker-walk", "walker-walk"),
        (
            ("env=atari", "env.game=Pong", "num_envs=8", "algo.epochs=1"),
            "ALE/Pong-v5",
            "ALE_Pong-v5",
        ),
    ],
    ids=["dmc_walker_walk", "atari_pong"],
)
def test_sd_ppo_trains_one_batch_on_dmc_and_atari(
    tmp_path: Path, overrides: tuple[str, ...], env_name: str, slug: str
) -> None:
    result = run_recipe(tmp_path, "algo=sd_ppo", *overrides, *tiny())
    assert result.returncode == 0, describe(result)
    run_dir = tmp_path / "runs" / slug / "sd_ppo" / "seed_0"
    assert run_dirs(tmp_path / "runs") == [run_dir]
    check_completed_run(run_dir, algo="sd_ppo", env_name=env_name)


def test_evaluation_writes_a_finite_eval_return(tmp_path: Path) -> None:
    result = run_recipe(
        tmp_path,
        "algo=sd_ppo",
        "env=hopper",
        "algo.epochs=1",
        "total_frames=2048",
        "progress=false",
        "checkpoint.interval_iterations=1",
        "eval.interval_frames=2048",
        "eval.episodes=1",
        "eval.max_steps=50",
    )
    assert result.returncode == 0, describe(result)
    run_dir = tmp_path / "runs" / "Hopper-v5" / "sd_ppo" / "seed_0"
    rows = check_completed_run(run_dir, algo="sd_ppo", env_name="Hopper-v5")
    eval_return = number(rows[-1], "eval_return")
    assert read_summary(run_dir)["final_eval_return"] == pytest.approx(eval_return)


# -- 3. a two-seed sweep through each parallel launcher ------------------------------------------


@pytest.mark.parametrize(
    "launcher",
    [
        ("hydra/launcher=joblib", "hydra.launcher.n_jobs=2"),
        ("hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10"),
    ],
    ids=["joblib", "submitit_local"],
)
def test_two_seed_sweep(tmp_path: Path, launcher: tuple[str, ...]) -> None:
    result = run_recipe(
        tmp_path, "-m", "seed=0,1", "algo=sd_ppo", "env=hopper", "algo.epochs=1", *tiny(), *launcher
    )
    assert result.returncode == 0, describe(result)
    sweep_dir = tmp_path / "multirun"
    jobs = run_dirs(sweep_dir)
    assert len(jobs) == 2, (jobs, describe(result))
    seeds = []
    for job in jobs:
        assert job.parent == sweep_dir, f"{job} is not one level below the sweep dir"
        seed = read_config(job)["seed"]
        seeds.append(seed)
        check_completed_run(job, algo="sd_ppo", env_name="Hopper-v5", seed=seed)
    assert sorted(seeds) == [0, 1]
    first, second = (read_csv(job)[1][0] for job in jobs)
    assert first["loss_critic"] != second["loss_critic"], "the seeds gave the same run"
    if "submitit" in launcher[0]:
        assert (sweep_dir / ".submitit").is_dir()


# -- 4. a job that fails does not stop the sweep -------------------------------------------------


@pytest.mark.parametrize(
    ("failing", "named"),
    [
        # caught by validate_config: the recipe reports a config error before training
        ("env.name=NoSuchEnv-v5,Hopper-v5", "NoSuchEnv-v5"),
        # passes validation, raises when the optimizer is built
        ("algo.adam_eps=-1,1e-5", "adam_eps=-1"),
    ],
    ids=["config_error", "runtime_error"],
)
def test_failing_job_does_not_stop_the_sweep(tmp_path: Path, failing: str, named: str) -> None:
    # The failing value comes first: the basic launcher runs the jobs in order.
    result = run_recipe(
        tmp_path, "-m", "algo=sd_ppo", "env=hopper", "algo.epochs=1", *tiny(), failing
    )
    jobs = run_dirs(tmp_path / "multirun")
    completed = [
        job
        for job in jobs
        if (job / "summary.json").exists() and read_summary(job)["status"] == "completed"
    ]
    assert len(completed) == 1, f"the other job did not complete: {jobs}" + describe(result)
    check_completed_run(completed[0], algo="sd_ppo", env_name="Hopper-v5")
    # The failed job is marked failed, or left no directory at all (a configuration error).
    for job in set(jobs) - set(completed):
        summary = read_summary(job)
        assert summary["status"] == "failed", summary
        assert summary["error"], summary
    # The sweep as a whole reports the failure, naming the job or the value.
    assert result.returncode != 0, describe(result)
    assert named in result.stderr, describe(result)


# -- 5. a bad configuration: one line on stderr naming the value, no run directory ---------------

BAD_CONFIGS = [
    (("algo.dropout.delta=0",), r"algo\.dropout\.delta\b.*\b0\b"),
    (("algo.dropout.delta=-1",), r"algo\.dropout\.delta\b.*-1\b"),
    (("algo.minibatch_size=500",), r"algo\.minibatch_size\b.*\b500\b.*\b2048\b"),
    (("total_frames=1000",), r"total_frames\b.*\b1000\b"),
    (("compile=maybe",), r"compile\b.*'maybe'"),
    (("env.name=NoSuchEnv-v5",), r"env\.name\b.*NoSuchEnv-v5"),
    (("env=atari", "env.game=NoSuchGame"), r"env\.(name|game)\b.*NoSuchGame"),
    (("device=tpu",), r"device\b.*\btpu\b"),
    (("algo.dropout.side=middle",), r"algo\.dropout\.side\b.*\bmiddle\b"),
    (("algo.dropout.on_empty=x",), r"algo\.dropout\.on_empty\b.*\bx\b"),
    # not validated today: a traceback from torch.manual_seed and a failed run dir
    (("seed=abc",), r"seed\b.*\babc\b"),
]


@pytest.mark.parametrize(
    ("overrides", "pattern"), BAD_CONFIGS, ids=[" ".join(o) for o, _ in BAD_CONFIGS]
)
def test_bad_config_is_one_error_line_and_no_run_dir(
    tmp_path: Path, overrides: tuple[str, ...], pattern: str
) -> None:
    result = run_recipe(tmp_path, *overrides, "progress=false")
    assert result.returncode == 2, describe(result)
    lines = stderr_lines(result)
    assert len(lines) == 1, describe(result)
    assert re.match(r"error: " + pattern, lines[0]), lines[0]
    # Hydra created the run directory on startup; the recipe removed it again.
    assert run_dirs(tmp_path) == [], describe(result)
    assert files_under(tmp_path) == [], describe(result)


@pytest.mark.parametrize(
    ("override", "pattern"),
    [("algo=nope", r"'algo/nope'"), ("algo.detla=1", r"'algo\.detla'")],
    ids=["unknown_group_option", "unknown_key"],
)
def test_hydra_rejects_unknown_option_or_key(tmp_path: Path, override: str, pattern: str) -> None:
    result = run_recipe(tmp_path, override, "progress=false")
    assert result.returncode != 0, describe(result)
    assert re.search(pattern, result.stderr), describe(result)
    assert "Traceback" not in result.stderr, describe(result)
    assert files_under(tmp_path) == [], describe(result)


# -- 6. determinism --------------------------------------------------------------------------


def test_same_seed_gives_the_same_run(tmp_path: Path) -> None:
    import torch

    overrides = (
        "algo=sd_ppo",
        "env=hopper",
        "algo.epochs=2",
        *tiny(total_frames=4096),  # two iterations
        "seed=3",
    )
    cwds = [tmp_path / "a", tmp_path / "b"]
    for cwd in cwds:
        cwd.mkdir()
    # concurrently: two cores, and a run must not depend on what else the machine does
    results = [finish(process) for process in [start_recipe(cwd, *overrides) for cwd in cwds]]
    for result in results:
        assert result.returncode == 0, describe(result)
    run_dirs_ = [cwd / "runs" / "Hopper-v5" / "sd_ppo" / "seed_3" for cwd in cwds]
    for run_dir in run_dirs_:
        check_completed_run(run_dir, algo="sd_ppo", env_name="Hopper-v5", seed=3, frames=4096)

    def without_wall_time(run_dir: Path) -> list[dict[str, str]]:
        rows = read_csv(run_dir)[1]
        return [{key: value for key, value in row.items() if key != "wall_time"} for row in rows]

    assert without_wall_time(run_dirs_[0]) == without_wall_time(run_dirs_[1])
    states = [load_checkpoint(run_dir / "checkpoints" / "last.pt")["loss"] for run_dir in run_dirs_]
    assert states[0].keys() == states[1].keys()
    for key in states[0]:
        assert torch.equal(states[0][key], states[1][key]), key


@pytest.mark.parametrize("algo", ["sd_ppo", "sd_espo_mb", "sd_trpo"])
def test_compiled_loss_trains_like_the_eager_one(tmp_path: Path, algo: str) -> None:
    overrides = (f"algo={algo}", "env=hopper", "algo.epochs=2", *tiny())
    cwds = {flag: tmp_path / flag for flag in ("true", "false")}
    for cwd in cwds.values():
        cwd.mkdir()
    processes = [start_recipe(cwd, *overrides, f"compile={flag}") for flag, cwd in cwds.items()]
    for result in map(finish, processes):
        assert result.returncode == 0, describe(result)
    run = Path("runs") / "Hopper-v5" / algo / "seed_0"
    compiled, eager = (read_csv(cwds[flag] / run)[1][0] for flag in ("true", "false"))
    # the first batch comes from the same initial policy; the losses, averaged over steps whose
    # parameters drift apart by rounding (Adam scales tiny gradient differences up), agree closely
    assert compiled["train_return"] == eager["train_return"]
    for key in ("loss_objective", "loss_critic", "kept_fraction", "ratio_max"):
        expected = pytest.approx(number(eager, key), rel=5e-2, abs=1e-3)
        assert number(compiled, key) == expected, key
    # the compiled forward itself equals the eager one to 1e-5 (tests/test_losses.py)
    check_completed_run(
        cwds["true"] / run,
        algo=algo,
        env_name="Hopper-v5",
        frames_per_batch=1024 if algo in TRPO_ALGOS else 2048,
    )


def test_a_non_finite_parameter_stops_the_run_with_its_name(tmp_path: Path) -> None:
    result = run_recipe(tmp_path, "env=hopper", "algo.lr=1e30", *tiny(4096))
    assert result.returncode != 0
    assert re.search(r"iteration 1: (parameter \S+|loss_\w+) is not finite", result.stderr), (
        describe(result)
    )
    (run_dir,) = run_dirs(tmp_path)
    assert read_summary(run_dir)["status"] == "failed"
    assert not (run_dir / "checkpoints" / "last.pt").exists(), "a bad state is never checkpointed"
