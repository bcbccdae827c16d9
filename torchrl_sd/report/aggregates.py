"""Aggregate statistics over tasks: normalised scores, IQM, probability of improvement, profiles.

The estimators and their stratified-bootstrap intervals are rliable's
(:mod:`torchrl_sd.report.stats`); this module chooses the groups of tasks, normalises the final
returns and writes ``aggregates.md``/``aggregates.csv``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from torchrl_sd.report import prose, stats
from torchrl_sd.report.cells import Cells, counted_by_task
from torchrl_sd.report.formatting import estimate_interval_text, markdown_table
from torchrl_sd.report.reference import atari_reference_scores, env_key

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

#: The report's metric -> the statistic of :data:`~torchrl_sd.report.stats.AGGREGATE_STATISTICS`.
#: ``hns_*`` (Atari only) are the mean and median over games of the per-game mean, as in the paper.
GROUP_METRICS: dict[str, str] = {"iqm": "iqm", "mean": "mean", "median": "median"}
ATARI_METRICS: dict[str, str] = {
    "hns_mean": "mean_of_task_means",
    "hns_median": "median_of_task_means",
}

#: Thresholds of a performance profile: this many, evenly spaced over the group's score range.
PROFILE_POINTS = 101


@dataclass
class ScoreGroup:
    """Normalised final returns of one group of tasks: label -> task -> scores of its runs."""

    name: str
    normalisation: str
    scores: dict[str, dict[str, list[float]]]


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
        raw = counted_by_task(cells, cells.envs_in(family))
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


def aggregate_rows(
    cells: Cells,
    reps: int = 5000,
    seed: int = 0,
    versus: Sequence[tuple[str, str]] = (),
) -> tuple[list[dict[str, Any]], list[str]]:
    """Rows of ``aggregates.csv`` (:data:`AGGREGATE_COLUMNS`) and notes.

    Per group of tasks and label: IQM, mean and median of the normalised final returns of all runs
    with stratified-bootstrap 95% intervals; for Atari also the mean and median over games of the
    per-game mean human-normalised score; per SD-variant/baseline pair the probability of
    improvement over the common tasks (raw final returns: it does not depend on the normalisation),
    and the same for each further ``(label, other label)`` pair of ``versus`` (a criterion against
    the fixed threshold, say); where there is more than one task, the same again on each task
    alone (group: the task).
    """
    groups, notes = normalised_groups(cells)
    compared = cells.ordered_pairs()
    for pair in versus:
        missing = [label for label in pair if label not in cells.labels]
        if missing:
            notes.append(f"--versus {pair[0]}:{pair[1]}: no run labelled {', '.join(missing)}")
        elif pair not in compared:
            compared.append(pair)
    rows: list[dict[str, Any]] = []
    for group in groups:
        metrics = GROUP_METRICS | (ATARI_METRICS if group.name == "atari" else {})
        for label in cells.labels:
            scores = group.scores.get(label)
            if not scores:
                continue
            n_runs = sum(len(v) for v in scores.values())
            for metric, statistic in metrics.items():
                estimate, low, high = stats.aggregate_interval(
                    scores, statistic, reps, seed, name=f"{group.name}/{metric}/{label}"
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
    if len(cells.envs) > 1:
        poi_groups += [(env, [env]) for env in cells.envs]
    for name, envs in poi_groups:
        raw = counted_by_task(cells, envs)
        for variant, baseline in compared:
            x, y = raw.get(variant, {}), raw.get(baseline, {})
            common = set(x) & set(y)
            if not common:
                continue
            estimate, low, high, n_tasks = stats.probability_of_improvement(
                x, y, reps, seed, name=f"{name}/poi/{variant}/{baseline}"
            )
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


@dataclass
class Profile:
    """The performance profile of one label in one group of tasks."""

    group: str
    normalisation: str
    label: str
    n_tasks: int
    n_runs: int
    thresholds: np.ndarray
    fraction: np.ndarray
    band_low: np.ndarray
    band_high: np.ndarray


def performance_profiles(cells: Cells, reps: int = 5000, seed: int = 0) -> list[Profile]:
    """Per group of tasks and label: the performance profile of the normalised final returns.

    The thresholds span the group's range of normalised scores (all labels), so the profiles of
    one group share their axis.
    """
    groups, _ = normalised_groups(cells)
    profiles = []
    for group in groups:
        everything = [v for by_env in group.scores.values() for vs in by_env.values() for v in vs]
        thresholds = np.linspace(min(everything), max(everything), PROFILE_POINTS)
        for label in cells.labels:
            scores = group.scores.get(label)
            if not scores:
                continue
            fraction, low, high = stats.performance_profile(
                scores, thresholds, reps, seed, name=f"{group.name}/profile/{label}"
            )
            n_runs = sum(len(v) for v in scores.values())
            profiles.append(
                Profile(
                    group.name,
                    group.normalisation,
                    label,
                    len(scores),
                    n_runs,
                    thresholds,
                    fraction,
                    low,
                    high,
                )
            )
    return profiles


def render_aggregates(rows: list[dict[str, Any]], notes: list[str], reps: int, seed: int) -> str:
    """``aggregates.md``."""
    lines = [
        "# Aggregate statistics",
        "",
        prose.AGGREGATES_NORMALISATION,
        "",
        prose.AGGREGATES_IQM,
        prose.AGGREGATES_POI,
        prose.AGGREGATES_INTERVALS.format(reps=reps, seed=seed),
        prose.AGGREGATES_TASKS,
    ]
    for group in dict.fromkeys(row["group"] for row in rows):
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
                            *(estimate_interval_text(m[k]) for k in ("iqm", "mean", "median")),
                        ]
                        for algo, m in by_algo.items()
                    ],
                )
            )
            if group == "atari":
                lines += [
                    "",
                    prose.AGGREGATES_HNS_TITLE,
                    "",
                    prose.AGGREGATES_HNS,
                    "",
                    markdown_table(
                        ["algo", "games", "runs", "mean HNS [95% CI]", "median HNS [95% CI]"],
                        [
                            [
                                algo,
                                str(m["hns_mean"]["n_tasks"]),
                                str(m["hns_mean"]["n_runs"]),
                                estimate_interval_text(m["hns_mean"], percent=True),
                                estimate_interval_text(m["hns_median"], percent=True),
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
                            estimate_interval_text(r),
                        ]
                        for r in poi
                    ],
                )
            )
    if not rows:
        lines += ["", prose.AGGREGATES_NONE]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"
