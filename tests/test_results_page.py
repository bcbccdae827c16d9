"""The tables and quoted figures of docs/results.md against the committed reports they come from.

A study section includes its report's own table (``tables/<name>.md``); each table is declared
below with its report, and every cell of it is formatted again from that report's csv files and
compared, so a report that wrote a wrong digit fails. Each figure the prose quotes is declared
with where it stands (:data:`QUOTES`). No project code is imported: the page is checked against
the committed files alone.
"""

from __future__ import annotations

import csv
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGE = DOCS / "results.md"
RESULTS = DOCS / "results"
NONE = "—"  # a cell with nothing to show (no such pair in the report)


@cache
def read_csv(path: Path) -> tuple[dict[str, str], ...]:
    with path.open(newline="") as f:
        return tuple(csv.DictReader(f))


def page_lines(page: Path) -> list[str]:
    """The page's lines, each MyST ``{include}`` block replaced by the lines of the file it
    names (a path relative to the page)."""
    lines = page.read_text().splitlines()
    out: list[str] = []
    for number, line in enumerate(lines):
        included = re.fullmatch(r"```\{include\} (\S+)", line)
        if included:
            assert lines[number + 1] == "```", (page, line)
            out += (page.parent / included.group(1)).read_text().splitlines()
        elif not (line == "```" and re.match(r"```\{include\}", lines[number - 1])):
            out.append(line)
    return out


@cache
def page_sections(page: Path = PAGE) -> dict[str, list[str]]:
    """A page's lines under each MyST label ``(label)=``, up to the next label."""
    sections: dict[str, list[str]] = {}
    lines: list[str] = sections.setdefault("", [])
    for line in page_lines(page):
        label = re.fullmatch(r"\(([a-z0-9-]+)\)=", line)
        lines = sections.setdefault(label.group(1), []) if label else lines
        lines.append(line)
    return sections


def page_tables(label: str) -> list[list[list[str]]]:
    """The Markdown tables of a section: each a list of rows of stripped cells, heading first."""
    tables: list[list[list[str]]] = []
    previous = ""
    for line in page_sections()[label]:
        if line.startswith("|"):
            if not previous.startswith("|"):
                tables.append([])
            if not re.fullmatch(r"\|( ?-+ ?\|)+", line.replace(":", "")):
                cells = re.split(r"(?<!\\)\|", line.strip()[1:-1])
                tables[-1].append([cell.strip() for cell in cells])
        previous = line
    return tables


# --------------------------------------------------------------- how the page writes a number


def thousands(value: float, digits: int) -> str:
    return f"{value:,.{digits}f}"


def three(value: str) -> str:
    """Three significant digits, trailing zeros kept (0.200, 0.0455)."""
    return f"{float(value):#.3g}"


def return_cell(result: dict[str, str], runs: list[float], digits: int) -> str:
    """Mean [95% CI] from 5 seeds on; with fewer, the mean and the seeds' range (no CI)."""
    mean = thousands(float(result["mean"]), digits)
    n = int(result["n_seeds"])
    assert n == len(runs), (result, runs)
    if n == 1:
        return mean
    if n < 5:
        low, high = (thousands(value, digits) for value in (min(runs), max(runs)))
        return f"{mean} (range {low}–{high})"
    low, high = (thousands(float(result[key]), digits) for key in ("ci_low", "ci_high"))
    return f"{mean} [{low}, {high}]"


def kept_cell(kept: float) -> str:
    """1 when nothing was dropped; above 0.999 as 1 minus the dropped share (1 − 9.9e-4)."""
    if kept == 1:
        return "1"
    if kept > 0.999:
        mantissa, exponent = f"{1 - kept:.1e}".split("e")
        return f"1 − {mantissa}e{int(exponent)}"
    return f"{kept:.4f}"


def probability_cell(row: dict[str, str]) -> str:
    estimate, low, high = (float(row[key]) for key in ("estimate", "ci_low", "ci_high"))
    return f"{estimate:.2f} [{low:.2f}, {high:.2f}]"


def log_range(diagnostics: dict[str, str], suffix: str) -> str:
    high, low = (float(diagnostics[f"log_ratio_{k}{suffix}_mean"]) for k in ("max", "min"))
    return f"{high:.3f} / {low:.3f}"


