"""Figures, tables and verdicts from runs' ``metrics.csv`` files and committed curves CSVs.

``runs`` finds runs and reads curves; ``stats`` holds rliable's statistics; ``tables`` and
``figures`` draw a report; ``sweep`` writes one; ``claims`` judges the thesis' claims by one
rule; ``tuning`` is the tuning protocol's table; ``cli`` is the ``beta-rl-report`` command.
"""

from __future__ import annotations

from beta_rl.loggers import write_summary
from beta_rl.report.cli import main
from beta_rl.report.figures import plot_learning_curve
from beta_rl.report.runs import (
    Curve,
    csv_curves,
    export_curves,
    final_return,
    find_runs,
    load_curves,
    preset_thresholds,
    sweep_curves,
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
    "TIANSHOU_TRPO_1M",
    "Curve",
    "Group",
    "aggregate_over_tasks",
    "bootstrap_ci",
    "compare",
    "csv_curves",
    "export_curves",
    "fallback_share",
    "final_return",
    "find_runs",
    "iqm",
    "load_curves",
    "main",
    "plot_learning_curve",
    "preset_thresholds",
    "probability_of_improvement",
    "report",
    "report_table",
    "summarize",
    "sweep_curves",
    "tuning",
    "write_summary",
]
