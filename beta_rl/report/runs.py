"""Finding runs and reading their curves into one tidy table: sweep directories, curves CSVs, the
presets.

A run is a Hydra job directory (``.hydra/overrides.yaml``, ``.hydra/config.yaml``,
``metrics.csv``). It is finished when it has written ``summary.json`` (:func:`write_summary`, the
last thing ``beta_rl.train`` does); a run of an older version, which wrote no summary, counts as
finished when it has its ``learning_curve.png``. A curves CSV (:func:`export_curves`) stands for
the sweep it was written from.

Curves are read as one table (a pandas DataFrame, :data:`COLUMNS`), one row per logged value, as
``metrics.csv`` has them: which run (``run``: its directory, or ``<curves CSV>:<line>``, the line
of its first row), what groups it (``algo``; ``env``; ``dist``, the distribution's name;
``options``, a Gaussian's σ options as ``clip=env;sigma=tanh``, else empty; ``seed``;
``overrides``, the run's command-line overrides as a tuple of ``key=value``, None in a CSV written
before that column; ``threshold``, the run config's ``experiment.thresholds.<env>``, NaN if none),
and the value: ``frames``, ``metric``, ``value``. :func:`labelled` adds each run's ``panel`` and
``label``; the statistics derive each run's arrays from its rows.
"""

from __future__ import annotations

import csv
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from omegaconf import OmegaConf

from beta_rl.loggers import CSV_NAME, SUMMARY

#: A run's final return: the mean of its last this many evaluations within the budget.
LAST = 3
#: The completion marker of runs written before :data:`SUMMARY` existed.
OLD_MARKER = "learning_curve.png"
CSV_HEADER = ["algo", "env", "dist", "seed", "frames", "value", "overrides"]
#: The table's columns: the run's (the same on each of its rows), then the value's.
COLUMNS = ["run", "algo", "env", "dist", "options", "seed", "overrides", "threshold",
           "frames", "metric", "value"]  # fmt: skip


def finished(run: Path) -> bool:
    """Whether the run ended: its ``summary.json``, or for an older run its learning curve."""
    return (run / SUMMARY).exists() or (run / OLD_MARKER).exists()


def _overrides(path: Path) -> dict[str, str]:
    return dict(o.split("=", 1) for o in OmegaConf.load(path))


def _finished_runs(sweep_dir: str | Path) -> list[Path]:
    runs = []
    for overrides_file in sorted(Path(sweep_dir).glob("**/.hydra/overrides.yaml")):
        run = overrides_file.parent.parent
        if not finished(run):
            print(f"beta-rl-report: skipping unfinished run {run}", file=sys.stderr)
            continue
        runs.append(run)
    return runs


def _metrics(run: Path) -> pd.DataFrame:
    """A run's ``metrics.csv`` (long already): ``frames``, ``metric``, ``value``, in its order."""
    values = pd.read_csv(
        run / CSV_NAME, usecols=["frames", "metric", "value"], dtype=str, keep_default_na=False
    )
    # Read as text, converted as int() and float() convert (pandas' fast float parser is not
    # always float()'s to the last bit).
    return values.astype({"frames": np.int64, "value": float})


def run_table(run: str | Path) -> pd.DataFrame:
    """One run's rows: every metric of its ``metrics.csv``, with its config's and overrides'
    columns."""
    run = Path(run)
    cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
    threshold = OmegaConf.select(cfg, f"experiment.thresholds.{cfg.env.name}", default=None)
    overrides = _overrides(run / ".hydra" / "overrides.yaml")
    options = [f"{k}={cfg.dist[k]}" for k in ("clip", "sigma", "sigma_init")
               if cfg.dist.get(k) is not None]  # fmt: skip
    table = _metrics(run)
    columns: dict[str, Any] = {
        "run": str(run),
        "algo": cfg.algo.name,
        "env": cfg.env.name,
        "dist": cfg.dist.name,
        "options": ";".join(options),
        "seed": int(cfg.seed),
        "overrides": tuple(f"{k}={v}" for k, v in overrides.items()),
        "threshold": np.nan if threshold is None else float(threshold),
    }
    for name, value in columns.items():
        table[name] = [value] * len(table)  # a list: a tuple is one cell, not a column
    return table[COLUMNS]


