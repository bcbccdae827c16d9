"""The report's tables: results per environment and algorithm, aggregates, paper comparison.

:func:`build_cells` groups the runs into cells (environment x algorithm) and pairs every SD variant
with its baseline; the ``*_rows`` functions compute the tables as lists of dicts and the
``render_*``/``write_*`` functions write them as Markdown and CSV.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_sd.report import stats
from torchrl_sd.report.reference import (
    PAPER_ATARI_HNS,
    PAPER_COLUMNS,
    atari_reference_scores,
    env_key,
    paper_env_order,
    paper_results,
)
from torchrl_sd.report.runs import FAMILIES, UNFINISHED, Run

#: Order of the baseline groups in the tables (others follow alphabetically).
BASELINE_ORDER: tuple[str, ...] = ("trpo", "ppo", "espo", "espo_mb")
#: Order of the variants of one baseline by name prefix.
VARIANT_PREFIXES: tuple[str, ...] = ("sd_", "lsd_", "rsd_")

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
)
AGGREGATE_COLUMNS: tuple[str, ...] = (
    "group",
    "normalisation",
    "metric",
    "algo",
    "baseline",
    "estimate",
    "ci_low",
    "ci_high",
    "n_tasks",
    "n_runs",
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
)

FINAL_RETURN_DEFINITION = (
    "**Final return** of a run: the mean of `train_return` (the undiscounted return of the "
    f"training episodes that ended in an iteration) over the last {stats.FINAL_WINDOW} rows of its "
    "`metrics.csv` that have a value (fewer if the run logged fewer). Each cell: mean ± sample "
    "standard deviation (ddof = 1) of the final returns over the seeds (runs) of that environment "
    "and algorithm."
)
FINAL_EVAL_DEFINITION = (
    "**Final evaluation return** of a run: `eval_return` of the last row of its `metrics.csv`; runs "
    "whose last row has none are left out of this table."
)


@dataclass
class Cell:
    """The runs of one algorithm (label) on one environment, and their statistics."""

    env: str
    family: str
    label: str
    baseline: str
    runs: list[Run] = field(default_factory=list)
    counted: list[Run] = field(default_factory=list)
    mean: float | None = None
    std: float | None = None
    eval_mean: float | None = None
    eval_std: float | None = None
    n_eval: int = 0
    n_failed: int = 0
    n_unfinished: int = 0
    frames_min: float | None = None
    frames_max: float | None = None
    better_than_baseline: bool | None = None
    best_in_group: bool = False


@dataclass
class Cells:
    """All cells, with the row (environment) and column (label) order and the pairing."""

    cells: dict[tuple[str, str], Cell]
    envs: list[str]
    labels: list[str]
    family: dict[str, str]
    #: variant label -> the label of its baseline column
    pairs: dict[str, str]
    #: label -> the label heading its group of columns (the baseline, or itself)
    group: dict[str, str]
    include_unfinished: bool
    notes: list[str]

    def get(self, env: str, label: str) -> Cell | None:
        """The cell of an environment and label, if any run has them."""
        return self.cells.get((env, label))

    def labels_in(self, family: str) -> list[str]:
        """The labels with a run in ``family``, in column order."""
        present = {label for (env, label) in self.cells if self.family[env] == family}
        return [label for label in self.labels if label in present]

    def envs_in(self, family: str) -> list[str]:
        """The environments of ``family``, in row order."""
        return [env for env in self.envs if self.family[env] == family]

    def ordered_pairs(self) -> list[tuple[str, str]]:
        """``(variant, baseline)`` label pairs in column order."""
        return [(label, self.pairs[label]) for label in self.labels if label in self.pairs]

    def families(self) -> list[str]:
        """The families present, in report order."""
        present = set(self.family.values())
        return [f for f in FAMILIES if f in present] + sorted(present - set(FAMILIES))


def _env_sort_key(env: str, family: str) -> tuple:
    family_index = FAMILIES.index(family) if family in FAMILIES else len(FAMILIES)
    return (family_index, family, paper_env_order().get(env_key(env), 10**6), env)


def _pair_labels(runs: list[Run]) -> tuple[dict[str, str], dict[str, str], list[str]]:
    """variant label -> baseline label, label -> group head, and notes on unpaired variants."""
    algo_of = {run.label: run.algo for run in runs}
    base_of = {run.label: run.baseline for run in runs}
    labels = set(algo_of)
    pairs, notes = {}, []
    for label in sorted(labels):
        algo, baseline = algo_of[label], base_of[label]
        if algo == baseline:
            continue
        suffix = label[len(algo) :]
        candidates = [other for other in labels if algo_of[other] == baseline]
        if baseline + suffix in labels:
            pairs[label] = baseline + suffix
        elif baseline in labels:
            pairs[label] = baseline
        elif len(candidates) == 1:
            pairs[label] = candidates[0]
        elif candidates:
            notes.append(f"{label}: several {baseline} columns, so it is not paired with one")
    group = {label: pairs.get(label, label) for label in labels}
    return pairs, group, notes


def _label_sort_key(label: str, group: dict[str, str], base_algo: dict[str, str]) -> tuple:
    head = group[label]
    head_algo = base_algo[head]
    group_index = BASELINE_ORDER.index(head_algo) if head_algo in BASELINE_ORDER else 99
    is_head = label == head
    prefix_index = next(
        (i for i, p in enumerate(VARIANT_PREFIXES) if label.startswith(p)), len(VARIANT_PREFIXES)
    )
    return (group_index, head, not is_head, prefix_index, label)


def _differing_algo_keys(runs: list[Run]) -> list[str]:
    """The ``algo.*`` config keys whose values differ between runs."""
    if len(runs) < 2:
        return []

    def flatten(node: Any, prefix: str) -> dict[str, Any]:
        if isinstance(node, dict):
            out = {}
            for key, value in node.items():
                out.update(flatten(value, f"{prefix}.{key}"))
            return out
        return {prefix: repr(node)}

    flats = [flatten(run.config.get("algo", {}), "algo") for run in runs]
    keys = set().union(*flats)
    return sorted(k for k in keys if len({flat.get(k) for flat in flats}) > 1)


def build_cells(runs: list[Run], include_unfinished: bool = False) -> Cells:
    """Group the runs (those with a readable config) into cells and compute their statistics."""
    placed = [run for run in runs if run.label is not None and run.env is not None]
    pairs, group, notes = _pair_labels(placed)
    base_algo = {run.label: run.algo for run in placed}
    family = {run.env: run.family for run in placed}
    cells: dict[tuple[str, str], Cell] = {}
    for run in placed:
        key = (run.env, run.label)
        if key not in cells:
            baseline = pairs.get(run.label, run.label if run.algo == run.baseline else run.baseline)
            cells[key] = Cell(env=run.env, family=run.family, label=run.label, baseline=baseline)
        cell = cells[key]
        cell.runs.append(run)
        run.baseline_label = cell.baseline
        if run.counted(include_unfinished):
            cell.counted.append(run)
        elif run.status != UNFINISHED:
            cell.n_failed += 1
        if run.status == UNFINISHED:
            cell.n_unfinished += 1
    for cell in cells.values():
        cell.mean, cell.std = stats.mean_std([r.final_return for r in cell.counted])
        evals = [r.final_eval_return for r in cell.counted if r.final_eval_return is not None]
        cell.n_eval = len(evals)
        cell.eval_mean, cell.eval_std = stats.mean_std(evals)
        frames = [r.final_frames for r in cell.counted if r.final_frames is not None]
        cell.frames_min, cell.frames_max = (min(frames), max(frames)) if frames else (None, None)
        seeds = [r.seed for r in cell.counted]
        if len(set(seeds)) < len(seeds):
            notes.append(f"{cell.env} / {cell.label}: a seed appears in more than one counted run")
        differing = _differing_algo_keys(cell.counted)
        if differing:
            notes.append(
                f"{cell.env} / {cell.label}: the runs differ in {', '.join(differing)}; "
                "they are pooled (split them with --group-by KEY)"
            )
    for cell in cells.values():
        other = cells.get((cell.env, cell.baseline))
        if cell.label != cell.baseline and other is not None:
            if cell.mean is not None and other.mean is not None:
                cell.better_than_baseline = cell.mean > other.mean
    envs = sorted(family, key=lambda env: _env_sort_key(env, family[env]))
    labels = sorted(group, key=lambda label: _label_sort_key(label, group, base_algo))
    _mark_best(cells, envs, labels, group)
    return Cells(cells, envs, labels, family, pairs, group, include_unfinished, notes)


def _mark_best(
    cells: dict[tuple[str, str], Cell], envs: list[str], labels: list[str], group: dict[str, str]
) -> None:
    """Mark, per environment and group of columns, the cell(s) with the highest mean."""
    for env in envs:
        for head in dict.fromkeys(group[label] for label in labels):
            members = [
                cells[(env, label)]
                for label in labels
                if group[label] == head
                and (env, label) in cells
                and cells[(env, label)].mean is not None
            ]
            if len(members) < 2:
                continue
            best = max(cell.mean for cell in members)
            for cell in members:
                cell.best_in_group = cell.mean == best


# ----------------------------------------------------------------------------- formatting


def format_number(value: float | None, like: float | None = None) -> str:
    """A number with a precision chosen by the magnitude of ``like`` (default: the value itself).

    >>> format_number(177585.4), format_number(2869.25), format_number(12.345), format_number(0.031)
    ('177585', '2869', '12.3', '0.031')
    >>> format_number(None)
    '—'
    """
    if value is None or not math.isfinite(value):
        return "—"
    magnitude = abs(like if like is not None and math.isfinite(like) else value)
    decimals = 0 if magnitude >= 1000 else 1 if magnitude >= 10 else 2 if magnitude >= 1 else 3
    return f"{value:.{decimals}f}"


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def write_csv(path: Path, columns: Sequence[str], rows: list[dict[str, Any]]) -> None:
    """Write ``rows`` (dicts) with ``columns``; ``None`` -> empty, bools -> ``true``/``false``."""
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_csv_value(row.get(column)) for column in columns])


def markdown_table(header: Sequence[str], rows: list[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table (``|`` in cells escaped)."""

    def clean(cell: object) -> str:
        return " ".join(str(cell).split()).replace("|", "\\|")  # one line per row

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(clean(c) for c in cells) + " |"

    return "\n".join([line(header), line(["---"] * len(header)), *map(line, rows)])


