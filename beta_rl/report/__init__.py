"""Figures, tables and verdicts from runs' ``metrics.csv`` files and committed curves CSVs.

``runs`` finds runs and reads their curves into one tidy table, which the others read; ``stats``
holds rliable's statistics; ``tables`` and ``figures`` draw a report; ``sweep`` writes one;
``claims`` judges the thesis' claims by one rule; ``tuning`` is the tuning protocol's table;
``cli`` is the ``beta-rl-report`` command.
"""

from __future__ import annotations

from beta_rl.loggers import write_summary
from beta_rl.report.cli import main
from beta_rl.report.figures import plot_learning_curve
from beta_rl.report.runs import (
    COLUMNS,
    csv_table,
    export_curves,
    final_return,
    find_runs,
    labelled,
    load_table,
    preset_thresholds,
    run_table,
    sweep_table,
)
from beta_rl.report.stats import (
    Group,
    aggregate_over_tasks,
    bootstrap_ci,
    compare,
    fallback_share,
    iqm,
    probability_of_improvement,
    summarize,
)
from beta_rl.report.sweep import report
from beta_rl.report.tables import TIANSHOU_TRPO_1M, report_table
from beta_rl.report.tuning import tuning

__all__ = [
    "COLUMNS",
    "TIANSHOU_TRPO_1M",
    "Group",
    "aggregate_over_tasks",
    "bootstrap_ci",
    "compare",
    "csv_table",
    "export_curves",
    "fallback_share",
    "final_return",
    "find_runs",
    "iqm",
    "labelled",
    "load_table",
    "main",
    "plot_learning_curve",
    "preset_thresholds",
    "probability_of_improvement",
    "report",
    "report_table",
    "run_table",
    "summarize",
    "sweep_table",
    "tuning",
    "write_summary",
]
