"""SD-TRPO's masked step against TRPO's full step, on the batches a trained run collects next.

    python -m torchrl_sd.training.trpo_anatomy RUN_DIR [RUN_DIR ...] [--batches 4] [--rho R]

From a run's last checkpoint (its policy, critic and environment state), each batch is taken
as the run would have collected it next, with its GAE advantages, and the two updates of
the paper's Section 4.3 (eqs. ``obj_trpo`` and ``obj_cd_trpo``) are made from the same parameters and undone: TRPO's step on every sample, and
SD-TRPO's step on the samples its mask keeps (``KL_i < rho`` after TRPO's step). What one
SD-TRPO update gives up shows in the surrogate over *all* the samples, which the masked step
does not optimise. Printed as one JSON object per run (``--out`` writes them to a file).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_sd.natural_gradient import assign_flat_parameters, flat_parameters
from torchrl_sd.objectives.trpo import SDTRPOLoss, _TrustRegionBatch
from torchrl_sd.stats import masked_mean, masked_standardize

#: The two updates compared: TRPO's (every valid sample) and SD-TRPO's (the kept ones).
UPDATES = ("full", "masked")


def _surrogate_gain_per_sample(
    loss: SDTRPOLoss, batch: _TrustRegionBatch, advantage: torch.Tensor
) -> torch.Tensor:
    """``(r_i(theta) - r_i(theta_old)) * A_i`` at the loss's current parameters."""
    with torch.no_grad():
        log_weight, _, _, _ = loss._log_weight(batch.tensordict, adv_shape=advantage.shape[:-1])
    return (log_weight.exp() - batch.log_weight.exp()) * advantage


def trust_region_step_anatomy(loss: SDTRPOLoss, tensordict: TensorDictBase) -> dict[str, float]:
    """TRPO's and SD-TRPO's updates on one batch from the same parameters, which are restored.

    Each update is the one :meth:`SDTRPOLoss.update_actor` makes (natural-gradient step and
    line search); ``masked`` optimises the surrogate over the samples SD-TRPO keeps
    (``loss.rho`` must be set), ``full`` over every valid sample. For each update ``u``:

    * ``u_gain_all``, ``u_gain_kept``, ``u_gain_dropped``: the surrogate gain
      ``mean((r_i(theta_new) - r_i(theta_old)) A_i)`` with the advantages standardised over
      every valid sample, over all, the kept and the dropped samples;
    * ``u_kl_kept``, ``u_kl_dropped``: the mean ``KL(pi_old || pi_new)`` over each of them;
    * ``u_accepted``: whether the line search accepted a step.

    Besides: ``kept_fraction``; ``abs_advantage_kept`` and ``abs_advantage_dropped``, the mean
    ``|A_i|`` (standardised) of each set; ``step_cosine``, the cosine between the two
    parameter changes (0 when either is rejected).

    Args:
        loss: an :class:`~torchrl_sd.SDTRPOLoss` with ``rho`` set.
        tensordict: the whole batch, as :meth:`SDTRPOLoss.update_actor` takes it.
    """
    if loss.rho is None:
        raise ValueError("trust_region_step_anatomy needs an SDTRPOLoss with rho set, got None.")
    batch = loss._trust_region_batch(tensordict.clone(False))
    params = loss._actor_parameters()
    old_params = flat_parameters(params)
    valid = batch.in_use(None)
    kept = loss._kept_samples(batch, params)
    dropped = valid & ~kept
    advantage = batch.advantage
    if loss.normalize_advantage:
        advantage = masked_standardize(advantage, valid)
    result: dict[str, float] = {
        "kept_fraction": float(masked_mean(kept.float(), valid)),
        "abs_advantage_kept": float(masked_mean(advantage.abs(), kept)),
        "abs_advantage_dropped": float(masked_mean(advantage.abs(), dropped)),
    }
    changes = {}
    for update, mask in zip(UPDATES, (None, kept), strict=True):
        step, _, old_surrogate = loss._natural_gradient_step(batch, mask, params)
        accepted, _, _, _ = loss._line_search(batch, mask, params, old_params, step, old_surrogate)
        gain = _surrogate_gain_per_sample(loss, batch, advantage)
        with torch.no_grad():
            _, _, kl = loss._policy_terms(batch, None)
        changes[update] = flat_parameters(params) - old_params
        assign_flat_parameters(params, old_params)
        result |= {
            f"{update}_accepted": float(accepted),
            f"{update}_gain_all": float(masked_mean(gain, valid)),
            f"{update}_gain_kept": float(masked_mean(gain, kept)),
            f"{update}_gain_dropped": float(masked_mean(gain, dropped)),
            f"{update}_kl_kept": float(masked_mean(kl, kept)),
            f"{update}_kl_dropped": float(masked_mean(kl, dropped)),
        }
    full, masked = changes["full"], changes["masked"]
    norms = full.norm() * masked.norm()
    result["step_cosine"] = float(full @ masked / norms) if norms > 0 else 0.0
    return result


