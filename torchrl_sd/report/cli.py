"""Command line of the report: ``python recipes/report.py DIR... [--out OUT]``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from torchrl_sd.report import tables
from torchrl_sd.report.runs import find_run_dirs, load_runs

#: Exit status for bad input (a directory that does not exist or holds no run), as argparse's.
EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the report."""
    parser = argparse.ArgumentParser(
        prog="report",
        description="Tables, aggregate statistics and figures of torchrl_sd training runs.",
    )
    parser.add_argument(
        "dirs",
        nargs="+",
        metavar="DIR",
        help="run directories (holding config.yaml) or sweep directories, searched at any depth",
    )
    parser.add_argument(
        "--out", type=Path, help="output directory (default: DIR/report of the first DIR)"
    )
    parser.add_argument(
        "--include-unfinished",
        action="store_true",
        help="count runs without summary.json (still running or killed) with their latest metrics",
    )
    parser.add_argument(
        "--group-by",
        action="append",
        default=[],
        metavar="KEY",
        help="config key (e.g. algo.dropout.delta) whose values split an algorithm into columns; repeatable",
    )
    parser.add_argument(
        "--reps", type=int, default=5000, help="bootstrap replicates (default 5000)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
    parser.add_argument("--no-figures", action="store_true", help="write the tables only")
    return parser


def _bad_input(dirs: Sequence[str]) -> str | None:
    for name in dirs:
        path = Path(name)
        if not path.is_dir():
            return f"{name}: no such directory"
        if not find_run_dirs(path):
            return f"{name}: no run directory (a directory holding config.yaml) in it"
    return None


def write_report(
    dirs: Sequence[str | Path],
    out: Path,
    include_unfinished: bool = False,
    group_by: Sequence[str] = (),
    reps: int = 5000,
    seed: int = 0,
    figures: bool = True,
) -> dict[str, object]:
    """Read the runs under ``dirs`` and write the report into ``out``.

    Returns:
        A summary: ``runs``, ``counted``, ``files`` (the paths written) and ``warnings``.
    """
    runs = load_runs(list(dirs), tuple(group_by))
    cells = tables.build_cells(runs, include_unfinished)
    out.mkdir(parents=True, exist_ok=True)
    files = []

    def write(name: str, text: str) -> None:
        (out / name).write_text(text)
        files.append(out / name)

    write("results.md", tables.render_results(cells, runs))
    tables.write_csv(out / "results.csv", tables.RESULTS_COLUMNS, tables.results_rows(cells))
    files.append(out / "results.csv")
    tables.write_csv(
        out / "runs.csv", tables.RUNS_COLUMNS, tables.runs_rows(runs, include_unfinished)
    )
    files.append(out / "runs.csv")
    diagnostics = tables.diagnostics_rows(cells)
    write("diagnostics.md", tables.render_diagnostics(diagnostics))
    tables.write_csv(out / "diagnostics.csv", tables.diagnostics_columns(), diagnostics)
    files.append(out / "diagnostics.csv")
    aggregate, notes = tables.aggregate_rows(cells, reps=reps, seed=seed)
    write("aggregates.md", tables.render_aggregates(aggregate, notes, reps, seed))
    tables.write_csv(out / "aggregates.csv", tables.AGGREGATE_COLUMNS, aggregate)
    files.append(out / "aggregates.csv")
    comparison = tables.render_paper_comparison(cells, aggregate)
    if comparison is not None:
        write("paper_comparison.md", comparison)
    warnings = []
    if figures:
        try:
            from torchrl_sd.report.plots import write_figures
        except ImportError as error:  # matplotlib missing
            warnings.append(f"no figures: {error}")
        else:
            files.extend(write_figures(cells, aggregate, out / "figures"))
    return {
        "runs": len(runs),
        "counted": sum(run.counted(include_unfinished) for run in runs),
        "files": files,
        "warnings": warnings,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Run the report; returns the exit status (2 for bad input)."""
    args = build_parser().parse_args(argv)
    problem = _bad_input(args.dirs)
    if problem:
        print(f"report: error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = args.out if args.out is not None else Path(args.dirs[0]) / "report"
    summary = write_report(
        args.dirs,
        out,
        include_unfinished=args.include_unfinished,
        group_by=args.group_by,
        reps=args.reps,
        seed=args.seed,
        figures=not args.no_figures,
    )
    for warning in summary["warnings"]:
        print(f"report: warning: {warning}", file=sys.stderr)
    left_out = summary["runs"] - summary["counted"]
    print(
        f"report: {summary['runs']} runs, {summary['counted']} counted, {left_out} left out "
        f"(see results.md); wrote {len(summary['files'])} files to {out}"
    )
    return 0
