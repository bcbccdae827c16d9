"""The report of training runs: tables, aggregate statistics and figures, and run records.

Entry point: ``python recipes/report.py DIR... [--out OUT]`` and
``python recipes/report.py archive DIR... --to RECORDS`` (:func:`torchrl_sd.report.cli.main`); see
``docs/reports.md``. The modules, one concern each:
:mod:`~torchrl_sd.report.runs` (finding and reading runs), :mod:`~torchrl_sd.report.records` (run
records), :mod:`~torchrl_sd.report.cells` (runs grouped by environment and algorithm),
:mod:`~torchrl_sd.report.stats` (normalisation, rliable's aggregates, bootstrap intervals),
:mod:`~torchrl_sd.report.results`, :mod:`~torchrl_sd.report.diagnostics`,
:mod:`~torchrl_sd.report.aggregates` and :mod:`~torchrl_sd.report.paper_comparison` (the tables),
:mod:`~torchrl_sd.report.plots` (the figures), :mod:`~torchrl_sd.report.formatting` (Markdown and
CSV), :mod:`~torchrl_sd.report.prose` (the explanatory text of the Markdown files) and
:mod:`~torchrl_sd.report.reference` (the packaged reference scores and paper tables).
"""

from torchrl_sd.report.cli import main, rebuild_report, write_report

__all__ = ["main", "rebuild_report", "write_report"]