def trpo_run_config(run_dir: Path) -> Any:
    """The configuration of a TRPO run directory with a checkpoint; a clear error otherwise."""
    from omegaconf import OmegaConf

    from torchrl_sd.training.run_files import CHECKPOINT_FILE, CONFIG_FILE

    for path in (run_dir / CONFIG_FILE, run_dir / CHECKPOINT_FILE):
        if not path.exists():
            raise FileNotFoundError(f"{path} does not exist: not a run directory with a checkpoint")
    cfg = OmegaConf.load(run_dir / CONFIG_FILE)
    if cfg.algo.family != "trpo":
        raise ValueError(f"{run_dir} is a run of {cfg.algo.name!r}, not of a TRPO preset.")
    return cfg


def analyse_run(run_dir: Path, *, batches: int = 4, rho: float | None = None) -> dict[str, Any]:
    """:func:`trust_region_step_anatomy` on the next ``batches`` batches of a TRPO run.

    The policy stays that of the checkpoint: no update is kept between batches.

    Args:
        run_dir: a run directory of a ``trpo`` or ``sd_trpo`` run, with its checkpoint.
        batches: how many batches to collect and analyse.
        rho: SD-TRPO's threshold (default: the run's ``algo.dropout.rho``, or for a TRPO run
            its ``max_kl``, as the presets set ``rho``).

    Returns:
        The run's algorithm, task, seed, iteration, ``rho`` and ``max_kl``; the commits that
        trained it (``trained_by``, from its summary when it has one) and analysed it
        (``analysed_by``) and the machine; per batch the anatomy (``batches``) and its mean
        over them (``mean``).
    """
    from torchrl_sd.training.agents import make_agent
    from torchrl_sd.training.builders import make_advantage
    from torchrl_sd.training.checkpoint import load_checkpoint, tensors_to_arrays
    from torchrl_sd.training.collectors import SimulatorCollector
    from torchrl_sd.training.envs import make_env
    from torchrl_sd.training.run_files import (
        CHECKPOINT_FILE,
        git_commit,
        machine_description,
        read_summary,
    )

    cfg = trpo_run_config(run_dir)
    algo = cfg.algo
    if rho is None:  # the run's own threshold; a TRPO run's: its max_kl, as the presets set it
        rho = algo.dropout.rho if algo.dropout.rho is not None else algo.max_kl
    if not rho > 0:
        raise ValueError(f"rho must be positive, got {rho}.")
    checkpoint_path = run_dir / CHECKPOINT_FILE
    state = load_checkpoint(checkpoint_path)
    env = make_env(
        cfg.env.family, cfg.env.name, seed=cfg.seed, num_envs=cfg.num_envs, gamma=algo.gamma
    )
    env.set_state(tensors_to_arrays(state["env"]))
    torch.set_rng_state(state["torch_rng"])
    actor, critic = make_agent(env, share_torso=False)
    # the update's settings from the run's config, with SD-TRPO's threshold set (a TRPO run's is
    # None); not make_loss, which reads keys that the configs of older commits do not have
    loss = SDTRPOLoss(
        actor,
        critic,
        rho=rho,
        max_kl=algo.max_kl,
        cg_iterations=algo.cg_iterations,
        cg_damping=algo.cg_damping,
        line_search_steps=algo.line_search_steps,
        backtrack_coeff=algo.backtrack_coeff,
        normalize_advantage=algo.normalize_advantage,
        functional=False,
    )
    loss.load_state_dict(state["loss"])
    advantage_module = make_advantage(algo, critic)
    collector = SimulatorCollector(
        env,
        actor,
        frames_per_batch=algo.frames_per_batch,
        total_frames=batches * algo.frames_per_batch,
    )
    rows = []
    for batch in collector:
        with torch.no_grad():
            advantage_module(batch)
        rows.append(trust_region_step_anatomy(loss, batch.reshape(-1)))
    collector.shutdown()
    return {
        "run": str(run_dir),
        "algo": algo.name,
        "env": cfg.env.name,
        "seed": cfg.seed,
        "iteration": state["iteration"],
        "rho": rho,
        "max_kl": algo.max_kl,
        # provenance: the code that trained the run, and the code and machine of the analysis
        "trained_by": (read_summary(run_dir) or {}).get("code"),
        "analysed_by": git_commit(Path(__file__)),
        "machine": machine_description(),
        "batches": rows,
        "mean": {key: sum(row[key] for row in rows) / len(rows) for key in rows[0]},
    }