# ------------------------------------------------------------------------ the study tables


@dataclass(frozen=True)
class Row:
    """What one table row is formatted from."""

    env: str
    algo: str
    result: dict[str, str]
    diagnostics: dict[str, str]
    seeds: list[float]
    report: Path

    def probability(self, baseline: str | None) -> str:
        if baseline is None:
            return NONE
        pairs = [
            r
            for r in read_csv(self.report / "aggregates.csv")
            if r["metric"] == "probability_of_improvement"
            and (r["algo"], r["baseline"]) == (self.algo, baseline)
        ]
        # the task's own group; a report of one task has only its family's (mujoco, dmc)
        rows = [r for r in pairs if r["group"] == self.env] or [
            r for r in pairs if r["n_tasks"] == "1"
        ]
        assert len(rows) <= 1, rows
        return probability_cell(rows[0]) if rows else NONE


Cell = Callable[[Row], str]


def versus(baseline: str | Callable[[str, str], str | None]) -> Cell:
    """P(row > baseline) on the row's task alone; a callable picks the baseline by env, algo."""

    def cell(row: Row) -> str:
        picked = baseline(row.env, row.algo) if callable(baseline) else baseline
        return row.probability(None if picked == row.algo else picked)

    return cell


#: What each column heading means; a table's own columns override these.
COLUMNS: dict[str, Cell] = {
    "task": lambda row: row.env,
    "n": lambda row: row.result["n_seeds"],
    "final evaluation return": lambda row: thousands(float(row.result["eval_mean"]), 0),
    "kept fraction": lambda row: kept_cell(float(row.diagnostics["kept_fraction_mean"])),
    "steps per iteration": lambda row: f"{float(row.diagnostics['early_stop_step_mean']):#.4g}",
    "surrogate variance": lambda row: f"{float(row.diagnostics['surrogate_variance_mean']):.3f}",
    r"mean \|r − 1\|": lambda row: three(row.diagnostics["ratio_deviation_mean"]),
    r"mean \|r − 1\| after the step": lambda row: three(
        row.diagnostics["ratio_deviation_after_mean"]
    ),
    "log r max / min": lambda row: log_range(row.diagnostics, ""),
    "log r max / min after the step": lambda row: log_range(row.diagnostics, "_after"),
}


@dataclass(frozen=True)
class Table:
    """A table of a page section: its report, and the report algorithm of each algorithm cell."""

    label: str
    report: str
    algos: dict[str, str]
    columns: dict[str, Cell] = field(default_factory=dict)
    digits: int = 0  # of the returns
    index: int = 0  # which table of the section
    included: bool = True  # the page includes the report's own table (tables/<name>.md)

    def rows(self) -> dict[tuple[str, str], Row]:
        report = RESULTS / self.report
        diagnostics = {(r["env"], r["algo"]): r for r in read_csv(report / "diagnostics.csv")}
        runs = read_csv(report / "runs.csv")
        rows = {}
        for result in read_csv(report / "results.csv"):
            key = (result["env"], result["algo"])
            seeds = sorted(
                (int(r["seed"]), float(r["final_return"]))
                for r in runs
                if (r["env"], r["algo"]) == key and r["counted"] == "true"
            )
            assert [s for s, _ in seeds] == list(range(len(seeds))), (key, seeds)
            rows[key] = Row(*key, result, diagnostics.get(key, {}), [v for _, v in seeds], report)
        return rows


def final_return(digits: int) -> Cell:
    return lambda row: return_cell(row.result, row.seeds, digits)


def seeds_cell(digits: int) -> Cell:
    """Each seed's final return, by seed, at the table's digits."""
    return lambda row: "; ".join(thousands(v, digits) for v in row.seeds)


def same_threshold(baseline: str) -> Callable[[str, str], str]:
    """The baseline column split by the same key value as the row (``sd_trpo[x]`` → ``trpo[x]``)."""
    return lambda env, algo: baseline + algo[algo.index("[") :]


