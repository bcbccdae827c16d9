"""The report of training runs: tables, aggregate statistics and figures.

Entry point: ``python recipes/report.py DIR... [--out OUT]`` (:func:`torchrl_sd.report.cli.main`);
see ``docs/reports.md``. The functions are plain and importable one by one:
:mod:`~torchrl_sd.report.runs` (finding and reading run directories),
:mod:`~torchrl_sd.report.stats` (final return, IQM, probability of improvement, bootstrap),
:mod:`~torchrl_sd.report.tables` (the tables), :mod:`~torchrl_sd.report.plots` (the figures) and
:mod:`~torchrl_sd.report.reference` (the packaged reference scores and paper tables).
"""

from torchrl_sd.report.cli import main, write_report

__all__ = ["main", "write_report"]
