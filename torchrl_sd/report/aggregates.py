"""``aggregates.md``/``.csv``: the groups of tasks and their normalised final returns."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pandas as pd

from torchrl_sd.report import stats
from torchrl_sd.report.cells import Cells, atari_reference_scores, env_key
from torchrl_sd.report.tables import frame, interval_text, markdown, method_note

AGGREGATE_COLUMNS: tuple[str, ...] = tuple(
    "group normalisation metric algo baseline estimate ci_low ci_high n_tasks n_runs".split()
)
#: The statistics of :data:`~torchrl_sd.report.stats.AGGREGATE_STATISTICS` per group of tasks.
GROUP_METRICS: tuple[str, ...] = ("iqm", "mean", "median")
POI = "probability_of_improvement"
MIN_MAX = "min-max normalised per task"
#: A group of tasks: its name, normalisation and scores (label -> task -> scores of its runs).
ScoreGroup = tuple[str, str, dict[str, dict[str, list[float]]]]


def normalised_groups(cells: Cells) -> tuple[list[ScoreGroup], list[str]]:
    """Per family (and MuJoCo+DMC together) the normalised final returns, and notes."""
    notes: list[str] = []
    reference = atari_reference_scores()
    groups = []
    for family in cells.families():
        raw = cells.finals_by_task(cells.envs_in(family))
        out: dict[str, dict[str, list[float]]] = {}
        for env in cells.envs_in(family):
            values = [v for by_env in raw.values() for v in by_env.get(env, [])]
            if not values:
                continue
            if family == "atari" and env_key(env) in reference:
                _, low, high = reference[env_key(env)]  # random and human
            else:
                if family == "atari":
                    notes.append(f"{env}: no reference scores, min-max normalised instead")
                low, high = min(values), max(values)
                if low == high:
                    notes.append(f"{env}: all final returns equal, left out of the aggregates")
                    continue
            for label, by_env in raw.items():
                if env in by_env:
                    out.setdefault(label, {})[env] = [(v - low) / (high - low) for v in by_env[env]]
        if out:
            groups.append((family, "human-normalised" if family == "atari" else MIN_MAX, out))
    non_atari = [group for group in groups if group[0] != "atari"]
    if len(non_atari) > 1:
        merged: dict[str, dict[str, list[float]]] = {}
        for _, _, scores in non_atari:
            for label, by_env in scores.items():
                merged.setdefault(label, {}).update(by_env)
        groups.append(("+".join(g[0] for g in non_atari), MIN_MAX, merged))
    return groups, notes


def aggregate_table(
    cells: Cells, reps: int = 5000, seed: int = 0, versus: Sequence[tuple[str, str]] = ()
) -> tuple[pd.DataFrame, list[str]]:
    """Rows of ``aggregates.csv`` and notes (docs/reports.md, "Files written")."""
    groups, notes = normalised_groups(cells)
    compared = cells.ordered_pairs()
    for pair in versus:
        missing = [label for label in pair if label not in cells.labels]
        if missing:
            notes.append(f"--versus {pair[0]}:{pair[1]}: no run labelled {', '.join(missing)}")
        elif pair not in compared:
            compared.append(pair)
    rows: list[dict[str, Any]] = []
    for name, normalisation, by_label in groups:
        for label in (la for la in cells.labels if by_label.get(la)):
            scores = by_label[label]
            for metric in GROUP_METRICS:
                estimate, low, high = stats.aggregate_interval(scores, metric, reps, seed)
                rows.append(
                    {"group": name, "normalisation": normalisation, "metric": metric}
                    | {"algo": label, "estimate": estimate, "ci_low": low, "ci_high": high}
                    | {"n_tasks": len(scores), "n_runs": sum(len(v) for v in scores.values())}
                )
    poi_groups = [(f, cells.envs_in(f)) for f in cells.families()]
    poi_groups += [("all", cells.envs)] * (len(cells.families()) > 1)
    poi_groups += [(env, [env]) for env in cells.envs] * (len(cells.envs) > 1)
    for name, envs in poi_groups:
        raw = cells.finals_by_task(envs)
        for variant, baseline in compared:
            x, y = raw.get(variant, {}), raw.get(baseline, {})
            if common := set(x) & set(y):
                estimate, low, high, n_tasks = stats.probability_of_improvement(x, y, reps, seed)
                rows.append(
                    {"group": name, "normalisation": "none (raw final returns)", "metric": POI}
                    | {"algo": variant, "baseline": baseline, "estimate": estimate}
                    | {"ci_low": low, "ci_high": high, "n_tasks": n_tasks}
                    | {"n_runs": sum(len(x[t]) + len(y[t]) for t in common)}
                )
    return frame(rows, AGGREGATE_COLUMNS), notes


def _interval(row: dict[str, Any]) -> str:
    return interval_text("{:.3f}".format, row["estimate"], row["ci_low"], row["ci_high"])


#: The tables of ``aggregates.md``: a group's metrics per algorithm, and P(X > Y) per pair.
GROUP_TABLE = {
    "algo": lambda m: m["iqm"]["algo"],
    "tasks": lambda m: str(m["iqm"]["n_tasks"]),
    "runs": lambda m: str(m["iqm"]["n_runs"]),
} | {
    f"{name} [95% CI]": lambda m, key=key: _interval(m[key])
    for name, key in (("IQM", "iqm"), ("mean", "mean"), ("median", "median"))
}
POI_TABLE = {
    "pair": lambda r: f"P({r['algo']} > {r['baseline']})",
    "tasks": lambda r: str(r["n_tasks"]),
    "runs": lambda r: str(r["n_runs"]),
    "P(X > Y) [95% CI]": _interval,
}


def render_aggregates(table: pd.DataFrame, notes: list[str], reps: int, seed: int) -> str:
    """``aggregates.md``."""
    lines = ["# Aggregate statistics", "", method_note(reps, seed)]
    for group in dict.fromkeys(table["group"]):
        rows = table[table["group"] == group]
        by_algo: dict[str, dict[str, dict[str, Any]]] = {}
        for row in (r for r in rows.to_dict("records") if r["metric"] != POI):
            by_algo.setdefault(row["algo"], {})[row["metric"]] = row
        if by_algo:
            normalisation = next(iter(by_algo.values()))["iqm"]["normalisation"]
            metrics = markdown(pd.DataFrame(list(by_algo.values())), GROUP_TABLE)
            lines += ["", f"## {group}: {normalisation}", "", metrics]
        if len(poi := rows[rows["metric"] == POI]):
            lines += ["", f"### {group}: probability of improvement", "", markdown(poi, POI_TABLE)]
    if not len(table):
        lines += ["", "No counted runs: nothing to aggregate."]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"
