"""The report of one or several sweeps (or their curves CSVs): ``report.md`` and ``report.png``."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from beta_rl.report.figures import report_figure
from beta_rl.report.runs import labelled, load_table, runs_of, settings, sources
from beta_rl.report.stats import REPS, summarize
from beta_rl.report.tables import pairs, report_table


def report(
    sweep_dir: str | Path | Sequence[str | Path],
    metric: str = "eval/return",
    panel: str = "env",
    threshold: float | None = None,
    budget: float | None = None,
    reps: int = REPS,
    out: str | Path | None = None,
    versus: str = "dist",
) -> tuple[Path, Path]:
    """Write ``report.md`` (:func:`~beta_rl.report.tables.report_table`) and ``report.png``
    (:func:`~beta_rl.report.figures.report_figure`).

    Args:
        sweep_dir: a sweep directory or a curves CSV written by ``--curves``, or several of
            them (their runs are put together, e.g. one sweep per task; one without a finished
            run is left out, with a line on stderr).
        metric: the curve (a sweep's; a CSV holds one).
        panel: ``env`` or an override key (e.g. ``replay_ratio``).
        threshold: the return to reach (default: the preset's, see
            :func:`~beta_rl.report.stats.per_run`).
        budget: cut the curves at these frames.
        reps: bootstrap replications.
        out: the directory to write to (default: the (first) sweep directory; for a CSV, the
            current directory, as ``<csv stem>_report.md`` and ``.png``).
        versus: the override the comparison table pairs groups by: ``dist`` (Beta against
            Gaussian), or another key, each of its values against the panel's lowest (e.g.
            ``--panel dist --versus replay_ratio``).
    """
    paths = sources(sweep_dir)
    source = paths[0]
    tables: list[pd.DataFrame] = []
    for s in paths:
        try:
            tables.append(load_table(s, metric))
        except FileNotFoundError:
            if len(paths) == 1:
                raise
            # One of several (e.g. a sweep still on its first jobs): report the others.
            print(f"beta-rl-report: no finished runs under {s}; left out", file=sys.stderr)
    if not tables:
        raise FileNotFoundError(f"no finished runs under {', '.join(map(str, paths))}")
    runs = [(r.algo, r.env, r.dist, r.seed, frozenset(settings(r).items()))
            for t in tables for r in runs_of(t)]  # fmt: skip
    if len(set(runs)) < len(runs):
        twice = next(r for r in runs if runs.count(r) > 1)
        raise KeyError(f"the run {twice[:4]} {sorted(twice[4])} is in two of {paths}")
    # One labelling over all sources: what tells their runs apart.
    table = labelled(pd.concat(tables, ignore_index=True), panel)
    by_group = dict(iter(table.groupby(["panel", "label"], sort=False)))
    # A bad --versus fails before the bootstrap (one run per group stands for it: same labels).
    if versus != "dist" and not pairs([runs_of(by_group[k])[0] for k in sorted(by_group)], versus):
        labels = sorted({label for _, label in by_group})
        raise KeyError(f"--versus {versus}: no two groups of a panel differ only in it "
                       f"(the groups: {', '.join(labels)})")  # fmt: skip
    groups = [summarize(by_group[k], threshold, budget, reps) for k in sorted(by_group)]
    fig = report_figure(groups, metric, reps)
    if out is None and source.suffix == ".csv" and source.is_file():
        out, stem = Path.cwd(), f"{source.stem}_report"
    else:
        out, stem = Path(out or source), "report"
    out.mkdir(parents=True, exist_ok=True)
    png, md = out / f"{stem}.png", out / f"{stem}.md"
    fig.savefig(png)
    md.write_text(report_table(groups, panel, reps, budget is not None, versus))
    return png, md