def _concat(tables: list[pd.DataFrame]) -> pd.DataFrame:
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=COLUMNS)


def sweep_table(sweep_dir: str | Path) -> pd.DataFrame:
    """The rows of every finished run under ``sweep_dir`` (:func:`run_table`), in the order of
    their directories; an unfinished run is skipped with a line on stderr."""
    return _concat([run_table(run) for run in _finished_runs(sweep_dir)])


def csv_table(path: str | Path, metric: str = "eval/return") -> pd.DataFrame:
    """The rows of a curves CSV written by :func:`export_curves` (``--curves``), each run's in
    order of frames. The file holds one metric, the one it was written with: its rows are named
    ``metric``. A file without the ``overrides`` column (written before it) has None there, and its
    runs are grouped by ``algo`` and ``dist`` (:func:`settings`).

    Raises:
        KeyError: a column of :data:`CSV_HEADER` missing (``overrides`` aside).
    """
    rows = pd.read_csv(path, dtype=str, keep_default_na=False)
    if any(c not in rows for c in CSV_HEADER[:-1]):
        raise KeyError(f"{path}: columns {list(rows.columns)}; allowed: {CSV_HEADER}")
    if rows.empty:
        return pd.DataFrame(columns=COLUMNS)
    # A run: its algo, env, dist, seed and overrides, numbered in the order of its first row.
    number = rows.groupby([c for c in CSV_HEADER if c in rows and c not in ("frames", "value")],
                          sort=False).ngroup()  # fmt: skip
    first_line = rows.index.to_series().groupby(number).transform("min") + 2  # 1: the header
    dist = rows.dist.str.partition("[")  # gaussian[clip=env;sigma=tanh]: name, "[", options]
    if "overrides" in rows:
        parsed = {text: tuple(json.loads(text)) for text in rows.overrides.unique()}
        overrides = rows.overrides.map(parsed.__getitem__)
    else:
        overrides = None
    table = pd.DataFrame({
        "run": f"{path}:" + first_line.astype(str), "algo": rows.algo, "env": rows.env,
        "dist": dist[0], "options": dist[2].str.removesuffix("]"),
        "seed": rows.seed.astype(np.int64), "overrides": overrides, "threshold": np.nan,
        "frames": rows.frames.astype(np.int64), "metric": metric,
        "value": rows.value.astype(float), "number": number,
    })  # fmt: skip
    table = table.sort_values(["number", "frames", "value"], kind="stable")
    return table[COLUMNS].reset_index(drop=True)


def _of_metric(table: pd.DataFrame, metric: str) -> pd.DataFrame:
    """The rows of ``metric``; a KeyError names the first run without any."""
    rows = table[table.metric == metric]
    without = table.run[~table.run.isin(rows.run)]
    if len(without):
        raise KeyError(f"{without.iloc[0]}: no {metric} in its {CSV_NAME}")
    return rows.reset_index(drop=True)


def _read(source: Path, metric: str) -> pd.DataFrame:
    if source.suffix == ".csv" and source.is_file():
        return csv_table(source, metric)
    return _of_metric(sweep_table(source), metric)


def load_table(source: str | Path, metric: str = "eval/return") -> pd.DataFrame:
    """The ``metric`` rows of a sweep directory's finished runs, or the rows of a curves CSV
    (``--curves``).

    Raises:
        FileNotFoundError: no finished run, or no rows.
        KeyError: a run without ``metric``.
    """
    source = Path(source)
    table = _read(source, metric)
    if table.empty:
        is_csv = source.suffix == ".csv" and source.is_file()
        raise FileNotFoundError(
            f"no curves in {source}" if is_csv else f"no finished runs under {source}"
        )
    return table


