"""Train PPO, ESPO, TRPO or their sample-dropout variants: Algorithm 1 of Lin et al.

    python recipes/train.py                                   # SD-PPO on HalfCheetah-v5
    python recipes/train.py algo=sd_espo env=walker2d seed=3
    python recipes/train.py -m seed=0,1,2 algo=ppo,sd_ppo     # a sweep

One iteration, top to bottom in ``train``: collect N frames with the current policy (lines 3-6),
GAE advantages (line 7), K epochs of L-sample minibatches with the dropout mask computed on each
minibatch by the loss, or by the replay buffer's transform with ``dropout_mask=buffer`` (lines
8-12; ESPO stops early, TRPO takes one natural-gradient step), then
log, check for non-finite values and checkpoint. Everything reusable lives in ``torchrl_sd``.
"""

from __future__ import annotations

import gc

# The imports below create about 600,000 objects that live as long as the process: collecting
# while they load would traverse them again and again (torchrl_sd.training.heap)
_GC_WAS_ENABLED = gc.isenabled()
gc.disable()

import hashlib
import math
import os
import re
import resource
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from torchrl_sd.optim import MinibatchStep
from torchrl_sd.training import recipe_errors
from torchrl_sd.training.agents import make_agent
from torchrl_sd.training.builders import (
    compiles_minibatch_step,
    make_advantage,
    make_loss,
    make_replay_buffer,
    minibatch_keys,
    start_vector_isa_probe,
)
from torchrl_sd.training.checkpoint import (
    arrays_to_tensors,
    identity_differences,
    load_checkpoint,
    run_identity,
    save_checkpoint,
    tensors_to_arrays,
)
from torchrl_sd.training.collectors import SimulatorCollector
from torchrl_sd.training.envs import make_env
from torchrl_sd.training.evaluation import Evaluator
from torchrl_sd.training.heap import FrozenHeap
from torchrl_sd.training.run_files import (
    CHECKPOINT_FILE,
    METRIC_COLUMNS,
    METRICS_FILE,
    SUMMARY_FILE,
    MetricsWriter,
    RunDirError,
    RunLock,
    git_commit,
    machine_description,
    metrics_prefix,
    read_summary,
    remove_stale_temporaries,
    write_config,
    write_summary,
)
from torchrl_sd.training.run_log import RunLog, mujoco_warnings_logged
from torchrl_sd.training.validation import (
    ConfigError,
    cxx_compiler_available,
    resolve_device,
    validate_config,
)

if TYPE_CHECKING:
    from torchrl_sd import EarlyStopOnRatioDeviation

gc.freeze()
if _GC_WAS_ENABLED:
    gc.enable()


class NonFiniteError(RuntimeError):
    """A loss or a parameter stopped being finite."""


def evaluate(evaluator: Evaluator, cfg: DictConfig, actor: Any, env: Any, iteration: int) -> float:
    """Mean return of the deterministic policy over ``cfg.eval.episodes`` episodes, run at once.

    Observation statistics frozen from training; episode ``i`` seeded ``seed + 1000000 +
    iteration + i``.
    """
    returns = evaluator.returns(actor, env, seed=cfg.seed + 1_000_000 + iteration)
    return float(returns.mean())


def check_finite(iteration: int, averages: dict[str, float], module: torch.nn.Module) -> None:
    """Raise :class:`NonFiniteError` naming the iteration and the first non-finite quantity."""
    for key, value in averages.items():
        if key.startswith("loss_") and not math.isfinite(value):
            raise NonFiniteError(f"iteration {iteration}: {key} is not finite ({value})")
    for name, parameter in module.named_parameters():
        if not torch.isfinite(parameter).all():
            raise NonFiniteError(f"iteration {iteration}: parameter {name} is not finite")