FAMILY_TITLES = {"mujoco": "MuJoCo", "dmc": "DMControl", "atari": "Atari (raw scores)"}


def _cell_text(cell: Cell | None, typical_n: int, evaluation: bool = False) -> str:
    if cell is None:
        return ""
    mean, std, n = (
        (cell.eval_mean, cell.eval_std, cell.n_eval)
        if evaluation
        else (cell.mean, cell.std, len(cell.counted))
    )
    text = "—" if mean is None else format_number(mean)
    if mean is not None and std is not None:
        text += f" ± {format_number(std, like=mean)}"
    if not evaluation and cell.best_in_group:
        text = f"**{text}**"
    flags = []
    if n != typical_n:
        flags.append(f"n={n}")
    if not evaluation and cell.n_failed:
        flags.append(f"{cell.n_failed} failed")
    if not evaluation and cell.n_unfinished:
        flags.append(f"{cell.n_unfinished} unfinished")
    return text + (f" ({', '.join(flags)})" if flags else "")


def _typical_n(cells: Cells, evaluation: bool = False) -> int:
    counts = [c.n_eval if evaluation else len(c.counted) for c in cells.cells.values()]
    counts = [n for n in counts if n]
    return max(set(counts), key=counts.count) if counts else 0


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
                }
            )
    return rows