def runs_of(table: pd.DataFrame) -> list:
    """One row per run (a named tuple: ``.run``, ``.algo``, ...), in the table's order."""
    return list(table.drop_duplicates("run").itertuples(index=False))


def dist_spec(run) -> str:
    """A run's ``dist`` with its options, as a curves CSV writes it: ``gaussian[sigma=tanh]``."""
    return f"{run.dist}[{run.options}]" if run.options else run.dist


def settings(run) -> dict[str, str]:
    """What a run's group is made from: its overrides as ``{key: value}``; for a run of a CSV
    without overrides, its algo and dist with the Gaussian's options (e.g.
    ``dist=gaussian[clip=env;sigma=softplus;sigma_init=0.8]``)."""
    if not isinstance(run.overrides, tuple):
        return {"algo": run.algo, "dist": dist_spec(run)}
    return dict(o.split("=", 1) for o in run.overrides)


def _labels(items: Sequence[tuple[str, dict[str, str]]], panel: str) -> list[str]:
    """A label per ``(panel value, overrides)``: the overrides minus ``seed``, ``env``, the panel
    key and every override that all items of the same panel value share."""
    shared: dict[str, set] = {}
    for key, overrides in items:
        pairs = set(overrides.items())
        shared[key] = shared[key] & pairs if key in shared else pairs
    return [
        " ".join(
            f"{k}={v}"
            for k, v in overrides.items()
            if k not in ("seed", "env", panel) and (k, v) not in shared[key]
        )
        or "runs"
        for key, overrides in items
    ]


def _panel_key(panel: str, env: str, overrides: dict[str, str], where: object) -> str:
    if panel == "env":
        return env
    if panel in overrides:
        return f"{panel}={overrides[panel]}"
    raise KeyError(f"--panel {panel}: not an override of {where}")


def labelled(table: pd.DataFrame, panel: str = "env") -> pd.DataFrame:
    """The table with each run's ``panel`` (its env's name, or ``key=value`` of the override
    ``panel``, e.g. ``replay_ratio``) and ``label``: its overrides (:func:`settings`) minus
    ``seed``, ``env``, the panel key and every override all runs of its panel share."""
    runs = runs_of(table)
    items = [(_panel_key(panel, r.env, settings(r), r.run), settings(r)) for r in runs]
    labels = dict(zip((r.run for r in runs), _labels(items, panel), strict=True))
    panels = dict(zip((r.run for r in runs), (key for key, _ in items), strict=True))
    return table.assign(panel=table.run.map(panels), label=table.run.map(labels))


def find_runs(sweep_dir: str | Path, panel: str = "env") -> dict[str, dict[str, list[Path]]]:
    """Finished runs under ``sweep_dir`` as ``{panel value: {group label: [run dirs]}}``.

    Unfinished runs are skipped with a line on stderr. ``panel`` is ``env`` (the task's name) or
    an override key shared by the sweep (e.g. ``replay_ratio``); the label is :func:`labelled`'s.
    """
    groups: dict[str, dict[str, list[Path]]] = {}
    for r in runs_of(labelled(sweep_table(sweep_dir), panel)):
        groups.setdefault(r.panel, {}).setdefault(r.label, []).append(Path(r.run))
    return groups


def sources(sweep_dir: str | Path | Sequence[str | Path]) -> list[Path]:
    """One path, or several, as a list."""
    if isinstance(sweep_dir, (str, Path)):
        return [Path(sweep_dir)]
    return [Path(s) for s in sweep_dir]


