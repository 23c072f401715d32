"""Figures, tables and verdicts from runs' ``metrics.csv`` files and committed curves CSVs.

``runs`` finds runs and reads their curves into one tidy table, which the others read; ``stats``
holds rliable's statistics; ``tables`` and ``figures`` draw a report; ``sweep`` writes one;
``claims`` judges the thesis' claims by one rule; ``tuned`` is the tuning protocol's table and
winners; ``cli`` is the ``beta-rl-report`` command.

Importing the package imports only ``cli`` (the standard library), so that the command can say in
one line that the ``report`` extra is missing; the names below are imported from their modules
on first use (PEP 562). No exported name is also a module's name: importing that module would
bind the module to the package's attribute in its place.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from beta_rl.report.cli import main

if TYPE_CHECKING:  # what type checkers and the API docs (static analysis) see
    from beta_rl.loggers import write_summary
    from beta_rl.report.behaviour import behaviour_report, behaviour_table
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
    from beta_rl.report.tuned import tuning

#: The module of each name imported on first use.
_LAZY = {
    "write_summary": "beta_rl.loggers",
    "plot_learning_curve": "beta_rl.report.figures",
    **dict.fromkeys(
        ["COLUMNS", "csv_table", "export_curves", "final_return", "find_runs", "labelled",
         "load_table", "preset_thresholds", "run_table", "sweep_table"],
        "beta_rl.report.runs",
    ),
    **dict.fromkeys(
        ["Group", "aggregate_over_tasks", "bootstrap_ci", "compare", "fallback_share", "iqm",
         "probability_of_improvement", "summarize"],
        "beta_rl.report.stats",
    ),
    "behaviour_report": "beta_rl.report.behaviour",
    "behaviour_table": "beta_rl.report.behaviour",
    "report": "beta_rl.report.sweep",
    "TIANSHOU_TRPO_1M": "beta_rl.report.tables",
    "report_table": "beta_rl.report.tables",
    "tuning": "beta_rl.report.tuned",
}  # fmt: skip

__all__ = [
    "COLUMNS",
    "TIANSHOU_TRPO_1M",
    "Group",
    "aggregate_over_tasks",
    "behaviour_report",
    "behaviour_table",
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


def __getattr__(name: str) -> Any:
    """An exported name, imported from its module on first access (PEP 562)."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