def runs_rows(runs: list[Run], include_unfinished: bool = False) -> list[dict[str, Any]]:
    """One row per run directory, with :data:`RUNS_COLUMNS`."""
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
        }
        for run in runs
    ]


def _results_table(cells: Cells, family: str, evaluation: bool = False) -> str:
    labels = cells.labels_in(family)
    typical = _typical_n(cells, evaluation)
    rows = []
    for env in cells.envs_in(family):
        if evaluation and not any((c := cells.get(env, la)) and c.n_eval for la in labels):
            continue
        rows.append(
            [env] + [_cell_text(cells.get(env, label), typical, evaluation) for label in labels]
        )
    return markdown_table(["env", *labels], rows) if rows else ""


def render_results(cells: Cells, runs: list[Run]) -> str:
    """``results.md``: the table per family, the evaluation table, and the runs left out."""
    counted = [r for r in runs if r.counted(cells.include_unfinished)]
    which = (
        "completed runs and unfinished runs (`--include-unfinished`)"
        if cells.include_unfinished
        else 'completed runs (`summary.json` status `"completed"`)'
    )
    lines = [
        "# Results",
        "",
        FINAL_RETURN_DEFINITION,
        "",
        f"Counted: {which}. "
        + (f"Runs end at {_frames_text(counted)} frames." if counted else "**No run is counted.**"),
        f"Seeds per cell: {_typical_n(cells)} unless the cell says `n=`; `k failed`: runs of the "
        "cell that failed or whose files are unusable (listed below), left out of the mean; "
        "`k unfinished`: runs without `summary.json`.",
        "",
        "**Bold**: the better of an SD variant and its baseline (the best of the group when a "
        "baseline has several variants, e.g. ESPO with SD-/LSD-/RSD-ESPO); higher return is better. "
        "`better_than_baseline` in `results.csv` gives each pair separately.",
    ]
    for family in cells.families():
        table = _results_table(cells, family)
        if table:
            lines += ["", f"## {FAMILY_TITLES.get(family, family)}", "", table]
    if any(c.n_eval for c in cells.cells.values()):
        lines += ["", "## Final evaluation return", "", FINAL_EVAL_DEFINITION]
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