def mean_of(outputs: list[TensorDict]) -> dict[str, float]:
    """Each scalar entry averaged over the iteration's optimizer steps (one host sync).

    Column by column: the outputs of one iteration share their keys, in the same order, and
    stacking 320 TensorDicts (minibatch 64) would cost 10 ms.
    """
    keys = list(outputs[0].keys())
    columns = zip(*(out.values() for out in outputs), strict=True)
    means = [torch.stack(column).float().mean(0) for column in columns]
    scalars = [(key, mean) for key, mean in zip(keys, means, strict=True) if mean.numel() == 1]
    values = torch.stack([mean.reshape(()) for _, mean in scalars]).tolist()
    return {key: value for (key, _), value in zip(scalars, values, strict=True)}


@dataclass
class Resume:
    """What a run resumes from: its checkpoint and the ``metrics.csv`` lines it was written after."""

    state: dict[str, Any]
    metrics_lines: list[bytes]


def config_identity(cfg: DictConfig) -> dict[str, Any]:
    """The run's identity (:func:`~torchrl_sd.training.checkpoint.run_identity`) from ``cfg``."""
    return run_identity(OmegaConf.to_container(cfg, resolve=True))


def checked_resume(cfg: DictConfig, run_dir: Path) -> Resume | None:
    """The checkpoint of ``run_dir`` to resume, checked against ``cfg`` and ``metrics.csv``.

    Raises:
        RunDirError: the checkpoint does not load as plain data, changed, is of another run
            (the message lists the fields that differ) or does not match ``metrics.csv``.
    """
    path = run_dir / CHECKPOINT_FILE
    if not path.exists():
        return None
    state = load_checkpoint(path)
    saved, current = state["identity"], config_identity(cfg)
    if saved["config_sha256"] != current["config_sha256"]:
        differences = identity_differences(saved, current)
        shown = "; ".join(differences[:4]) + ("; ..." if len(differences) > 4 else "")
        raise RunDirError(
            f"{run_dir} holds a run of another configuration ({shown}; the run's is in "
            f"config.yaml). Rerun with its settings to resume it, or start afresh with "
            f"resume=false (which deletes its checkpoint and metrics)."
        )
    lines, note = metrics_prefix(
        run_dir / METRICS_FILE, state["iteration"], state["frames"], state["metrics_sha256"]
    )
    if note:
        print(note, file=sys.stderr)
    return Resume(state, lines)


