"""The comparison with the paper: our final returns beside the paper's tables."""

from __future__ import annotations

from typing import Any

from torchrl_sd.report import prose
from torchrl_sd.report.cells import Cells
from torchrl_sd.report.formatting import markdown_table, mean_interval_text
from torchrl_sd.report.reference import PAPER_ATARI_HNS, PAPER_COLUMNS, env_key, paper_results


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
            ours = mean_interval_text(cell.mean, cell.ci_low, cell.ci_high)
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
        prose.PAPER_COMPARISON,
        "",
        markdown_table(
            [
                "env",
                "algo",
                "paper column",
                "ours [95% CI]",
                "n",
                "frames",
                "paper",
                "ours / paper",
            ],
            rows,
        ),
    ]
    if pair_rows:
        agree = sum(row[-1] == "yes" for row in pair_rows)
        lines += [
            "",
            prose.PAPER_PAIRS_TITLE,
            "",
            prose.PAPER_PAIRS.format(agree=agree, total=len(pair_rows)),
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
                prose.PAPER_HNS,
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