# ----------------------------------------------------------------------------- diagnostics

#: The per-run summaries of the diagnostics (SPEC section 5) in ``diagnostics.csv``: the mean
#: over the run's iterations of a ``metrics.csv`` column, or of its log for ``log_*``.
DIAGNOSTIC_SUMMARIES: tuple[str, ...] = (
    "surrogate_variance",
    "ratio_mean_bias",
    "ratio_deviation",
    "log_ratio_max",
    "log_ratio_min",
    "kept_fraction",
    "early_stop_step",
)
DIAGNOSTICS_DEFINITION = (
    "**Diagnostics** of a run: the mean over its iterations of each `metrics.csv` column "
    "(each iteration's value is already the mean over its optimizer steps); `log_ratio_max` and "
    "`log_ratio_min` average the log of `ratio_max` and `ratio_min`; non-finite values (a ratio "
    "range over no kept sample) are left out. Each cell: mean ± sample standard deviation over "
    "the counted runs."
)


def run_diagnostic(run: Run, name: str) -> float | None:
    """The mean over ``run``'s iterations of diagnostic ``name`` (``None`` if never logged)."""
    if name.startswith("log_"):
        column = run.column(name.removeprefix("log_"))
        with np.errstate(divide="ignore", invalid="ignore"):
            values = np.log(column)
    else:
        values = run.column(name)
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else None


def diagnostics_rows(cells: Cells) -> list[dict[str, Any]]:
    """One row per environment and algorithm: each diagnostic's mean and std over the runs."""
    rows = []
    for env in cells.envs:
        for label in cells.labels:
            cell = cells.get(env, label)
            if cell is None or not cell.counted:
                continue
            row: dict[str, Any] = {"env": env, "algo": label, "n_seeds": len(cell.counted)}
            for name in DIAGNOSTIC_SUMMARIES:
                values = [v for run in cell.counted if (v := run_diagnostic(run, name)) is not None]
                row[f"{name}_mean"] = float(np.mean(values)) if values else None
                row[f"{name}_std"] = float(np.std(values, ddof=1)) if len(values) > 1 else None
            rows.append(row)
    return rows


