"""Report of training runs: ``python recipes/report.py DIR... [--out OUT]``.

DIR: run directories or sweep directories (searched at any depth for directories holding
``config.yaml``). Writes results.md/.csv, aggregates.md/.csv, runs.csv, paper_comparison.md (when
the environments are the paper's) and figures/*.png into OUT (default: DIR/report of the first DIR).
See docs/reports.md.
"""

import sys

from torchrl_sd.report.cli import main

if __name__ == "__main__":
    sys.exit(main())
