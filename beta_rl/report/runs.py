"""Finding runs and reading their curves: sweep directories, curves CSVs, the presets.

A run is a Hydra job directory (``.hydra/overrides.yaml``, ``.hydra/config.yaml``,
``metrics.csv``). It is finished when it has written ``summary.json`` (:func:`write_summary`, the
last thing ``beta_rl.train`` does); a run of an older version, which wrote no summary, counts as
finished when it has its ``learning_curve.png``. A curves CSV (:func:`export_curves`) stands for
the sweep it was written from.
"""

from __future__ import annotations

import csv
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from beta_rl.loggers import SUMMARY, read_metrics

#: A run's final return: the mean of its last this many evaluations within the budget.
LAST = 3
#: The completion marker a run writes when it ends, with its final metrics.

#: The completion marker of runs written before :data:`SUMMARY` existed.
OLD_MARKER = "learning_curve.png"
CSV_HEADER = ["algo", "env", "dist", "seed", "frames", "value", "overrides"]


@dataclass
class Curve:
    """One run's evaluation curve and what groups it (a sweep's run, or a curves CSV's rows)."""

    panel: str  # the env's name, or ``key=value`` of ``--panel key``
    label: str  # the group: the run's overrides minus seed, the panel key and the shared ones
    seed: int
    algo: str
    env: str
    dist: str  # the distribution's name (beta, gaussian, ...)
    frames: np.ndarray
    values: np.ndarray
    threshold: float | None = None  # the run config's experiment.thresholds.<env>, if any
    overrides: dict[str, str] = field(default_factory=dict)  # what the label is made from


def finished(run: Path) -> bool:
    """Whether the run ended: its ``summary.json``, or for an older run its learning curve."""
    return (run / SUMMARY).exists() or (run / OLD_MARKER).exists()


def _overrides(path: Path) -> dict[str, str]:
    return dict(o.split("=", 1) for o in OmegaConf.load(path))


def _finished_runs(sweep_dir: str | Path) -> list[tuple[Path, dict[str, str]]]:
    runs = []
    for overrides_file in sorted(Path(sweep_dir).glob("**/.hydra/overrides.yaml")):
        run = overrides_file.parent.parent
        if not finished(run):
            print(f"beta-rl-report: skipping unfinished run {run}", file=sys.stderr)
            continue
        runs.append((run, _overrides(overrides_file)))
    return runs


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


def labelled(curves: list[Curve], panel: str) -> list[Curve]:
    """Give each curve its group label (:func:`_labels` over all of them)."""
    items = [(c.panel, c.overrides) for c in curves]
    for curve, label in zip(curves, _labels(items, panel), strict=True):
        curve.label = label
    return curves


def find_runs(sweep_dir: str | Path, panel: str = "env") -> dict[str, dict[str, list[Path]]]:
    """Finished runs under ``sweep_dir`` as ``{panel value: {group label: [run dirs]}}``.

    Unfinished runs are skipped with a line on stderr. ``panel`` is ``env`` (the task's name) or
    an override key shared by the sweep (e.g. ``replay_ratio``). The label is the run's overrides
    minus ``seed``, the panel key and every override all runs of that panel share.
    """
    runs = _finished_runs(sweep_dir)
    keys = [
        _panel_key(panel, OmegaConf.load(r / ".hydra" / "config.yaml").env.name, o, r)
        for r, o in runs
    ]
    groups: dict[str, dict[str, list[Path]]] = {}
    labels = _labels(list(zip(keys, (o for _, o in runs), strict=True)), panel)
    for (run, _), key, label in zip(runs, keys, labels, strict=True):
        groups.setdefault(key, {}).setdefault(label, []).append(run)
    return groups


