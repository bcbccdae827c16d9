"""The report of training runs: tables, aggregate statistics and figures, and run records.

Entry point: ``python recipes/report.py`` (:func:`torchrl_sd.report.cli.main`); see
``docs/reports.md``. The run files it reads are defined by :mod:`torchrl_sd.run_schema`. The
modules, in the order a report is made: :mod:`~torchrl_sd.report.records` (where runs are; run
records), :mod:`~torchrl_sd.report.runs` (reading them), :mod:`~torchrl_sd.report.cells` (runs
grouped by environment and algorithm), :mod:`~torchrl_sd.report.stats`, the tables
(:mod:`~torchrl_sd.report.results`, :mod:`~torchrl_sd.report.diagnostics`,
:mod:`~torchrl_sd.report.aggregates`, :mod:`~torchrl_sd.report.paper_comparison`, written through
:mod:`~torchrl_sd.report.formatting` with the fixed text of :mod:`~torchrl_sd.report.prose`),
:mod:`~torchrl_sd.report.plots` and :mod:`~torchrl_sd.report.reference` (packaged data).
"""

from torchrl_sd.report.cli import main, rebuild_report, write_report

__all__ = ["main", "rebuild_report", "write_report"]