def diagnostics_columns() -> tuple[str, ...]:
    """The columns of ``diagnostics.csv``."""
    stats_columns = [f"{n}_{s}" for n in DIAGNOSTIC_SUMMARIES for s in ("mean", "std")]
    return ("env", "algo", "n_seeds", *stats_columns)


def render_diagnostics(rows: list[dict[str, Any]]) -> str:
    """``diagnostics.md``: per environment, one row per algorithm, the logged diagnostics."""
    lines = ["# Diagnostics", "", DIAGNOSTICS_DEFINITION]
    for env in dict.fromkeys(row["env"] for row in rows):
        env_rows = [row for row in rows if row["env"] == env]
        names = [
            n for n in DIAGNOSTIC_SUMMARIES if any(r[f"{n}_mean"] is not None for r in env_rows)
        ]
        table = []
        for row in env_rows:
            texts = []
            for name in names:
                mean, std = row[f"{name}_mean"], row[f"{name}_std"]
                text = "" if mean is None else f"{mean:.3g}"
                texts.append(text if std is None or mean is None else f"{text} ± {std:.2g}")
            table.append([row["algo"], str(row["n_seeds"]), *texts])
        lines += ["", f"## {env}", "", markdown_table(["algo", "n", *names], table)]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- aggregates


@dataclass
class ScoreGroup:
    """Normalised final returns of one group of tasks: label -> task -> scores of its runs."""

    name: str
    normalisation: str
    scores: dict[str, dict[str, list[float]]]


def _counted_by_task(cells: Cells, envs: list[str]) -> dict[str, dict[str, list[float]]]:
    """label -> env -> raw final returns of the counted runs."""
    out: dict[str, dict[str, list[float]]] = {}
    for env in envs:
        for label in cells.labels:
            cell = cells.get(env, label)
            if cell is not None and cell.counted:
                out.setdefault(label, {})[env] = [r.final_return for r in cell.counted]
    return out


def normalised_groups(cells: Cells) -> tuple[list[ScoreGroup], list[str]]:
    """Per family (and MuJoCo+DMC together): normalised final returns, and notes.

    Atari games are human-normalised; a game missing from the reference table, and every other
    task, is min-max normalised with the lowest and highest final return of all counted runs on it
    (all algorithms and seeds). A task whose runs all have the same final return is left out.
    """
    notes: list[str] = []
    reference = atari_reference_scores()
    normalised: dict[str, dict[str, dict[str, list[float]]]] = {}  # family -> label -> env
    for family in cells.families():
        raw = _counted_by_task(cells, cells.envs_in(family))
        out: dict[str, dict[str, list[float]]] = {}
        for env in cells.envs_in(family):
            values = [v for by_env in raw.values() for v in by_env.get(env, [])]
            if not values:
                continue
            key = env_key(env)
            if family == "atari" and key in reference:
                _, random, human = reference[key]

                def transform(v: list[float], r: float = random, h: float = human) -> list[float]:
                    return [float(x) for x in stats.human_normalise(np.asarray(v), r, h)]

            else:
                if family == "atari":
                    notes.append(f"{env}: no reference scores, min-max normalised instead")
                low, high = min(values), max(values)
                if low == high:
                    notes.append(f"{env}: all final returns equal, left out of the aggregates")
                    continue

                def transform(v: list[float], lo: float = low, hi: float = high) -> list[float]:
                    return [float(x) for x in stats.min_max_normalise(v, lo, hi)]

            for label, by_env in raw.items():
                if env in by_env:
                    out.setdefault(label, {})[env] = transform(by_env[env])
        if out:
            normalised[family] = out
    groups = []
    for family, scores in normalised.items():
        how = "human-normalised" if family == "atari" else "min-max normalised per task"
        groups.append(ScoreGroup(family, how, scores))
    non_atari = [family for family in normalised if family != "atari"]
    if len(non_atari) > 1:
        merged: dict[str, dict[str, list[float]]] = {}
        for family in non_atari:
            for label, by_env in normalised[family].items():
                merged.setdefault(label, {}).update(by_env)
        groups.append(ScoreGroup("+".join(non_atari), "min-max normalised per task", merged))
    return groups, notes