def train(cfg: DictConfig, run_dir: Path, resume: Resume | None = None) -> dict[str, Any]:
    """Train ``cfg`` in ``run_dir``, from scratch or from ``resume`` (see :func:`checked_resume`)."""
    algo = cfg.algo
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    if device.type == "cpu" and compiles_step(cfg):
        start_vector_isa_probe()  # overlaps with what follows, until the step is compiled

    with mujoco_warnings_logged():
        env = make_env(
            cfg.env.family, cfg.env.name, seed=cfg.seed, num_envs=cfg.num_envs, gamma=algo.gamma
        )
    actor, critic = make_networks(algo, env)
    actor, critic = actor.to(device), critic.to(device)
    loss = make_loss(algo, actor, critic)
    advantage_module = make_advantage(algo, critic)
    is_trpo = algo.family == "trpo"
    optimizer, minibatch_step = make_optimizer(cfg, loss, critic)
    stopper = None
    if algo.early_stop_delta is not None:  # ESPO; imported here, as it imports TorchRL's trainers
        from torchrl_sd import EarlyStopOnRatioDeviation

        stopper = EarlyStopOnRatioDeviation(algo.early_stop_delta, loss_module=loss)
    # dropout_mask=buffer: the buffer's transform writes the mask as each minibatch is sampled
    buffer = make_replay_buffer(algo, loss, dropout_mask=cfg.dropout_mask, device=device)
    stored_keys = minibatch_keys(loss)  # what the minibatch steps read: cheaper samples
    # read once, not per minibatch: an OmegaConf lookup costs about 20 us
    minibatches_per_epoch = algo.frames_per_batch // algo.minibatch_size
    logger = make_logger(cfg, run_dir)
    evaluator = (
        Evaluator(
            cfg.env.family, cfg.env.name, episodes=cfg.eval.episodes, max_steps=cfg.eval.max_steps
        )
        if cfg.eval.interval_frames
        else None
    )

    iteration, frames, wall_time = 0, 0, 0.0
    checkpoint_path = run_dir / CHECKPOINT_FILE
    identity = config_identity(cfg)
    if resume is not None:
        state = resume.state
        try:
            loss.load_state_dict(state["loss"])
            optimizer.load_state_dict(state["optimizer"])
            env.set_state(tensors_to_arrays(state["env"]))
        except (KeyError, ValueError, RuntimeError, TypeError) as error:
            first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
            raise RunDirError(
                f"{checkpoint_path} does not fit this configuration's networks or environment "
                f"({first_line[:200]}); start afresh with resume=false."
            ) from None
        torch.set_rng_state(state["torch_rng"])
        iteration, frames, wall_time = state["iteration"], state["frames"], state["wall_time"]
        print(f"resuming {run_dir} from iteration {iteration} ({frames} frames)", file=sys.stderr)
    metrics = MetricsWriter(run_dir, resume.metrics_lines if resume is not None else None)

    # whole batches only: the budget is rounded down, and the last batch is the final iteration
    final_frames = (cfg.total_frames // algo.frames_per_batch) * algo.frames_per_batch
    remaining = final_frames - frames
    collector = make_collector(cfg, env, actor, max(remaining, algo.frames_per_batch), device)
    # one rate, frames/s since the start as metrics.csv has it, not also tqdm's recent one
    progress = tqdm(
        total=cfg.total_frames,
        initial=frames,
        disable=not cfg.progress,
        bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} frames [{elapsed}<{remaining}{postfix}]",
    )
    recent_return = math.nan
    started = time.perf_counter() - wall_time
    first_iteration = iteration + 1
    with FrozenHeap() as heap:  # the built env, networks and buffers: out of the GC's scans
        for batch in collector if remaining > 0 else ():
            # -- Algorithm 1, lines 3-6: N frames from the current policy ----------------------
            iteration += 1
            frames += batch.numel()
            if not is_trpo and algo.lr_decay == "linear":
                for group in optimizer.param_groups:
                    group["lr"] = algo.lr * (1 - (frames - batch.numel()) / cfg.total_frames)

            # -- line 7: GAE advantages on the whole batch, with the parameters that collected it
            with torch.no_grad():
                advantage_module(batch)
            flat = batch.reshape(-1)
            buffer.empty()
            buffer.extend(flat.select(*stored_keys, strict=False))

            # -- lines 8-12: K epochs of L-sample minibatches; the loss computes the dropout mask
            if iteration == first_iteration:
                heap.pause()  # compiling the step: long-lived objects, little garbage
            row: dict[str, Any] = {}
            if is_trpo:
                # the actor's diagnostics are the update's own (its mask, after its step); the
                # critic's steps contribute their loss only
                info = loss.update_actor(flat)
                outputs = [minibatch_step(buffer.sample()) for _ in range(algo.critic_steps)]
                averages = {"loss_critic": mean_of(outputs)["loss_critic"]}
                averages.update(mean_of([info.exclude("sample_dropout_mask")]))
                if cfg.diagnostics.after_step:
                    row.update({f"{key}_after": averages[key] for key in AFTER_STEP_KEYS})
            else:
                outputs, after_step = run_epochs(
                    loss,
                    minibatch_step,
                    buffer.sample,
                    epochs=algo.epochs,
                    minibatches_per_epoch=minibatches_per_epoch,
                    stopper=stopper,
                    after_step=cfg.diagnostics.after_step,
                )
                averages = mean_of(outputs)
                if after_step:
                    row.update(
                        {f"{key}_after": value for key, value in mean_of(after_step).items()}
                    )
                if stopper is not None:
                    row["early_stop_step"] = stopper.steps
            if iteration == first_iteration:
                heap.freeze()  # what compiling the minibatch step built lives as long as the run

            # -- log, check, checkpoint -----------------------------------------------------
            check_finite(iteration, averages, loss)
            done = batch["next", "done"]
            episode_returns = batch["next", "episode_return"][done]
            if episode_returns.numel():
                recent_return = episode_returns.mean().item()
            averages |= {
                column: averages[key] for column, key in KEPT_COLUMNS.items() if key in averages
            }
            row = {key: averages[key] for key in averages if key in METRIC_COLUMNS} | row
            row.update(
                iteration=iteration,
                frames=frames,
                wall_time=time.perf_counter() - started,
                train_return=episode_returns.mean().item() if episode_returns.numel() else None,
                train_episodes=episode_returns.numel(),
                learning_rate=optimizer.param_groups[0]["lr"],
                optimizer_steps=len(outputs),
            )
            if evaluator is not None and (
                frames // cfg.eval.interval_frames
                > (frames - batch.numel()) // cfg.eval.interval_frames
                or frames >= final_frames
            ):
                row["eval_return"] = evaluate(evaluator, cfg, actor, env, iteration)
            metrics.write(row)
            for key, value in row.items():
                if value is not None and key not in ("iteration", "frames"):
                    logger.log_scalar(key, value, step=frames)
            if iteration % cfg.checkpoint.interval_iterations == 0 or frames >= final_frames:
                save_checkpoint(
                    {
                        "identity": identity,
                        "iteration": iteration,
                        "frames": frames,
                        "wall_time": row["wall_time"],
                        "metrics_sha256": metrics.sha256(),
                        "loss": loss.state_dict(),
                        "optimizer": optimizer.state_dict(),
                        "env": arrays_to_tensors(env.get_state()),
                        "torch_rng": torch.get_rng_state(),
                    },
                    checkpoint_path,
                )
            progress.update(batch.numel())
            progress.set_postfix(
                {"frames/s": f"{frames / row['wall_time']:.0f}", "return": f"{recent_return:.1f}"}
            )
    progress.close()
    logger.close()  # TensorBoard flushes every 2 minutes, a W&B run writes its file at finish
    collector.shutdown()
    return {
        "iterations": iteration,
        "frames": frames,
        "wall_time": time.perf_counter() - started,
        # the process's high-water mark (in a sweep worker: over the jobs it has run so far)
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


#: The columns that hold the kept samples' statistic, from the loss output that names it so
#: (``clip_fraction`` and ``ESS`` of the loss output are TorchRL's, over every sample).
KEPT_COLUMNS = {
    "clip_fraction": "kept_clip_fraction",
    "ESS": "kept_ESS",
    "surrogate_variance": "kept_surrogate_variance",
    "ratio_max": "kept_ratio_max",
    "ratio_min": "kept_ratio_min",
}

#: The ratio statistics that ``diagnostics.after_step=true`` logs after the step, as ``<key>_after``.
AFTER_STEP_KEYS = ("ratio_max", "ratio_min", "ratio_deviation")


def make_networks(algo: DictConfig, env: Any) -> tuple[Any, Any]:
    """The actor and critic; TRPO's critic has parameters of its own.

    On Atari the agent shares its CNN between policy and value. TRPO's critic then needs a
    torso of its own: its Adam steps after ``update_actor`` would otherwise move the policy
    out of the trust region (OpenAI baselines' TRPO fits a separate value network too).
    """
    return make_agent(env, share_torso=algo.family != "trpo")


def compiles_step(cfg: DictConfig) -> bool:
    """Whether this run compiles its minibatch step; only ``compile=auto`` asks whether a C++
    compiler is there (``true`` without one is a config error, ``false`` needs none)."""
    needs_compiler = cfg.compile == "auto"
    return compiles_minibatch_step(
        cfg, compiler_available=not needs_compiler or cxx_compiler_available(cfg)
    )


def make_optimizer(cfg: DictConfig, loss: Any, critic: Any) -> tuple[Any, MinibatchStep]:
    """Adam and the minibatch step: forward, gradient, clipping, Adam (one graph when compiled).

    TRPO: the actor takes natural-gradient steps (``update_actor``) and Adam trains the critic's
    parameters only. PPO and ESPO: Adam on every parameter of the loss.
    """
    algo = cfg.algo
    compile_step = compiles_step(cfg)
    if algo.family == "trpo":
        optimizer = torch.optim.Adam(critic.parameters(), lr=algo.critic_lr, fused=True)
        return optimizer, MinibatchStep(
            loss, optimizer, loss_keys=("loss_critic",), compile=compile_step
        )
    optimizer = torch.optim.Adam(loss.parameters(), lr=algo.lr, eps=algo.adam_eps, fused=True)
    return optimizer, MinibatchStep(
        loss, optimizer, max_grad_norm=algo.max_grad_norm, compile=compile_step
    )


def run_epochs(
    loss: Any,
    minibatch_step: Any,
    sample: Any,
    *,
    epochs: int,
    minibatches_per_epoch: int,
    stopper: EarlyStopOnRatioDeviation | None = None,
    after_step: bool = False,
) -> tuple[list[TensorDict], list[TensorDict]]:
    """PPO's and ESPO's update, lines 8-12: ``epochs`` epochs of minibatch steps.

    ESPO (``stopper``): after each step the ratio deviation on the minibatch just trained on is
    measured, and the step at which it first reaches ``delta_es`` ends every epoch.
    ``after_step``: the minibatch's ratio statistics after the step, over the samples that the
    step kept (its dropout mask, computed before the step), as the paper's ratio-range figure (Section 5.3)
    takes the range.

    Returns:
        The loss outputs of every step, and their after-step ratio statistics (empty without
        ``after_step``).
    """
    outputs: list[TensorDict] = []
    after: list[TensorDict] = []
    if stopper is not None:
        stopper.reset()
    for _epoch in range(epochs):
        for _ in range(minibatches_per_epoch):
            minibatch = sample()
            kept = loss.dropout_mask(minibatch) if after_step else None
            outputs.append(minibatch_step(minibatch))
            if not after_step and stopper is None:
                continue
            if kept is not None:
                minibatch.set(loss.tensor_keys.sample_dropout_mask, kept)
            statistics = loss.ratio_statistics(minibatch)
            if after_step:
                after.append(statistics.select(*AFTER_STEP_KEYS))
            if stopper is not None and stopper.update(statistics["ratio_deviation"]):
                return outputs, after
    return outputs, after


def make_collector(
    cfg: DictConfig, env: Any, actor: Any, total_frames: int, device: torch.device
) -> Any:
    """``collector=fast`` (default): same batches as TorchRL's ``Collector``, several times faster."""
    frames_per_batch = cfg.algo.frames_per_batch
    if cfg.collector == "torchrl":
        return Collector(
            env,
            actor,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            device=device,
            env_device="cpu",
        )
    return SimulatorCollector(
        env, actor, frames_per_batch=frames_per_batch, total_frames=total_frames, device=device
    )


def make_logger(cfg: DictConfig, run_dir: Path) -> Any:
    """A TorchRL logger in the run directory (wandb offline unless told otherwise)."""
    backend = cfg.logger.backend
    kwargs: dict[str, Any] = {}
    if backend == "wandb":
        kwargs = {"project": cfg.logger.project, "offline": cfg.logger.mode == "offline"}
        if cfg.logger.mode == "offline":
            # wandb 0.31 ignores TorchRL's offline flag without this
            os.environ.setdefault("WANDB_MODE", "offline")
    return get_logger(backend, logger_name=str(run_dir), experiment_name="logs", **kwargs)


def final_summary(run_dir: Path) -> dict[str, Any]:
    """Final training return and final evaluation return, as the report defines them."""
    from torchrl_sd.training.run_files import final_eval_return, final_return, read_metrics

    rows = read_metrics(run_dir)
    return {
        "final_return": final_return(r["train_return"] for r in rows),
        "final_eval_return": final_eval_return(r["eval_return"] for r in rows),
    }


def discard_if_fresh(run_dir: Path) -> None:
    """Remove a run directory holding only what Hydra wrote on startup, and emptied parents."""
    if not run_dir.exists() or {p.name for p in run_dir.iterdir()} - {".hydra", "train.log"}:
        return
    shutil.rmtree(run_dir)
    cwd = Path.cwd()
    for parent in run_dir.absolute().parents:
        if parent == cwd or not parent.is_relative_to(cwd) or any(parent.iterdir()):
            break
        parent.rmdir()


def sweep_subdir(overrides: str) -> str:
    """A job's directory in a sweep: its overrides, filesystem-safe and at most 200 characters."""
    name = re.sub(r"[^A-Za-z0-9._=,+-]+", "_", overrides) or "default"
    if len(name) > 200:
        name = f"{name[:180]}-{hashlib.sha1(overrides.encode()).hexdigest()[:12]}"
    return name


# resolvers of conf/config.yaml's run and sweep directories
OmegaConf.register_new_resolver("slug", lambda name: re.sub(r"[^A-Za-z0-9._-]+", "_", name))
OmegaConf.register_new_resolver("sweep_subdir", sweep_subdir)


def read_summary_or_warn(run_dir: Path) -> dict[str, Any] | None:
    """``summary.json``, or ``None`` when there is none or it is unreadable (said on stderr)."""
    try:
        summary = read_summary(run_dir)
        if summary is None or isinstance(summary, dict) and isinstance(summary.get("status"), str):
            return summary
        problem = "it is not a summary"
    except ValueError as error:  # JSON or UTF-8 that does not decode: a cut-off write
        problem = str(error)[:100]
    print(
        f"{run_dir / SUMMARY_FILE} is unreadable ({problem}); the run resumes and writes it again",
        file=sys.stderr,
    )
    return None


def run(cfg: DictConfig, run_dir: Path) -> None:
    """Check ``cfg``, take the run directory's lock, resume or start the run, write its summary.

    Raises:
        ConfigError: a bad configuration value, before anything is built.
        RunDirError: the directory is in use, or cannot be resumed as it is.
        OSError: a file could not be read or written (what was written before is intact).
    """
    try:
        validate_config(cfg)
    except ConfigError:
        discard_if_fresh(run_dir)
        raise
    with RunLock(run_dir):
        remove_stale_temporaries(run_dir)
        summary = read_summary_or_warn(run_dir)
        if cfg.resume and summary is not None and summary["status"] == "completed":
            print(f"{run_dir} already completed; nothing to do", file=sys.stderr)
            return
        resume = checked_resume(cfg, run_dir) if cfg.resume else None
        if not cfg.resume:
            # starting over: nothing of the previous run may outlive it in this directory
            for stale in (run_dir / SUMMARY_FILE, run_dir / CHECKPOINT_FILE):
                stale.unlink(missing_ok=True)
        write_config(run_dir, OmegaConf.to_yaml(cfg, resolve=True))
        identity = {"algo": cfg.algo.name, "env": cfg.env.name, "seed": cfg.seed}
        # provenance for the results: the code's commit and the machine of the run's last segment
        identity |= {"code": git_commit(Path(__file__).parent), "machine": machine_description()}
        try:
            with RunLog(run_dir):
                result = train(cfg, run_dir, resume)
        except Exception as error:
            failed = {"status": "failed", **identity, "error": f"{type(error).__name__}: {error}"}
            try:
                write_summary(run_dir, failed)
            except OSError:
                pass  # a full or read-only disk: the error being raised is the one to report
            raise
        summary = {"status": "completed", **identity, **result, **final_summary(run_dir)}
        write_summary(run_dir, summary)
        print(closing_line(summary, run_dir))


def closing_line(summary: dict[str, Any], run_dir: Path) -> str:
    """What a finished run gives, in one line: ``summary.json``'s numbers and where the run is."""

    def value(key: str) -> str:
        return "none" if summary[key] is None else f"{summary[key]:.1f}"

    minutes, seconds = divmod(round(summary["wall_time"]), 60)
    return (
        f"done: final return {value('final_return')}, "
        f"last evaluation return {value('final_eval_return')}, "
        f"wall time {minutes // 60}:{minutes % 60:02d}:{seconds:02d}, run directory {run_dir}"
    )


def run_reporting_errors(cfg: DictConfig, run_dir: Path, *, multirun: bool = False) -> int:
    """:func:`run`, with a bad value, an unusable directory or an OS error as one ``error:``
    line; the exit status (:func:`torchrl_sd.training.recipe_errors.run_reporting_errors`)."""
    return recipe_errors.run_reporting_errors(run, cfg, run_dir, multirun=multirun)


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    recipe_errors.run_job(run_reporting_errors, cfg)


if __name__ == "__main__":
    main()