TABLES = [
    Table(
        "criteria-1m",
        "main1m/report",
        {f"`{a}`": a for a in ("ppo", "sd_ppo", "sd_ppo_quantile", "sd_ppo_variance")},
        {"P(> PPO)": versus("ppo"), "P(> SD-PPO)": versus("sd_ppo")},
    ),
    Table(
        "baseline-1m",
        "main1m/report_baseline",
        {"`ppo`, the recipe": "ppo", "`single_file_ppo`": "single_file_ppo"},
        {"P(> the recipe)": versus("ppo")},
    ),
    Table(
        "espo-mb-1m",
        "main1m/controls/report_espo_mb",
        {
            "`espo_mb` (0.25)": "espo_mb[early_stop_delta=0.25]",
            "`sd_espo_mb` (0.25)": "sd_espo_mb[early_stop_delta=0.25]",
            "the control, `espo_mb` (0.42)": "espo_mb[early_stop_delta=0.42]",
            "the control, `espo_mb` (0.57)": "espo_mb[early_stop_delta=0.57]",
        },
        {
            "P(> ESPO)": versus("espo_mb[early_stop_delta=0.25]"),
            "P(> the control)": versus(
                lambda env, algo: (
                    "espo_mb[early_stop_delta=0.42]"
                    if env.startswith("HalfCheetah")
                    else "espo_mb[early_stop_delta=0.57]"
                )
            ),
        },
    ),
    Table(
        "espo-1m",
        "main1m/report_espo",
        {"`espo`": "espo", "`sd_espo`": "sd_espo"},
        {"P(> ESPO)": versus("espo")},
    ),
    Table(
        "trpo-1m",
        "main1m/controls/report_trpo",
        {
            f"`{a}` ({kl})": f"{a}[max_kl={kl}]"
            for a in ("trpo", "sd_trpo")
            for kl in ("0.01", "0.001")
        },
        {
            "P(> TRPO)": versus(same_threshold("trpo")),
            # TRPO's diagnostics are taken after the accepted step, in the plain columns
            "surrogate variance after the step": COLUMNS["surrogate variance"],
            r"mean \|r − 1\| after the step": COLUMNS[r"mean \|r − 1\|"],
            "log r max / min after the step": COLUMNS["log r max / min"],
        },
    ),
    Table(
        "dmc-1m",
        "dmc1m/report",
        {"`ppo`": "ppo", "`sd_ppo` (δ 0.5)": "sd_ppo"},
        {"P(> PPO)": versus("ppo")},
        digits=1,
    ),
    Table(
        "ablation-1m",
        "main1m/report_ablation",
        {
            "ESPO, `espo_mb`": "espo_mb[side=both]",
            "SD-ESPO, both sides": "sd_espo_mb[side=both]",
            "LSD-ESPO, left": "sd_espo_mb[side=left]",
            "RSD-ESPO, right": "sd_espo_mb[side=right]",
        },
        {
            # SD-ESPO against ESPO is the ESPO-control table's pair
            "P(> ESPO)": versus(
                lambda env, algo: None if algo == "sd_espo_mb[side=both]" else "espo_mb[side=both]"
            ),
            "P(> LSD-ESPO)": versus("sd_espo_mb[side=left]"),
            "P(> RSD-ESPO)": versus("sd_espo_mb[side=right]"),
        },
    ),
    Table(
        "delta-1m",
        "main1m/report_delta",
        {"`ppo`": "ppo"} | {f"δ {d}": f"sd_ppo[delta={d}]" for d in ("0.1", "0.25", "0.5", "1.0")},
        {
            # delta 1.0 against PPO is the criteria table's pair: each pair's P once
            "P(> PPO)": versus(lambda env, algo: None if algo == "sd_ppo[delta=1.0]" else "ppo"),
            "P(> δ 1.0)": versus("sd_ppo[delta=1.0]"),
        },
    ),
    Table("main10m", "main10m/report", {"`ppo`": "ppo", "`sd_ppo`": "sd_ppo"}, included=False),
]


