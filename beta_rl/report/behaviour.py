"""What a policy does, beside what it scores: each run's final evaluation episodes (length, mean
forward velocity, distance travelled), as the loop logs them (``eval/episode_length``;
``eval/x_velocity`` and ``eval/distance`` for a task whose env reports a forward velocity, e.g.
MuJoCo's locomotion tasks, :func:`beta_rl.trainers.common.evaluate`).

A return alone does not tell a humanoid that walks from one that stands: Humanoid-v5 pays 5 per
step for staying up, so 1,000 steps upright score about 5,000 before any forward velocity.

``beta-rl-report behaviour SOURCE... [--csv OUT.csv] [--out FILE.md]``: one row per run (each
metric as the mean of the run's last :data:`~beta_rl.report.runs.LAST` evaluations, the final
return's rule), then per task and distribution the mean and range over seeds. ``--csv`` writes
the per-run rows (small, to commit); such a CSV is a source too.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from beta_rl.report.runs import LAST, _finished_runs, dist_spec, run_table, runs_of, sources
from beta_rl.report.tables import markdown

#: The metrics of the table, with their column names.
METRICS = {
    "eval/return": "return",
    "eval/episode_length": "episode length",
    "eval/x_velocity": "forward velocity (m/s)",
    "eval/distance": "distance (m)",
}
HEADER = ["algo", "env", "dist", "seed", "overrides", *METRICS]


def _finals(rows: pd.DataFrame) -> dict[str, float]:
    """Each metric's mean over the last :data:`LAST` evaluations; NaN where the run has none."""
    out = {}
    for metric in METRICS:
        values = rows.value[rows.metric == metric].to_numpy()
        out[metric] = float(np.mean(values[-LAST:])) if values.size else float("nan")
    return out


def _of_sweep(sweep: Path) -> list[dict]:
    out = []
    for run in _finished_runs(sweep):
        table = run_table(run)
        (r,) = runs_of(table)
        out.append({
            "algo": r.algo, "env": r.env, "dist": dist_spec(r), "seed": int(r.seed),
            "overrides": json.dumps(list(r.overrides)), **_finals(table),
        })  # fmt: skip
    return out


def behaviour_table(source: str | Path | Sequence[str | Path]) -> pd.DataFrame:
    """One row per finished run of the sources (sweep directories, or CSVs written by
    :func:`write_csv`): :data:`HEADER`'s columns.

    Raises:
        FileNotFoundError: no finished run in any source.
        KeyError: a CSV without :data:`HEADER`'s columns.
    """
    rows: list[dict] = []
    for s in sources(source):
        if s.suffix == ".csv" and s.is_file():
            table = pd.read_csv(s, keep_default_na=False, na_values=["nan"])
            if any(c not in table for c in HEADER):
                raise KeyError(f"{s}: columns {list(table.columns)}; allowed: {HEADER}")
            rows += table[HEADER].to_dict("records")
        else:
            rows += _of_sweep(s)
    if not rows:
        raise FileNotFoundError(f"no finished runs under {', '.join(map(str, sources(source)))}")
    table = pd.DataFrame(rows, columns=HEADER).astype(
        {"seed": np.int64, **dict.fromkeys(METRICS, float)}
    )
    return table.sort_values(["env", "dist", "seed"], kind="stable").reset_index(drop=True)


def write_csv(table: pd.DataFrame, out: str | Path) -> Path:
    """The per-run rows as a CSV (values in 6 significant digits, as ``metrics.csv``)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    table = table.copy()
    for metric in METRICS:
        table[metric] = [f"{v:.6g}" for v in table[metric]]
    partial = out.with_name(out.name + ".partial")  # OUT may be one of the sources
    table[HEADER].to_csv(partial, index=False, lineterminator="\n")
    partial.replace(out)
    return out


def _cell(values: np.ndarray, fmt: str) -> str:
    values = values[np.isfinite(values)]
    if not values.size:
        return "—"
    if values.min() == values.max():
        return fmt.format(values[0])
    return f"{fmt.format(values.mean())} ({fmt.format(values.min())} to {fmt.format(values.max())})"


FORMATS = {"eval/return": "{:.1f}", "eval/episode_length": "{:.0f}",
           "eval/x_velocity": "{:.2f}", "eval/distance": "{:.1f}"}  # fmt: skip


def behaviour_markdown(table: pd.DataFrame) -> str:
    """Per task: the mean (and range) over seeds per distribution, then each run."""
    head = ["dist", "runs", *METRICS.values()]
    lines = [
        f"Each value is the mean of a run's last {LAST} evaluations (10 deterministic episodes "
        "each): the episode length in steps, the forward velocity averaged over the episode's "
        "steps, the distance travelled forward. Per distribution: the mean over seeds (lowest "
        "to highest).",
        "",
    ]
    for env, block in table.groupby("env", sort=True):
        lines += [f"### {env}", ""]
        groups = [
            [dist, str(len(g)), *(_cell(g[m].to_numpy(float), FORMATS[m]) for m in METRICS)]
            for dist, g in block.groupby("dist", sort=True)
        ]
        runs = [
            [f"{r['dist']}, seed {r['seed']}",
             *(_cell(np.array([r[m]], float), FORMATS[m]) for m in METRICS)]
            for r in block.to_dict("records")
        ]  # fmt: skip
        lines += markdown(head, groups) + [""] + markdown(["run", *head[2:]], runs) + [""]
    return "\n".join(lines)


def behaviour_report(
    source: str | Path | Sequence[str | Path], out: str | Path | None = None,
    csv: str | Path | None = None,
) -> str:  # fmt: skip
    """The markdown of :func:`behaviour_markdown` (also written to ``out``), the per-run CSV to
    ``csv`` if given."""
    table = behaviour_table(source)
    text = behaviour_markdown(table)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    if csv is not None:
        print(f"wrote {write_csv(table, csv)}", file=sys.stderr)
    return text