#: The columns of :func:`anatomy_table` after the group's own: (heading, mean's key, format).
TABLE_COLUMNS = (
    ("kept fraction", "kept_fraction", "{:.3f}"),
    ("mean \\|A\\| kept / dropped", ("abs_advantage_kept", "abs_advantage_dropped"), "{:.2f}"),
    (
        "gain over all samples, TRPO's step / SD-TRPO's",
        ("full_gain_all", "masked_gain_all"),
        "{:.4f}",
    ),
    ("SD-TRPO's gain as a share of TRPO's", None, "{:.2f}"),
    ("SD-TRPO's gain on the dropped samples", "masked_gain_dropped", "{:.4f}"),
    ("cosine of the two steps", "step_cosine", "{:.2f}"),
)


def anatomy_table(results: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of :func:`analyse_run` results: one row per task, algorithm, ``max_kl``
    and checkpoint iteration range, each figure the mean over the group's runs of their means
    over batches (the share: of the group's mean gains).
    """
    groups: dict[tuple[str, str, float, float], list[dict[str, Any]]] = {}
    for result in results:
        key = (result["env"], result["algo"], result["max_kl"], result["rho"])
        groups.setdefault(key, []).append(result)
    headings = ["task", "checkpoint of", "max KL / rho", "iterations", "n"]
    headings += [heading for heading, _, _ in TABLE_COLUMNS]
    lines = ["| " + " | ".join(headings) + " |", "|" + "---|" * len(headings)]
    for (env, algo, max_kl, rho), runs in sorted(groups.items()):

        def mean(key: str, runs: list[dict[str, Any]] = runs) -> float:
            return sum(run["mean"][key] for run in runs) / len(runs)

        iterations = sorted({run["iteration"] for run in runs})
        span = f"{iterations[0]}" if len(iterations) == 1 else f"{iterations[0]}-{iterations[-1]}"
        thresholds = f"{max_kl:g}" if max_kl == rho else f"{max_kl:g} / {rho:g}"
        cells = [env, f"`{algo}`", thresholds, span, str(len(runs))]
        for _, keys, fmt in TABLE_COLUMNS:
            if keys is None:
                cells.append(fmt.format(mean("masked_gain_all") / mean("full_gain_all")))
            elif isinstance(keys, tuple):
                cells.append(" / ".join(fmt.format(mean(key)) for key in keys))
            else:
                cells.append(fmt.format(mean(keys)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories of TRPO runs")
    parser.add_argument("--batches", type=int, default=4, help="batches per run (default 4)")
    parser.add_argument(
        "--rho", type=float, default=None, help="default: each run's rho (a TRPO run's: its max_kl)"
    )
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    parser.add_argument("--table", type=Path, default=None, help="write a Markdown summary")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    if args.batches < 1:
        parser.error(f"--batches must be at least 1, got {args.batches}")
    if args.rho is not None and not args.rho > 0:
        parser.error(f"--rho must be positive, got {args.rho}")
    from torchrl_sd.training.checkpoint import load_checkpoint
    from torchrl_sd.training.run_files import CHECKPOINT_FILE, RunDirError

    try:
        for run_dir in args.runs:  # every run checked before any environment is built
            trpo_run_config(run_dir)
            load_checkpoint(run_dir / CHECKPOINT_FILE)  # plain data, unchanged: or one line
    except (FileNotFoundError, ValueError, RunDirError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    results = []
    for run_dir in args.runs:
        results.append(analyse_run(run_dir, batches=args.batches, rho=args.rho))
        print(json.dumps({k: v for k, v in results[-1].items() if k != "batches"}), flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    if args.table is not None:
        args.table.parent.mkdir(parents=True, exist_ok=True)
        args.table.write_text(anatomy_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