def _mean_of_task_means(per_task: Sequence[np.ndarray]) -> np.ndarray:
    return np.stack([a.mean(axis=-1) for a in per_task], axis=-1).mean(axis=-1)


def _median_of_task_means(per_task: Sequence[np.ndarray]) -> np.ndarray:
    return np.median(np.stack([a.mean(axis=-1) for a in per_task], axis=-1), axis=-1)


def aggregate_rows(
    cells: Cells, reps: int = 5000, seed: int = 0
) -> tuple[list[dict[str, Any]], list[str]]:
    """Rows of ``aggregates.csv`` (:data:`AGGREGATE_COLUMNS`) and notes.

    Per group of tasks and label: IQM, mean and median of the normalised final returns of all runs
    with stratified-bootstrap 95% intervals; for Atari also the mean and median over games of the
    per-game mean human-normalised score; per SD-variant/baseline pair the probability of
    improvement over the common tasks (raw final returns: it does not depend on the normalisation).
    """
    groups, notes = normalised_groups(cells)
    rows: list[dict[str, Any]] = []
    for group in groups:
        for label in cells.labels:
            scores = group.scores.get(label)
            if not scores:
                continue
            n_runs = sum(len(v) for v in scores.values())
            metrics = dict(stats.AGGREGATE_STATISTICS)
            if group.name == "atari":
                metrics["hns_mean"] = _mean_of_task_means
                metrics["hns_median"] = _median_of_task_means
            for metric, statistic in metrics.items():
                rng = stats.make_rng(seed, f"{group.name}/{metric}/{label}")
                estimate, low, high = stats.stratified_bootstrap_ci(
                    scores, statistic, reps, rng=rng
                )
                rows.append(
                    {
                        "group": group.name,
                        "normalisation": group.normalisation,
                        "metric": metric,
                        "algo": label,
                        "estimate": estimate,
                        "ci_low": low,
                        "ci_high": high,
                        "n_tasks": len(scores),
                        "n_runs": n_runs,
                    }
                )
    families = cells.families()
    poi_groups = [(f, cells.envs_in(f)) for f in families]
    if len(families) > 1:
        poi_groups.append(("all", cells.envs))
    for name, envs in poi_groups:
        raw = _counted_by_task(cells, envs)
        for variant, baseline in cells.ordered_pairs():
            x, y = raw.get(variant, {}), raw.get(baseline, {})
            if not set(x) & set(y):
                continue
            rng = stats.make_rng(seed, f"{name}/poi/{variant}/{baseline}")
            estimate, low, high, n_tasks = stats.probability_of_improvement_ci(x, y, reps, rng=rng)
            common = set(x) & set(y)
            rows.append(
                {
                    "group": name,
                    "normalisation": "none (raw final returns)",
                    "metric": "probability_of_improvement",
                    "algo": variant,
                    "baseline": baseline,
                    "estimate": estimate,
                    "ci_low": low,
                    "ci_high": high,
                    "n_tasks": n_tasks,
                    "n_runs": sum(len(x[t]) + len(y[t]) for t in common),
                }
            )
    return rows, notes


def _interval_text(row: dict[str, Any], percent: bool = False) -> str:
    scale, unit = (100.0, "%") if percent else (1.0, "")
    e, lo, hi = (row[k] * scale for k in ("estimate", "ci_low", "ci_high"))
    digits = 0 if percent else 3
    return f"{e:.{digits}f}{unit} [{lo:.{digits}f}{unit}, {hi:.{digits}f}{unit}]"


