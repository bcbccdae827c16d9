"""The report's command line: ``report DIR...``, ``archive`` and ``rebuild`` (docs/reports.md)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from torchrl_sd.report import plots, tables
from torchrl_sd.report.cells import build_cells
from torchrl_sd.report.runs import RECORD_SUFFIX, archive, find_run_dirs, load_runs

#: Exit status for bad input (a directory that does not exist or holds no run), as argparse's.
EXIT_BAD_INPUT = 2
#: The file in a report's directory that names its inputs and arguments.
ARGUMENTS_FILE = "arguments.json"


def _label_pair(text: str) -> tuple[str, str]:
    """``"X:Y"`` as ``("X", "Y")``, for ``--versus``."""
    first, sep, second = text.partition(":")
    if not sep or not first or not second or ":" in second:
        raise argparse.ArgumentTypeError(f"expected two labels as X:Y, got {text!r}")
    return first, second


@dataclass
class Arguments:
    """What a report is written from, where, and with what (docs/reports.md)."""

    dirs: Sequence[str | Path]
    out: Path
    include_unfinished: bool = False
    group_by: Sequence[str] = ()
    versus: Sequence[tuple[str, str]] = ()
    reps: int = 5000
    seed: int = 0
    figures: bool = True
    page_tables: Sequence[dict[str, Any]] = ()

    def to_json(self) -> str:
        """The text of the report's ``arguments.json``: its inputs relative to the report."""
        inputs = [os.path.relpath(Path(d).resolve(), self.out.resolve()) for d in self.dirs]
        named = {k: v for k, v in vars(self).items() if k not in ("dirs", "out", "page_tables")}
        data = {"inputs": inputs} | named | {"versus": [f"{x}:{y}" for x, y in self.versus]}
        data |= {"page_tables": list(self.page_tables)} if self.page_tables else {}
        return json.dumps(data, indent=1, ensure_ascii=False) + "\n"

    @classmethod
    def read(cls, out: Path) -> Arguments:
        """The arguments that wrote ``out`` (``ValueError`` if unreadable or an input is gone)."""
        path = out / ARGUMENTS_FILE
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as error:
            raise ValueError(f"{path}: cannot be read ({error})") from error
        inputs = [(out / name).resolve() for name in data.pop("inputs")]
        if gone := [name for name in inputs if not name.exists()]:
            raise ValueError(f"{path}: its input {gone[0]} does not exist")
        return cls(inputs, out, versus=[_label_pair(p) for p in data.pop("versus")], **data)


def write_report(dirs: Sequence[str | Path], out: Path, **options: Any) -> dict[str, object]:
    """Write the report of ``dirs`` into ``out`` (``options``: the other fields of Arguments)."""
    a = Arguments(dirs, Path(out), **options)
    if a.reps < 1:
        raise ValueError(f"reps must be at least 1, got {a.reps}")
    tables.check_page_tables(a.page_tables)
    runs = load_runs(list(a.dirs), tuple(a.group_by))
    cells = build_cells(runs, a.include_unfinished, reps=a.reps, seed=a.seed)
    diagnostic = tables.diagnostics_table(cells)
    page = {  # before anything is written: a table naming no run is an error
        f"tables/{table['name']}.md": tables.page_table(cells, diagnostic, table)
        for table in a.page_tables
    }
    parts = tables.dropout_over_training_table(cells)
    aggregate, notes = tables.aggregate_table(cells, a.reps, a.seed, a.versus)
    files: dict[str, str | pd.DataFrame] = {
        ARGUMENTS_FILE: a.to_json(),
        "results.md": tables.render_results(cells, runs),
        "diagnostics.md": tables.render_diagnostics(diagnostic, a.reps, a.seed),
        "dropout_over_training.md": tables.render_dropout_over_training(parts, a.reps, a.seed),
        "aggregates.md": tables.render_aggregates(aggregate, notes, a.reps, a.seed),
        **page,
        "results.csv": tables.results_table(cells),
        "runs.csv": tables.runs_table(runs, a.include_unfinished),
        "diagnostics.csv": diagnostic,
        "dropout_over_training.csv": parts,
        "aggregates.csv": aggregate,
    }
    (a.out / "tables" if page else a.out).mkdir(parents=True, exist_ok=True)
    for name, content in files.items():
        write = Path.write_text if isinstance(content, str) else tables.write_csv
        write(a.out / name, content)
    written = [a.out / name for name in files]
    written += plots.write_figures(cells, a.out / "figures") if a.figures else []
    counted = sum(run.counted(a.include_unfinished) for run in runs)
    return {"runs": len(runs), "counted": counted, "files": written}