@pytest.mark.parametrize("table", TABLES, ids=lambda table: table.label)
def test_each_study_table_is_its_committed_report(table: Table):
    """Every cell of the table, formatted again from the report; every report row once; and
    the page includes the report's file rather than a copy."""
    if table.included:
        include = f"```{{include}} results/{table.report}/tables/"
        parts = re.split(r"^\(([a-z0-9-]+)\)=$", PAGE.read_text(), flags=re.MULTILINE)
        assert include in dict(zip(parts[1::2], parts[2::2], strict=True))[table.label], include
    heading, *lines = page_tables(table.label)[table.index]
    seeds = {"seeds' final returns": seeds_cell(table.digits)}
    columns = COLUMNS | {"final return": final_return(table.digits)} | seeds | table.columns
    unknown = [name for name in heading if name not in columns and name != "algorithm"]
    assert not unknown, f"columns no test checks: {unknown}"
    rows = table.rows()
    seen = []
    for cells in lines:
        line = dict(zip(heading, cells, strict=True))
        key = (line["task"], table.algos[line["algorithm"]])
        row = rows[key]
        for name, cell in line.items():
            if name != "algorithm":
                assert cell == columns[name](row), (key, name, cell, columns[name](row))
        seen.append(key)
    shown = set(table.algos.values())  # a report may hold algorithms another section reads
    assert sorted(seen) == sorted(key for key in rows if key[1] in shown), "each row once"


# ------------------------------------------------------------- the 10M runs, part by part

PARTS = {
    "frames": lambda ppo, sd: f"{int(ppo['part']) - 1}–{ppo['part']}M",
    "SD-PPO kept": lambda ppo, sd: kept_cell(float(sd["kept_fraction_mean"])),
    "SD-PPO least kept": lambda ppo, sd: kept_cell(float(sd["kept_fraction_min"])),
    "SD-PPO iterations dropping": lambda ppo, sd: (
        f"{sd['iterations_dropping']} of {sd['iterations']}"
    ),
    "PPO ratio max": lambda ppo, sd: three(ppo["ratio_max_max"]),
    "SD-PPO ratio max": lambda ppo, sd: three(sd["ratio_max_max"]),
    "SD-PPO ratio max after the step": lambda ppo, sd: three(sd["ratio_max_after_max"]),
}


@pytest.mark.parametrize(("index", "env"), [(1, "HalfCheetah"), (2, "Walker2d")])
def test_the_10m_tables_by_part_are_the_committed_report(index: int, env: str):
    """Each tenth of the 10M-frame runs: the report's dropout_over_training.csv."""
    heading, *lines = page_tables("main10m")[index]
    assert set(heading) <= set(PARTS), heading
    parts = read_csv(RESULTS / "main10m" / "report" / "dropout_over_training.csv")
    by_algo = {
        algo: [p for p in parts if (p["env"], p["algo"], p["seed"]) == (f"{env}-v5", algo, "0")]
        for algo in ("ppo", "sd_ppo")
    }
    assert len(lines) == len(by_algo["ppo"]) == len(by_algo["sd_ppo"]) == 10
    for cells, ppo, sd in zip(lines, by_algo["ppo"], by_algo["sd_ppo"], strict=True):
        for name, cell in zip(heading, cells, strict=True):
            assert cell == PARTS[name](ppo, sd), (env, ppo["part"], name, cell)


# ------------------------------------------------------------ the figures the claims quote


def probability(report: str, group: str, algo: str, baseline: str) -> str:
    (row,) = [
        r
        for r in read_csv(RESULTS / report / "aggregates.csv")
        if r["metric"] == "probability_of_improvement"
        and (r["group"], r["algo"], r["baseline"]) == (group, algo, baseline)
    ]
    return probability_cell(row)


def diagnostic(report: str, env: str, algo: str) -> dict[str, str]:
    (row,) = [
        r
        for r in read_csv(RESULTS / report / "diagnostics.csv")
        if (r["env"], r["algo"]) == (env, algo)
    ]
    return row


def kept(report: str, env: str, algo: str) -> str:
    return kept_cell(float(diagnostic(report, env, algo)["kept_fraction_mean"]))


def variance(report: str, env: str, algo: str) -> str:
    return f"{float(diagnostic(report, env, algo)['surrogate_variance_mean']):.3f}"


H, W = "HalfCheetah-v5", "Walker2d-v5"
MB = "main1m/controls/report_espo_mb"
MB_SD, MB_ESPO = "sd_espo_mb[early_stop_delta=0.25]", "espo_mb[early_stop_delta=0.25]"
MB_CONTROL_W = "espo_mb[early_stop_delta=0.57]"
TRPO = "main1m/controls/report_trpo"
SIDES = "main1m/report_ablation"
DELTA = "main1m/report_delta"