def render_aggregates(rows: list[dict[str, Any]], notes: list[str], reps: int, seed: int) -> str:
    """``aggregates.md``."""
    lines = [
        "# Aggregate statistics",
        "",
        "Scores are the final returns of the runs (see `results.md`), normalised per task so that "
        "tasks can be pooled: Atari games are **human-normalised**, `(score - random) / (human - "
        "random)` with the reference scores of van Hasselt et al. 2016; MuJoCo and DMControl tasks "
        "are **min-max normalised** per task, `(score - min) / (max - min)` with the lowest and "
        "highest final return of all counted runs of that task (all algorithms and seeds), so 0 is "
        "the worst and 1 the best run of the report on that task.",
        "",
        "- **IQM**: interquartile mean of the normalised scores of all runs on all tasks of the "
        "group: the mean after dropping the lowest and the highest floor(n/4) of the n scores "
        "(`scipy.stats.trim_mean(x, 0.25)`). **mean**, **median**: of the same scores.",
        "- **P(X > Y)**, probability of improvement: for each task, the fraction of pairs (run of X, "
        "run of Y) in which X's final return is higher, ties counted half; averaged over the tasks "
        "that both algorithms ran. It does not depend on the normalisation. Above 0.5 with the "
        "lower end of its interval above 0.5: X is better than Y with confidence.",
        f"- Intervals: 95% percentile intervals of a stratified bootstrap ({reps} replicates, "
        "the runs of each task resampled with replacement separately), random generator seeded "
        f"with {seed} and the name of the statistic, so the report is deterministic.",
        "- Algorithms are comparable only over the same tasks: check `tasks`.",
    ]
    groups = list(dict.fromkeys(row["group"] for row in rows))
    for group in groups:
        group_rows = [row for row in rows if row["group"] == group]
        by_algo: dict[str, dict[str, dict[str, Any]]] = {}
        for row in group_rows:
            if row["metric"] != "probability_of_improvement":
                by_algo.setdefault(row["algo"], {})[row["metric"]] = row
        if by_algo:
            normalisation = next(iter(next(iter(by_algo.values())).values()))["normalisation"]
            lines += ["", f"## {group}: {normalisation}", ""]
            lines.append(
                markdown_table(
                    ["algo", "tasks", "runs", "IQM [95% CI]", "mean [95% CI]", "median [95% CI]"],
                    [
                        [
                            algo,
                            str(m["iqm"]["n_tasks"]),
                            str(m["iqm"]["n_runs"]),
                            *(_interval_text(m[k]) for k in ("iqm", "mean", "median")),
                        ]
                        for algo, m in by_algo.items()
                    ],
                )
            )
            if group == "atari":
                lines += [
                    "",
                    "### Atari: human-normalised score over games (as in the paper)",
                    "",
                    "Per game, the mean over seeds of the human-normalised final return; then the "
                    "mean and the median over games (percent).",
                    "",
                    markdown_table(
                        ["algo", "games", "mean HNS [95% CI]", "median HNS [95% CI]"],
                        [
                            [
                                algo,
                                str(m["hns_mean"]["n_tasks"]),
                                _interval_text(m["hns_mean"], percent=True),
                                _interval_text(m["hns_median"], percent=True),
                            ]
                            for algo, m in by_algo.items()
                        ],
                    ),
                ]
        poi = [row for row in group_rows if row["metric"] == "probability_of_improvement"]
        if poi:
            lines += ["", f"### {group}: probability of improvement", ""]
            lines.append(
                markdown_table(
                    ["pair", "tasks", "runs", "P(X > Y) [95% CI]"],
                    [
                        [
                            f"P({r['algo']} > {r['baseline']})",
                            str(r["n_tasks"]),
                            str(r["n_runs"]),
                            _interval_text(r),
                        ]
                        for r in poi
                    ],
                )
            )
    if not rows:
        lines += ["", "No counted runs: nothing to aggregate."]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- paper comparison