def rebuild_report(out: Path) -> dict[str, object]:
    """Write the report ``out`` again, as its ``arguments.json`` says."""
    return write_report(**vars(Arguments.read(Path(out))))


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of the report, or of its ``archive`` or ``rebuild`` command."""
    description = {
        None: "Tables, aggregate statistics and figures of training runs ('report archive "
        "--help', 'report rebuild --help'); see docs/reports.md.",
        "archive": "Write a compressed record of every finished run (config, summary, metrics, "
        "the machine and the commit) to commit beside the results.",
        "rebuild": "Write each report again, from the runs and with the arguments of its "
        f"{ARGUMENTS_FILE}.",
    }[command]
    prog = "report" if command is None else f"report {command}"
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add = parser.add_argument
    if command == "rebuild":
        add("reports", nargs="+", metavar="OUT", help="report directories")
        return parser
    add("dirs", nargs="+", metavar="DIR", help="runs, records or their dirs")
    if command == "archive":
        add("--to", type=Path, required=True, metavar="RECORDS")
        return parser
    add("--out", type=Path, help="output directory (default: DIR/report)")
    add("--include-unfinished", action="store_true", help="count unfinished runs")
    add("--group-by", action="append", default=[], metavar="KEY")
    add("--versus", action="append", default=[], type=_label_pair)
    add("--reps", type=int, default=5000, help="bootstrap replicates")
    add("--seed", type=int, default=0, help="seed of the bootstrap")
    add("--no-figures", action="store_true", help="write the tables only")
    add("--page-tables", type=Path, metavar="FILE", help="JSON list")
    return parser


def _reports(args: argparse.Namespace) -> list[Arguments]:
    """The reports a command line asks for, all read first (``ValueError`` for bad input)."""
    if "reports" in args:
        return [Arguments.read(Path(out)) for out in args.reports]
    for name in args.dirs:
        if not Path(name).exists():
            raise ValueError(f"{name}: no such file or directory")
        if not find_run_dirs(name):
            raise ValueError(
                f"{name}: no run in it (a directory holding config.yaml, or a *{RECORD_SUFFIX})"
            )
    if "to" in args:
        return []
    try:
        page_tables = json.loads(args.page_tables.read_text()) if args.page_tables else []
    except (OSError, ValueError) as error:
        raise ValueError(f"--page-tables {args.page_tables}: {error}") from error
    first = Path(args.dirs[0])
    out = args.out or (first if first.is_dir() else first.parent) / "report"
    keys = "include_unfinished group_by reps seed versus".split()
    options = {key: getattr(args, key) for key in keys} | {"page_tables": page_tables}
    return [Arguments(args.dirs, out, figures=not args.no_figures, **options)]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the report (or ``archive``, or ``rebuild``); returns the exit status (2: bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv[:1] in (["archive"], ["rebuild"]) else None
    parser = build_parser(command)
    args, prog = parser.parse_args(argv[command is not None :]), parser.prog

    def say(kind: str, texts: Sequence[str]) -> None:
        for text in texts:
            print(f"{prog}: {kind}: {text}", file=sys.stderr)

    try:
        reports = _reports(args)
        if command == "archive":
            written, notes = archive(args.dirs, args.to)
            say("note", notes)
            sizes = [size for _, size in written]
            print(
                f"{prog}: {len(written)} records, {sum(sizes) / 1024:.0f} kB "
                f"(largest {max(sizes, default=0) / 1024:.0f} kB), in {args.to}"
            )
        for report in reports:
            summary = write_report(**vars(report))
            runs, counted, files = summary["runs"], summary["counted"], len(summary["files"])
            if command is None:
                left = f"{runs - counted} left out (see results.md); wrote {files} files to"
                print(f"{prog}: {runs} runs, {counted} counted, {left} {report.out}")
            else:
                print(f"{prog}: {report.out}: {runs} runs, {counted} counted; wrote {files} files")
    except ValueError as error:
        say("error", [str(error)])
        return EXIT_BAD_INPUT
    return 0
