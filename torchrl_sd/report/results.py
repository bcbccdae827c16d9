"""The results table (final return per environment and algorithm) and the table of runs."""

from __future__ import annotations

from typing import Any

from torchrl_sd.report import prose
from torchrl_sd.report.cells import Cell, Cells
from torchrl_sd.report.formatting import markdown_table, mean_interval_text
from torchrl_sd.report.runs import Run

RESULTS_COLUMNS: tuple[str, ...] = (
    "env",
    "algo",
    "baseline",
    "n_seeds",
    "mean",
    "std",
    "n_failed",
    "better_than_baseline",
    "family",
    "n_unfinished",
    "frames_min",
    "frames_max",
    "eval_mean",
    "eval_std",
    "n_eval",
    "ci_low",
    "ci_high",
    "eval_ci_low",
    "eval_ci_high",
)
RUNS_COLUMNS: tuple[str, ...] = (
    "path",
    "env",
    "algo",
    "seed",
    "status",
    "counted",
    "frames",
    "final_return",
    "final_eval_return",
    "reason",
    "wall_time",
    "machine",
    "commit",
)

FAMILY_TITLES = {"mujoco": "MuJoCo", "dmc": "DMControl", "atari": "Atari (raw scores)"}


def _cell_text(cell: Cell | None, evaluation: bool = False) -> str:
    if cell is None:
        return ""
    if evaluation:
        text = mean_interval_text(cell.eval_mean, cell.eval_ci_low, cell.eval_ci_high)
        flags = [f"n={cell.n_eval}"]
    else:
        text = mean_interval_text(cell.mean, cell.ci_low, cell.ci_high, bold=cell.best_in_group)
        flags = [f"n={len(cell.counted)}"]
        if cell.n_failed:
            flags.append(f"{cell.n_failed} failed")
        if cell.n_unfinished:
            flags.append(f"{cell.n_unfinished} unfinished")
    return f"{text} ({', '.join(flags)})"


def _frames_text(runs: list[Run]) -> str:
    frames = [r.final_frames for r in runs if r.final_frames is not None]
    if not frames:
        return "unknown"
    low, high = min(frames), max(frames)
    return f"{low:,.0f}" if low == high else f"{low:,.0f} to {high:,.0f}"


def results_rows(cells: Cells) -> list[dict[str, Any]]:
    """One row per environment x algorithm, with :data:`RESULTS_COLUMNS`."""
    rows = []
    for env in cells.envs:
        for label in cells.labels:
            cell = cells.get(env, label)
            if cell is None:
                continue
            rows.append(
                {
                    "env": env,
                    "algo": label,
                    "baseline": cell.baseline,
                    "n_seeds": len(cell.counted),
                    "mean": cell.mean,
                    "std": cell.std,
                    "n_failed": cell.n_failed,
                    "better_than_baseline": cell.better_than_baseline,
                    "family": cell.family,
                    "n_unfinished": cell.n_unfinished,
                    "frames_min": cell.frames_min,
                    "frames_max": cell.frames_max,
                    "eval_mean": cell.eval_mean,
                    "eval_std": cell.eval_std,
                    "n_eval": cell.n_eval,
                    "ci_low": cell.ci_low,
                    "ci_high": cell.ci_high,
                    "eval_ci_low": cell.eval_ci_low,
                    "eval_ci_high": cell.eval_ci_high,
                }
            )
    return rows


def _provenance(run: Run) -> tuple[str | None, str | None]:
    """The CPU and the commit that a run record names (``None`` for a run directory)."""
    if run.record is None:
        return None, None
    machine = (run.record.get("machine") or {}).get("cpu")
    git = run.record.get("git") or {}
    commit = git.get("commit")
    if commit and git.get("dirty"):
        commit += "+changes"
    return machine, commit


def runs_rows(runs: list[Run], include_unfinished: bool = False) -> list[dict[str, Any]]:
    """One row per run, with :data:`RUNS_COLUMNS`.

    ``wall_time`` is ``summary.json``'s; ``machine`` and ``commit`` come from a run record (see
    :mod:`torchrl_sd.report.records`) and are empty for a run directory.
    """
    return [
        {
            "path": str(run.path),
            "env": run.env,
            "algo": run.label,
            "seed": run.seed,
            "status": run.status,
            "counted": run.counted(include_unfinished),
            "frames": run.final_frames,
            "final_return": run.final_return,
            "final_eval_return": run.final_eval_return,
            "reason": run.reason_not_counted(include_unfinished),
            "wall_time": run.summary.get("wall_time"),
            "machine": _provenance(run)[0],
            "commit": _provenance(run)[1],
        }
        for run in runs
    ]


def _results_table(cells: Cells, family: str, evaluation: bool = False) -> str:
    labels = cells.labels_in(family)
    rows = []
    for env in cells.envs_in(family):
        if evaluation and not any((c := cells.get(env, la)) and c.n_eval for la in labels):
            continue
        rows.append([env] + [_cell_text(cells.get(env, label), evaluation) for label in labels])
    return markdown_table(["env", *labels], rows) if rows else ""


def render_results(cells: Cells, runs: list[Run]) -> str:
    """``results.md``: the table per family, the evaluation table, and the runs left out."""
    counted = [r for r in runs if r.counted(cells.include_unfinished)]
    which = (
        prose.RESULTS_COUNTED_UNFINISHED
        if cells.include_unfinished
        else prose.RESULTS_COUNTED_COMPLETED
    )
    frames = (
        prose.RESULTS_FRAMES.format(frames=_frames_text(counted))
        if counted
        else prose.RESULTS_NONE_COUNTED
    )
    lines = [
        "# Results",
        "",
        prose.FINAL_RETURN_DEFINITION,
        "",
        prose.INTERVAL.format(reps=cells.reps),
        "",
        prose.RESULTS_COUNTED.format(which=which, frames=frames) + " " + prose.RESULTS_FLAGS,
        "",
        prose.RESULTS_BOLD,
    ]
    for family in cells.families():
        table = _results_table(cells, family)
        if table:
            lines += ["", f"## {FAMILY_TITLES.get(family, family)}", "", table]
    if any(c.n_eval for c in cells.cells.values()):
        lines += ["", "## Final evaluation return", "", prose.FINAL_EVAL_DEFINITION]
        for family in cells.families():
            table = _results_table(cells, family, evaluation=True)
            if table:
                lines += ["", f"### {FAMILY_TITLES.get(family, family)}", "", table]
    left_out = [r for r in runs if not r.counted(cells.include_unfinished)]
    if left_out:
        lines += ["", "## Runs not counted", ""]
        lines.append(
            markdown_table(
                ["run", "env", "algo", "seed", "status", "reason"],
                [
                    [
                        str(r.path),
                        r.env or "?",
                        r.label or "?",
                        "?" if r.seed is None else str(r.seed),
                        r.status,
                        r.reason_not_counted(cells.include_unfinished) or "",
                    ]
                    for r in left_out
                ],
            )
        )
    warnings = [f"{r.path}: {w}" for r in runs for w in r.warnings]
    if cells.notes or warnings:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in cells.notes + warnings]
    return "\n".join(lines) + "\n"