def render_paper_comparison(cells: Cells, aggregate: list[dict[str, Any]]) -> str | None:
    """``paper_comparison.md``, or ``None`` when no environment is one of the paper's tasks."""
    paper = paper_results()
    matched = [env for env in cells.envs if env_key(env) in paper]
    rows, pair_rows = [], []
    for env in matched:
        theirs = paper[env_key(env)]
        for label in cells.labels:
            cell = cells.get(env, label)
            column = PAPER_COLUMNS.get(cell.runs[0].algo) if cell else None
            if cell is None or cell.mean is None or column not in theirs:
                continue
            ours = format_number(cell.mean)
            if cell.std is not None:
                ours += f" ± {format_number(cell.std, like=cell.mean)}"
            ratio = f"{cell.mean / theirs[column]:.2f}" if theirs[column] else "—"
            frames = "—" if cell.frames_max is None else f"{cell.frames_max:,.0f}"
            rows.append(
                [env, label, column, ours, str(len(cell.counted)), frames, f"{theirs[column]:g}"]
                + [ratio]
            )
        for variant, baseline in cells.ordered_pairs():
            a, b = cells.get(env, variant), cells.get(env, baseline)
            if not (a and b and a.mean is not None and b.mean is not None):
                continue
            ca, cb = PAPER_COLUMNS.get(a.runs[0].algo), PAPER_COLUMNS.get(b.runs[0].algo)
            if ca not in theirs or cb not in theirs:
                continue
            ours_better, paper_better = a.mean > b.mean, theirs[ca] > theirs[cb]
            pair_rows.append(
                [
                    env,
                    f"{variant} vs {baseline}",
                    "yes" if ours_better else "no",
                    "yes" if paper_better else "no",
                    "yes" if ours_better == paper_better else "**no**",
                ]
            )
    if not rows:
        return None
    lines = [
        "# Comparison with the paper",
        "",
        "Our final returns (see `results.md`) beside the paper's tables (Lin et al., mean over 10 "
        "seeds). The paper's numbers are most likely at **10M frames** per run (its task files run "
        "10M timesteps; its Atari table says 10M samples): a run with fewer frames is expected to "
        "be lower, so compare the sign of the SD-vs-baseline difference rather than the values. "
        "`sd_espo` (full batch, the release) and `sd_espo_mb` (minibatch 64, the table) both stand "
        "for the paper's SD-ESPO.",
        "",
        markdown_table(
            ["env", "algo", "paper column", "ours", "seeds", "frames", "paper", "ours / paper"],
            rows,
        ),
    ]
    if pair_rows:
        agree = sum(row[-1] == "yes" for row in pair_rows)
        lines += [
            "",
            "## Does sample dropout help, here and in the paper?",
            "",
            f"Same answer on {agree} of {len(pair_rows)} environment/pair combinations.",
            "",
            markdown_table(
                ["env", "pair", "SD better (ours)", "SD better (paper)", "agree"], pair_rows
            ),
        ]
    hns = [row for row in aggregate if row["group"] == "atari" and row["metric"] == "hns_mean"]
    if hns:
        medians = {
            row["algo"]: row
            for row in aggregate
            if row["group"] == "atari" and row["metric"] == "hns_median"
        }
        hns_rows = []
        for row in hns:
            algo = row["algo"]
            cell = next(c for c in cells.cells.values() if c.label == algo)
            column = PAPER_COLUMNS.get(cell.runs[0].algo)
            if column is None:
                continue
            hns_rows.append(
                [
                    algo,
                    str(row["n_tasks"]),
                    f"{100 * row['estimate']:.0f}%",
                    f"{PAPER_ATARI_HNS['mean'][column]:g}%",
                    f"{100 * medians[algo]['estimate']:.0f}%",
                    f"{PAPER_ATARI_HNS['median'][column]:g}%",
                ]
            )
        if hns_rows:
            lines += [
                "",
                "## Atari human-normalised scores",
                "",
                "The paper's values are over its 49 games; ours over the games we ran.",
                "",
                markdown_table(
                    [
                        "algo",
                        "games",
                        "mean (ours)",
                        "mean (paper)",
                        "median (ours)",
                        "median (paper)",
                    ],
                    hns_rows,
                ),
            ]
    return "\n".join(lines) + "\n"