def sweep_curves(sweep_dir: str | Path, metric: str = "eval/return", panel: str = "env"):
    """The ``metric`` curve of every finished run under ``sweep_dir``, labelled as
    :func:`find_runs` groups them."""
    curves = []
    for run, overrides in _finished_runs(sweep_dir):
        cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
        x, y = zip(*read_metrics(run)[metric], strict=True)
        threshold = OmegaConf.select(cfg, f"experiment.thresholds.{cfg.env.name}", default=None)
        curves.append(
            Curve(
                _panel_key(panel, cfg.env.name, overrides, run), "", int(cfg.seed), cfg.algo.name,
                cfg.env.name, cfg.dist.name, np.asarray(x, float), np.asarray(y, float),
                None if threshold is None else float(threshold), overrides,
            )
        )  # fmt: skip
    return labelled(curves, panel)


def csv_curves(path: str | Path, panel: str = "env") -> list[Curve]:
    """The curves of a compact CSV written by :func:`export_curves` (``--curves``).

    With its ``overrides`` column the groups are those of the sweep it came from; a file without
    it (written before that column) is grouped by ``algo`` and ``dist`` (with the Gaussian's
    options, e.g. ``dist=gaussian[clip=env;sigma=softplus;sigma_init=0.8]``).
    """
    runs: dict[tuple, list[tuple[int, float]]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            key = (row["algo"], row["env"], row["dist"], int(row["seed"]), row.get("overrides"))
            runs.setdefault(key, []).append((int(row["frames"]), float(row["value"])))
    if not runs:
        raise FileNotFoundError(f"no curves in {path}")
    curves = []
    for (algo, env, dist, seed, overrides), points in runs.items():
        if overrides:
            ov = dict(o.split("=", 1) for o in json.loads(overrides))
        else:
            ov = {"algo": algo, "dist": dist}
        x, y = zip(*sorted(points), strict=True)
        curves.append(
            Curve(
                _panel_key(panel, env, ov, path), "", seed, algo, env, dist.split("[", 1)[0],
                np.array(x, float), np.array(y, float), overrides=ov,
            )
        )  # fmt: skip
    return labelled(curves, panel)


def load_curves(source: str | Path, metric: str = "eval/return", panel: str = "env"):
    """A sweep directory's runs, or the rows of a curves CSV (``--curves``)."""
    source = Path(source)
    if source.suffix == ".csv" and source.is_file():
        return csv_curves(source, panel)
    curves = sweep_curves(source, metric, panel)
    if not curves:
        raise FileNotFoundError(f"no finished runs under {source}")
    return curves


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
        KeyError: one run (its seed and overrides) in two sources.
    """
    rows: list[list] = []
    seen: dict[tuple, Path] = {}

    def add(source: Path, run: tuple, points: list[list]) -> None:
        if run in seen and seen[run] != source:
            raise KeyError(f"{source}: the run {run[:4]} {sorted(run[4])} is also in {seen[run]}")
        seen[run] = source
        rows.extend(points)

    for source in sources(sweep_dir):
        if source.suffix == ".csv" and source.is_file():
            with open(source, newline="") as f:
                reader = csv.DictReader(f)
                if reader.fieldnames != CSV_HEADER:
                    raise KeyError(f"{source}: columns {reader.fieldnames}; allowed: {CSV_HEADER}")
                for row in reader:
                    run = (
                        *(row[k] for k in CSV_HEADER[:4]),
                        frozenset(json.loads(row["overrides"])),
                    )
                    add(source, run, [[row[k] for k in CSV_HEADER]])
            continue
        for run, overrides in _finished_runs(source):
            cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
            options = ";".join(
                f"{k}={cfg.dist[k]}"
                for k in ("clip", "sigma", "sigma_init")
                if cfg.dist.get(k) is not None
            )
            dist = f"{cfg.dist.name}[{options}]" if options else cfg.dist.name
            listed = [f"{k}={v}" for k, v in overrides.items()]
            ov = json.dumps(listed)
            key = (cfg.algo.name, cfg.env.name, dist, str(cfg.seed), frozenset(listed))
            add(
                source,
                key,
                [
                    [cfg.algo.name, cfg.env.name, dist, cfg.seed, int(frames), f"{value:.6g}", ov]
                    for frames, value in read_metrics(run)[metric]
                ],
            )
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
    values = [v for _, v in read_metrics(run_dir)[metric][-last:]]
    return float(np.mean(values))