def presets() -> dict[str, tuple[str | None, dict]]:
    """``{preset name: (its algorithm, its experiment block)}`` of conf/experiment/*.yaml, the
    block as a plain dict (interpolations resolved); the algorithm is its ``override /algo``."""
    from beta_rl import conf

    out = {}
    for path in sorted((Path(conf.__file__).parent / "experiment").glob("*.yaml")):
        preset = OmegaConf.load(path)
        algo = next(
            (d["override /algo"] for d in preset.get("defaults", []) if "override /algo" in d),
            None,
        )
        block = preset.get("experiment", {})
        # Only the keys a report reads: the frames' ${env...} interpolations need a whole config.
        wanted = {k: block[k] for k in ("thresholds", "claims") if k in block}
        out[path.stem] = (algo, OmegaConf.to_container(OmegaConf.create(wanted), resolve=True))
    return out


@cache
def preset_thresholds() -> dict[tuple[str, str], float]:
    """``{(algo, env): threshold}`` from the presets' ``experiment.thresholds`` (conf/experiment/),
    for curves whose run config has none (a curves CSV, a sweep run before they were fixed). A
    preset's algorithm is its ``override /algo``; two presets that disagree give none."""
    found: dict[tuple[str, str], set[float]] = defaultdict(set)
    for algo, block in presets().values():
        for env, value in (block.get("thresholds") or {}).items():
            found[(algo, env)].add(float(value))
    return {k: v.pop() for k, v in found.items() if len(v) == 1}


def export_curves(
    sweep_dir: str | Path | Sequence[str | Path], out: str | Path, metric: str = "eval/return"
) -> Path:
    """Write the ``metric`` curve of every finished run under ``sweep_dir`` (one sweep
    directory, or several; a curves CSV among them adds its rows, so that runs of later
    sessions join a committed CSV) to one compact CSV
    (``algo,env,dist,seed,frames,value,overrides``; a Gaussian's σ options in ``dist``, e.g.
    ``gaussian[sigma=tanh]``; the run's overrides as a JSON list, so that ``beta-rl-report
    OUT.csv`` groups the runs as the sweep did), small enough to commit beside the figures it
    makes. Values keep ``metrics.csv``'s 6 significant digits: the report of the CSV is the
    report of the sweep.

    Raises:
        FileNotFoundError: no finished run in any source.
        KeyError: one run (its seed and overrides) in two sources, or a CSV without overrides.
    """
    rows: list[list] = []
    seen: dict[tuple, Path] = {}
    for source in sources(sweep_dir):
        table = _read(source, metric)  # a sweep with no finished run yet adds nothing
        values = table.groupby("run", sort=False)
        for r in runs_of(table):
            if not isinstance(r.overrides, tuple):
                raise KeyError(f"{source}: no overrides column; allowed: {CSV_HEADER}")
            dist = dist_spec(r)
            run = (r.algo, r.env, dist, str(r.seed), frozenset(r.overrides))
            if run in seen and seen[run] != source:
                raise KeyError(
                    f"{source}: the run {run[:4]} {sorted(run[4])} is also in {seen[run]}"
                )
            seen[run] = source
            ov = json.dumps(list(r.overrides))
            points = values.get_group(r.run)
            rows += [
                [r.algo, r.env, dist, r.seed, frames, f"{value:.6g}", ov]
                for frames, value in zip(points.frames, points.value, strict=True)
            ]
    if not rows:
        raise FileNotFoundError(f"no finished runs under {', '.join(map(str, sources(sweep_dir)))}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")  # OUT may be one of the sources
    with open(partial, "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows([CSV_HEADER, *rows])
    partial.replace(out)
    return out


def final_return(run_dir: str | Path, metric: str = "eval/return", last: int = LAST) -> float:
    """The selection rule's number: the mean of a run's last ``last`` evaluations."""
    values = _metrics(Path(run_dir))
    values = values.value[values.metric == metric]
    if values.empty:
        raise KeyError(f"{run_dir}: no {metric} in its {CSV_NAME}")
    return float(np.mean(values.to_numpy()[-last:]))