def seeds(report: str, env: str, algo: str) -> list[float]:
    """The counted runs' final returns of a cell, by seed."""
    runs = read_csv(RESULTS / report / "runs.csv")
    counted = [r for r in runs if (r["env"], r["algo"], r["counted"]) == (env, algo, "true")]
    return [float(r["final_return"]) for r in sorted(counted, key=lambda r: int(r["seed"]))]


def seed_range(report: str, env: str, algo: str) -> str:
    values = seeds(report, env, algo)
    return f"{thousands(min(values), 0)} to {thousands(max(values), 0)}"


def interval3(report: str, env: str, algo: str, name: str) -> str:
    row = diagnostic(report, env, algo)
    return "{:.3f} [{:.3f}, {:.3f}]".format(*(float(row[f"{name}_{k}"]) for k in STATISTICS))


STATISTICS = ("mean", "ci_low", "ci_high")


def over_training(report: str, env: str, algo: str) -> list[str]:
    """A cell's iterations dropping a sample, of all its iterations, and its least kept fraction."""
    parts = [
        p
        for p in read_csv(RESULTS / report / "dropout_over_training.csv")
        if (p["env"], p["algo"]) == (env, algo)
    ]
    dropping = sum(int(p["iterations_dropping"]) for p in parts)
    total = sum(int(p["iterations"]) for p in parts)
    least = min(float(p["kept_fraction_min"]) for p in parts)
    return [f"{thousands(dropping, 0)} of {thousands(total, 0)}", f"{least:.3f}"]


@dataclass(frozen=True)
class Quote:
    """Figures a page quotes: in the section ``label`` (``""``: before the first label) of
    ``page``, on the line that starts with ``line`` (``""``: anywhere in the section)."""

    page: Path
    label: str
    line: str
    figures: Callable[[], list[str]]


def claim(first_cell: str, figures: Callable[[], list[str]]) -> Quote:
    return Quote(PAGE, "", f"| {first_cell}", figures)


def reading(label: str, figures: Callable[[], list[str]]) -> Quote:
    return Quote(PAGE, label, "", figures)


