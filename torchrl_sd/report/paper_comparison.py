"""The comparison with the paper: our final returns beside the paper's tables."""

from __future__ import annotations

import pandas as pd

from torchrl_sd.report import prose
from torchrl_sd.report.cells import Cells
from torchrl_sd.report.formatting import markdown, mean_interval_text
from torchrl_sd.report.reference import PAPER_ATARI_HNS, PAPER_COLUMNS, env_key, paper_results

RETURNS_HEADER = ["env", "algo", "paper column", "ours [95% CI]", "n", "frames", "paper"]
PAIRS_HEADER = ["env", "pair", "SD better (ours)", "SD better (paper)", "agree"]
HNS_HEADER = ["algo", "games", "mean (ours)", "mean (paper)", "median (ours)", "median (paper)"]


def render_paper_comparison(cells: Cells, aggregate: pd.DataFrame) -> str | None:
    """``paper_comparison.md``, or ``None`` when no environment is one of the paper's tasks."""
    paper = paper_results()
    column = {c.label: PAPER_COLUMNS.get(c.runs[0].algo) for c in cells.in_order()}
    rows, pairs = [], []
    for env in (env for env in cells.envs if env_key(env) in paper):
        theirs = paper[env_key(env)]
        for cell in cells.in_order([env]):
            paper_value = theirs.get(column[cell.label])
            if cell.mean is None or paper_value is None:
                continue
            rows.append(
                [env, cell.label, column[cell.label]]
                + [mean_interval_text(cell.mean, cell.ci_low, cell.ci_high), str(len(cell.counted))]
                + [
                    "—" if cell.frames_max is None else f"{cell.frames_max:,.0f}",
                    f"{paper_value:g}",
                ]
                + [f"{cell.mean / paper_value:.2f}" if paper_value else "—"]
            )
        for variant, baseline in cells.ordered_pairs():
            a, b = cells.get(env, variant), cells.get(env, baseline)
            if not (a and b and a.mean is not None and b.mean is not None):
                continue
            if column[variant] not in theirs or column[baseline] not in theirs:
                continue
            ours, in_paper = a.mean > b.mean, theirs[column[variant]] > theirs[column[baseline]]
            pairs.append(
                [env, f"{variant} vs {baseline}", "yes" if ours else "no"]
                + ["yes" if in_paper else "no", "yes" if ours == in_paper else "**no**"]
            )
    if not rows:
        return None
    table = pd.DataFrame(rows, columns=[*RETURNS_HEADER, "ours / paper"])
    lines = ["# Comparison with the paper", "", prose.PAPER_COMPARISON, "", markdown(table)]
    if pairs:
        agree = sum(row[-1] == "yes" for row in pairs)
        lines += [
            "",
            prose.PAPER_PAIRS_TITLE,
            "",
            prose.PAPER_PAIRS.format(agree=agree, total=len(pairs)),
        ]
        lines += ["", markdown(pd.DataFrame(pairs, columns=PAIRS_HEADER))]
    atari = aggregate[aggregate["group"] == "atari"].set_index(["metric", "algo"])["estimate"]
    hns = [
        [algo, str(n_tasks), f"{100 * atari['hns_mean', algo]:.0f}%"]
        + [f"{PAPER_ATARI_HNS['mean'][column[algo]]:g}%", f"{100 * atari['hns_median', algo]:.0f}%"]
        + [f"{PAPER_ATARI_HNS['median'][column[algo]]:g}%"]
        for algo, n_tasks, metric in aggregate[["algo", "n_tasks", "metric"]].itertuples(
            index=False
        )
        if metric == "hns_mean" and column.get(algo) is not None
    ]
    if hns:
        lines += ["", "## Atari human-normalised scores", "", prose.PAPER_HNS, ""]
        lines.append(markdown(pd.DataFrame(hns, columns=HNS_HEADER)))
    return "\n".join(lines) + "\n"