TRPO_W = ("sd_trpo[max_kl=0.01]", "trpo[max_kl=0.01]")
#: Every figure the prose of the results pages quotes from a report, with where it stands.
QUOTES = [
    claim(
        "SD-PPO beats PPO (MuJoCo)",
        lambda: [
            probability("main1m/report", H, "sd_ppo", "ppo"),
            probability("main1m/report", W, "sd_ppo", "ppo"),
            kept("main1m/report", H, "sd_ppo"),
            kept("main1m/report", W, "sd_ppo"),
        ],
    ),
    claim(
        "the mask acts at the paper's scale",
        lambda: [kept("main10m/report", H, "sd_ppo"), kept("main10m/report", W, "sd_ppo")],
    ),
    claim(
        "SD-PPO beats PPO on DMC",
        lambda: [
            probability("dmc1m/report", "dmc", "sd_ppo", "ppo"),
            kept("dmc1m/report", "walker-walk", "sd_ppo"),
        ],
    ),
    claim(
        "SD-ESPO beats ESPO (minibatch 64)",
        lambda: [probability(MB, W, MB_SD, MB_ESPO), probability(MB, W, MB_SD, MB_CONTROL_W)],
    ),
    claim(
        "SD-ESPO beats ESPO (full batch",
        lambda: [
            probability("main1m/report_espo", H, "sd_espo", "espo"),
            probability("main1m/report_espo", W, "sd_espo", "espo"),
        ],
    ),
    claim(
        "SD-TRPO beats TRPO",
        lambda: [
            probability(TRPO, W, *TRPO_W),
            *{
                probability(TRPO, env, "sd_trpo[max_kl=0.001]", "trpo[max_kl=0.001]").split()[0]
                for env in (H, W)
            },
        ],
    ),
    claim(
        "SD-ESPO keeps the surrogate variance below",
        lambda: [variance(MB, env, algo) for env in (W, H) for algo in (MB_SD, MB_ESPO)],
    ),
    claim(
        "the ratio deviation",
        lambda: [
            three(diagnostic(MB, W, algo)["ratio_deviation_mean"])
            for algo in (MB_SD, MB_ESPO, MB_CONTROL_W)
        ],
    ),
    claim(
        "ratio ranges are tighter",
        lambda: [log_range(diagnostic(MB, W, algo), "_after") for algo in (MB_SD, MB_ESPO)],
    ),
    claim(
        "two-sided beats one-sided",
        lambda: [
            probability(SIDES, "mujoco", "sd_espo_mb[side=both]", "sd_espo_mb[side=left]"),
            *(variance(SIDES, H, f"sd_espo_mb[side={side}]") for side in ("right", "both", "left")),
        ],
    ),
    claim(
        "SD-PPO is not very sensitive to delta",
        lambda: [
            probability(DELTA, "mujoco", "sd_ppo[delta=0.1]", "ppo"),
            probability(DELTA, "mujoco", "sd_ppo[delta=0.1]", "sd_ppo[delta=1.0]"),
        ],
    ),
    reading(
        "criteria-1m",
        lambda: [
            probability("main1m/report", "mujoco", "sd_ppo", "ppo"),
            *(
                probability("main1m/report", "mujoco", f"sd_ppo_{criterion}", baseline)
                for baseline in ("ppo", "sd_ppo")
                for criterion in ("quantile", "variance")
            ),
        ],
    ),
    reading(
        "baseline-1m",
        lambda: [
            *(thousands(v, 0) for v in seeds("main1m/report_baseline", H, "single_file_ppo")[2:4]),
            seed_range("main1m/report_baseline", H, "ppo"),
        ],
    ),
    reading(
        "espo-mb-1m",
        lambda: (
            [seed_range(MB, W, MB_SD), seed_range(MB, W, MB_ESPO)]
            + [three(diagnostic(MB, env, MB_CONTROL_W)["ratio_deviation_mean"]) for env in (W,)]
            + [variance(MB, W, MB_CONTROL_W)]
        ),
    ),
    reading(
        "espo-1m",
        lambda: (
            [
                interval3("main1m/report_espo", W, algo, "surrogate_variance")
                for algo in ("sd_espo", "espo")
            ]
            + [
                three(diagnostic("main1m/report_espo", env, algo)["ratio_deviation_mean"])
                for env in (W, H)
                for algo in ("sd_espo", "espo")
            ]
        ),
    ),
    reading(
        "trpo-1m",
        lambda: (
            [seed_range(TRPO, W, algo) for algo in TRPO_W]
            + [
                three(diagnostic(TRPO, env, a)["ratio_deviation_mean"])
                for env in (H, W)
                for a in TRPO_W
            ]
        ),
    ),
    reading("dmc-1m", lambda: over_training("dmc1m/report", "walker-walk", "sd_ppo")),
    reading(
        "delta-1m",
        lambda: [
            kept(DELTA, H, "sd_ppo[delta=0.1]").removesuffix("0"),
            over_training(DELTA, H, "sd_ppo[delta=0.1]")[1][:4],
        ],
    ),
]


@pytest.mark.parametrize("quote", QUOTES, ids=lambda q: f"{q.page.name}:{q.label}:{q.line[2:30]}")
def test_each_quoted_figure_is_its_reports(quote: Quote):
    """Each figure the prose quotes is the committed report's, where the page says it."""
    sections = page_sections(quote.page)
    lines = [line for line in sections[quote.label] if line.startswith(quote.line)]
    text = " ".join(" ".join(lines).split())  # a figure may wrap onto the next line
    missing = [figure for figure in quote.figures() if figure not in text]
    assert not missing, (quote.label, quote.line, missing)


def test_every_claim_cell_is_short():
    """At most 30 words a cell, so that the claims table stays a table."""
    (claims,) = [t for t in page_tables("") if t[0][0] == "claim (paper)"]
    long = [cell for row in claims for cell in row if len(cell.split()) > 30]
    assert not long, long
    checked = [q for q in QUOTES if q.label == "" and q.line.startswith("| ")]
    assert len(claims) - 1 == len(checked) + 1  # every claim checked, and the untested Atari row
