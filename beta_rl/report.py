"""Figures and tables from runs' ``metrics.csv`` files.

``beta-rl-report SWEEP_DIR`` (or a curves CSV written by ``--curves``) groups the finished runs of
a sweep by their overrides (seed aside), one panel per environment (or per value of ``--panel
KEY``, e.g. ``replay_ratio``), and writes ``report.md`` (one table, printed too) and ``report.png``
(one figure). All statistics are rliable's (Agarwal et al., NeurIPS 2021; stratified bootstrap
over runs, 95% percentile intervals): per group the final return (the mean of a run's last 3
evaluations) as IQM (from 4 runs on; below, "mean (n = k)" and each run) and mean, Tianshou's
metric (the max over evaluations of the mean curve within the budget), the frames to the preset's
threshold per run and as IQM; Beta against Gaussian the probability of improvement, the ratio of
frames to the threshold, each with its interval, and over several tasks the aggregate; the
figure's learning curves carry IQM (or mean) bands above the performance profiles.

``beta-rl-report --tuning SWEEP_DIR|CURVES.csv ... [--write-tuned conf/tuned]`` prints the table
of a tuning sweep (``+experiment=fig4_1_tune``; its directories and curves CSVs put together) and,
with ``--write-tuned``, writes each winner's settings as the per-(algo, env, dist) defaults of the
``tuned`` config group.

``beta-rl-report --rollouts OUT.png RUN_DIR...`` draws, for each run of the off-road
task, deterministic episodes of its last checkpoint's policy on the same procedural maps (one row
per run): the terrain, the path driven and the vehicle at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import logging
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend
from matplotlib.ticker import EngFormatter
from omegaconf import OmegaConf

from beta_rl.loggers import read_metrics

__all__ = [
    "TIANSHOU_TRPO_1M",
    "Curve",
    "Group",
    "aggregate_over_tasks",
    "atv_rollouts",
    "bootstrap_ci",
    "compare",
    "csv_curves",
    "export_curves",
    "find_runs",
    "iqm",
    "load_curves",
    "plot_learning_curve",
    "preset_thresholds",
    "report",
    "report_table",
    "summarize",
    "sweep_curves",
    "tuning",
]


def plot_learning_curve(run_dir: str | Path, title: str = "") -> Path:
    """Write ``learning_curve.png``: training episode returns and deterministic evaluation
    returns against environment frames."""
    run_dir = Path(run_dir)
    series = read_metrics(run_dir)
    fig = Figure(figsize=(6, 3.6), dpi=100)
    ax = fig.subplots()
    for key, label, style in (
        ("train/episode_return", "train (stochastic)", dict(alpha=0.5, lw=1)),
        ("eval/return", "eval (mean action)", dict(lw=2, marker="o", ms=3)),
    ):
        if key in series:
            x, y = zip(*series[key], strict=True)
            ax.plot(x, y, label=label, **style)
    ax.set_xlabel("environment frames")
    ax.xaxis.set_major_formatter(EngFormatter())  # 400k, not 400000
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = run_dir / "learning_curve.png"
    fig.savefig(out)
    return out


#: Tianshou's TRPO benchmark on the same three tasks (MuJoCo v4, 1M environment steps, 10 seeds):
#: the max over evaluations of the mean curve within the budget, ± 1 std over seeds. Source: the
#: TRPO table of Tianshou's MuJoCo benchmark, examples/mujoco/README.md of
#: https://github.com/thu-ml/tianshou ("TRPO": Humanoid 810.1 ± 126.1, InvertedDoublePendulum
#: 8435.2 ± 1073.3, InvertedPendulum 1000.0 ± 0.0), as issue 15 quotes it.
TIANSHOU_TRPO_1M: dict[str, tuple[float, float]] = {
    "humanoid": (810.0, 126.0),
    "inverted_double_pendulum": (8435.0, 1073.0),
    "inverted_pendulum": (1000.0, 0.0),
}

#: IQM only from this many runs on: with 3 the 25% trimmed mean trims nothing (it is the mean).
MIN_RUNS_IQM = 4
#: Bootstrap replications of every interval (rliable's stratified bootstrap, percentile, 95%);
#: ``--reps``. 2,000 keeps a 10-seed Pendulum report to seconds; rliable's default is 50,000.
REPS = 2000
#: A run's final return: the mean of its last this many evaluations within the budget.
LAST = 3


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


def _finished_runs(sweep_dir: str | Path) -> list[tuple[Path, dict[str, str]]]:
    runs = []
    for overrides_file in sorted(Path(sweep_dir).glob("**/.hydra/overrides.yaml")):
        run = overrides_file.parent.parent
        if not (run / "learning_curve.png").exists():
            print(f"beta-rl-report: skipping unfinished run {run}", file=sys.stderr)
            continue
        runs.append((run, dict(o.split("=", 1) for o in OmegaConf.load(overrides_file))))
    return runs


def find_runs(sweep_dir: str | Path, panel: str = "env") -> dict[str, dict[str, list[Path]]]:
    """Finished runs under ``sweep_dir`` as ``{panel value: {group label: [run dirs]}}``.

    A run is finished when it has written ``learning_curve.png`` (the last thing a run does);
    others are skipped with a line on stderr. ``panel`` is ``env`` (the task's name) or an
    override key shared by the sweep (e.g. ``replay_ratio``). The label is the run's overrides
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
    runs = _finished_runs(sweep_dir)
    items, curves = [], []
    for run, overrides in runs:
        cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
        x, y = zip(*read_metrics(run)[metric], strict=True)
        threshold = OmegaConf.select(cfg, f"experiment.thresholds.{cfg.env.name}", default=None)
        key = _panel_key(panel, cfg.env.name, overrides, run)
        items.append((key, overrides))
        curves.append(
            Curve(
                key, "", int(cfg.seed), cfg.algo.name, cfg.env.name, cfg.dist.name,
                np.asarray(x, float), np.asarray(y, float),
                None if threshold is None else float(threshold),
            )
        )  # fmt: skip
    return _labelled(curves, items, panel)


def _labelled(curves: list[Curve], items: list, panel: str) -> list[Curve]:
    """Give each curve its overrides and its group label (:func:`_labels` over all of them)."""
    for curve, (_, overrides), label in zip(curves, items, _labels(items, panel), strict=True):
        curve.overrides, curve.label = overrides, label
    return curves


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
    items, curves = [], []
    for (algo, env, dist, seed, overrides), points in runs.items():
        if overrides:
            ov = dict(o.split("=", 1) for o in json.loads(overrides))
        else:
            ov = {"algo": algo, "dist": dist}
        key = _panel_key(panel, env, ov, path)
        items.append((key, ov))
        x, y = zip(*sorted(points), strict=True)
        name = dist.split("[", 1)[0]
        curves.append(Curve(key, "", seed, algo, env, name, np.array(x, float), np.array(y, float)))
    return _labelled(curves, items, panel)


@cache
def preset_thresholds() -> dict[tuple[str, str], float]:
    """``{(algo, env): threshold}`` from the presets' ``experiment.thresholds`` (conf/experiment/),
    for curves whose run config has none (a curves CSV, a sweep run before they were fixed). A
    preset's algorithm is its ``override /algo``; two presets that disagree give none."""
    from beta_rl import conf

    found: dict[tuple[str, str], set[float]] = defaultdict(set)
    for path in sorted((Path(conf.__file__).parent / "experiment").glob("*.yaml")):
        preset = OmegaConf.load(path)
        algo = next(
            (d["override /algo"] for d in preset.get("defaults", []) if "override /algo" in d),
            None,
        )
        thresholds = OmegaConf.select(preset, "experiment.thresholds", default=None) or {}
        for env, value in thresholds.items():
            found[(algo, env)].add(float(value))
    return {k: v.pop() for k, v in found.items() if len(v) == 1}


def _cut(curve: Curve, budget: float) -> tuple[np.ndarray, np.ndarray]:
    keep = curve.frames <= budget
    return curve.frames[keep], curve.values[keep]


@contextlib.contextmanager
def _root_logging_kept():
    """rliable logs through absl, whose first call installs a stderr handler on the root logger
    (logging.basicConfig). Keep the root's handlers as they were: the report has no log, and a
    handler bound to a stream that is later closed breaks the next user of ``logging``."""
    handlers = logging.root.handlers[:]
    try:
        yield
    finally:
        logging.root.handlers[:] = handlers


def _bootstrap(scores, func, reps: int) -> tuple[np.ndarray, np.ndarray]:
    """rliable's stratified bootstrap (percentile, 95%) of ``func`` over runs.

    ``scores`` is a ``num_runs × num_tasks (× ...)`` matrix, or a list of them for a statistic of
    several independently resampled groups (P(X > Y), a ratio). rliable draws its resamples from
    numpy's global generator: it is seeded here (0) and restored, so a report is reproducible.

    Returns:
        ``(point estimate, [lower, upper])``.
    """
    from rliable import library as rly

    state = np.random.get_state()
    np.random.seed(0)
    try:
        with _root_logging_kept():
            point, ci = rly.get_interval_estimates({"x": scores}, func, reps=reps)
    finally:
        np.random.set_state(state)
    return np.asarray(point["x"], float), np.asarray(ci["x"], float)


def iqm(values: np.ndarray) -> float:
    """The interquartile mean (rliable's ``aggregate_iqm``: the 25% trimmed mean of all values)."""
    from rliable import metrics

    return float(metrics.aggregate_iqm(np.asarray(values, float).reshape(-1, 1)))


def bootstrap_ci(
    values: np.ndarray, stat=iqm, samples: int = REPS, level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """A 95% interval of ``stat`` over runs: rliable's stratified bootstrap (one task), seeded.

    ``level`` and ``seed`` are kept for callers of the earlier version: only 0.95 and 0 are used.
    """
    if level != 0.95 or seed != 0:
        raise ValueError("bootstrap_ci: rliable's 95% interval with seed 0 only")
    x = np.asarray(values, float).reshape(-1, 1)
    _, ci = _bootstrap(x, lambda s: np.array([stat(s.ravel())]), samples)
    return float(ci[0, 0]), float(ci[1, 0])


@dataclass
class Group:
    """A group's numbers: the table's row."""

    panel: str
    label: str
    algo: str
    env: str
    dist: str
    seeds: list[int]
    budget: float  # the last evaluation every run of the group has (or --budget if smaller)
    finals: np.ndarray  # per run: the mean of its last LAST evaluations within the budget
    grid: np.ndarray  # the first run's evaluation frames within the budget
    curves: np.ndarray  # runs × grid, each run interpolated on the grid
    stats: dict | None  # {"iqm": (point, lo, hi), "mean": (...)} from MIN_RUNS_IQM runs on
    threshold: float | None
    reach: np.ndarray | None  # per run: frames of its first evaluation >= threshold (or budget)
    reached: np.ndarray | None  # per run: did it reach the threshold within the budget
    reach_stats: tuple | None  # IQM of reach with its interval, from MIN_RUNS_IQM runs on
    fallback: np.ndarray | None  # per run: its fall-back share (:func:`fallback_share`), NaN if
    # it never reaches the threshold

    @property
    def n(self) -> int:
        return len(self.seeds)

    @property
    def best_of_mean_curve(self) -> tuple[float, float, float]:
        """Tianshou's metric: the max over evaluations of the mean curve within the budget,
        with the std over runs there and the frames where it is."""
        mean = self.curves.mean(0)
        i = int(np.argmax(mean))
        return float(mean[i]), float(self.curves[:, i].std()), float(self.grid[i])


def fallback_share(values: np.ndarray, threshold: float) -> float:
    """The fraction of a run's evaluations after its first one at or above ``threshold`` that
    lie below it (0: it never falls back; NaN: it never reaches the threshold). The measure of
    the thesis' "plummets ..., then repeats" fixed in ``conf/experiment/fig4_2_acer.yaml``."""
    hit = np.nonzero(values >= threshold)[0]
    if not hit.size:
        return float("nan")
    later = values[hit[0] + 1 :]
    return float(np.mean(later < threshold)) if later.size else 0.0


def _iqm_and_mean(s: np.ndarray) -> np.ndarray:
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s)])


def summarize(
    curves: Sequence[Curve],
    threshold: float | None = None,
    budget: float | None = None,
    reps: int = REPS,
) -> Group:
    """The numbers of one group of runs (one env × dist × other overrides; seeds apart).

    Args:
        curves: the group's runs.
        threshold: the return to reach; None: the runs' ``experiment.thresholds.<env>``, else the
            preset's (:func:`preset_thresholds`), else none.
        budget: cut the curves at these frames (default: the shortest run's last evaluation).
        reps: bootstrap replications.
    """
    curves = sorted(curves, key=lambda c: c.seed)
    first = curves[0]
    end = min(float(c.frames[-1]) for c in curves)
    budget = end if budget is None else min(budget, end)
    finals = np.array([np.mean(_cut(c, budget)[1][-LAST:]) for c in curves])
    grid = _cut(first, budget)[0]
    matrix = np.stack([np.interp(grid, *_cut(c, budget)) for c in curves])
    enough = len(curves) >= MIN_RUNS_IQM
    stats = None
    if enough:
        point, ci = _bootstrap(finals.reshape(-1, 1), _iqm_and_mean, reps)
        stats = {k: (point[i], ci[0, i], ci[1, i]) for i, k in enumerate(("iqm", "mean"))}
    if threshold is None:
        threshold = first.threshold
    if threshold is None:
        threshold = preset_thresholds().get((first.algo, first.env))
    reach = reached = reach_stats = fallback = None
    if threshold is not None:
        reach, reached = np.empty(len(curves)), np.zeros(len(curves), bool)
        fallback = np.empty(len(curves))
        for i, c in enumerate(curves):
            x, y = _cut(c, budget)
            hit = np.nonzero(y >= threshold)[0]
            reached[i] = hit.size > 0
            reach[i] = x[hit[0]] if hit.size else budget  # never: counted at the budget
            fallback[i] = fallback_share(y, threshold)
        if enough:
            point, ci = _bootstrap(reach.reshape(-1, 1), _iqm_and_mean, reps)
            reach_stats = (point[0], ci[0, 0], ci[1, 0])
    return Group(
        first.panel, first.label, first.algo, first.env, first.dist, [c.seed for c in curves],
        budget, finals, grid, matrix, stats, threshold, reach, reached, reach_stats, fallback,
    )  # fmt: skip


def _point(x: np.ndarray) -> float:
    """IQM from MIN_RUNS_IQM runs on, else the mean: the number a group is summed up by."""
    return iqm(x) if len(x) >= MIN_RUNS_IQM else float(np.mean(x))


def _poi(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    from rliable import metrics

    return np.array([metrics.probability_of_improvement(x, y)])


def compare(beta: Group, gaussian: Group, reps: int = REPS) -> dict:
    """Beta against a Gaussian group of the same panel and other overrides.

    Returns:
        ``poi``: P(Beta > Gaussian) of the final returns (rliable's probability of improvement,
        the Mann–Whitney U statistic over all run pairs), ``(point, lo, hi)`` with its interval
        when both have MIN_RUNS_IQM runs, else ``(point, None, None)``; ``diff``: Beta − Gaussian of
        the groups' IQM (or mean); ``ratio``: frames to the threshold, Beta / Gaussian, of the
        groups' IQM (or mean) of per-run frames (a run that never reaches it counted at the
        budget), ``(point, lo, hi)`` or None without a threshold; ``steady``: P(Beta's fall-back
        share < the Gaussian's) over the runs that reach the threshold (ties count half),
        ``(point, lo, hi)`` with its interval when both groups have MIN_RUNS_IQM such runs,
        ``(point, None, None)`` with fewer, None without a threshold or such runs.
    """
    enough = min(beta.n, gaussian.n) >= MIN_RUNS_IQM
    b, g = beta.finals.reshape(-1, 1), gaussian.finals.reshape(-1, 1)
    out = {
        "poi": _two_groups(b, g, _poi, reps, enough),
        "diff": _point(beta.finals) - _point(gaussian.finals),
        "ratio": None,
        "steady": None,
    }
    if beta.reach is not None and gaussian.reach is not None:
        stat = iqm if enough else np.mean

        def ratio(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.array([stat(x) / stat(y)])

        out["ratio"] = _two_groups(beta.reach.reshape(-1, 1), gaussian.reach.reshape(-1, 1),
                                   ratio, reps, enough)  # fmt: skip
        # Lower shares are better: P(-share_B > -share_G) is P(share_B < share_G).
        fb, fg = (-f[~np.isnan(f)].reshape(-1, 1) for f in (beta.fallback, gaussian.fallback))
        if min(len(fb), len(fg)) > 0:
            out["steady"] = _two_groups(fb, fg, _poi, reps, min(len(fb), len(fg)) >= MIN_RUNS_IQM)
    return out


def _two_groups(x: np.ndarray, y: np.ndarray, func, reps: int, interval: bool) -> tuple:
    """``func(x, y)`` as ``(point, lo, hi)`` with its interval, or ``(point, None, None)``."""
    if not interval:
        return (float(func(x, y)[0]), None, None)
    point, ci = _bootstrap([x, y], func, reps)
    return (point[0], ci[0, 0], ci[1, 0])


def aggregate_over_tasks(pairs: Sequence[tuple[Group, Group]], reps: int = REPS) -> dict | None:
    """P(Beta > Gaussian) over several tasks (rliable: the average over tasks of the per-task
    probability, runs resampled within each task), and the IQM of each distribution's final
    returns min–max normalized per task (by the lowest and highest final return of either
    distribution's runs on that task), with intervals. None unless every task has the same number
    of runs (at least MIN_RUNS_IQM) per distribution: rliable's score matrices are runs × tasks.
    """
    nb, ng = {p[0].n for p in pairs}, {p[1].n for p in pairs}
    if len(pairs) < 2 or len(nb) > 1 or len(ng) > 1 or min(*nb, *ng) < MIN_RUNS_IQM:
        return None
    b = np.stack([p[0].finals for p in pairs], axis=1)  # runs × tasks
    g = np.stack([p[1].finals for p in pairs], axis=1)
    point, ci = _bootstrap([b, g], _poi, reps)
    out = {"poi": (point[0], ci[0, 0], ci[1, 0])}
    lo, hi = np.minimum(b.min(0), g.min(0)), np.maximum(b.max(0), g.max(0))
    span = np.where(hi > lo, hi - lo, 1.0)
    for name, s in (("beta", b), ("gaussian", g)):
        point, ci = _bootstrap((s - lo) / span, lambda x: _iqm_and_mean(x)[:1], reps)
        out[name] = (point[0], ci[0, 0], ci[1, 0])
    return out


def _value(g: Group | Curve, key: str) -> str | None:
    """The value of override ``key`` in the group's label, or None."""
    return next((t.split("=", 1)[1] for t in g.label.split() if t.startswith(f"{key}=")), None)


def _order(value: str) -> tuple:
    """Numbers in numeric order (0.25 < 1 < 4), before other values in text order."""
    try:
        return (0, float(value), "")
    except ValueError:
        return (1, 0.0, value)


def _pairs(groups: Sequence[Group], versus: str = "dist") -> list[tuple[Group, Group, str]]:
    """``(a, b, rest)``: groups of one panel whose labels differ only in the ``versus`` override:
    Beta against each Gaussian for ``dist``; for another key, each of its values against the
    panel's lowest (e.g. ``replay_ratio=4`` against ``replay_ratio=0.25``). Only ``panel``,
    ``label`` and ``dist`` are read, so a :class:`Curve` can stand for its group."""

    def rest(g: Group) -> str:
        return " ".join(t for t in g.label.split() if not t.startswith(f"{versus}=")) or "—"

    out = []
    if versus == "dist":
        for b in groups:
            if b.dist != "beta":
                continue
            for g in groups:
                if g.dist.startswith("gaussian") and g.panel == b.panel and rest(g) == rest(b):
                    out.append((b, g, rest(b)))
        return out
    alike: dict[tuple[str, str], list] = defaultdict(list)  # (panel, rest): its groups
    for g in groups:
        if _value(g, versus) is not None:
            alike[(g.panel, rest(g))].append(g)
    for (_, r), same in alike.items():
        base, *others = sorted(same, key=lambda g: _order(_value(g, versus)))
        out += [(a, base, r) for a in others]
    return out


def _ci(p: tuple | None, fmt: str = "{:.1f}") -> str:
    return f"{fmt.format(p[0])} [{fmt.format(p[1])}, {fmt.format(p[2])}]"


def _k(frames: float) -> str:
    """Frames in 3 significant digits: 59.9k, 400k, 1M."""
    return f"{frames / 1e6:.3g}M" if frames >= 1e6 else f"{frames / 1e3:.3g}k"


def load_curves(source: str | Path, metric: str = "eval/return", panel: str = "env"):
    """A sweep directory's runs, or the rows of a curves CSV (``--curves``)."""
    source = Path(source)
    if source.suffix == ".csv" and source.is_file():
        return csv_curves(source, panel)
    curves = sweep_curves(source, metric, panel)
    if not curves:
        raise FileNotFoundError(f"no finished runs under {source}")
    return curves


def report_table(
    groups: Sequence[Group],
    panel: str = "env",
    reps: int = REPS,
    budget_given: bool = False,
    versus: str = "dist",
) -> str:
    """The markdown of the report: the groups' table, the pairs of :func:`_pairs` (Beta against
    Gaussian by default), and the caption."""
    any_iqm = any(g.n >= MIN_RUNS_IQM for g in groups)
    any_threshold = any(g.threshold is not None for g in groups)
    tianshou = any(g.algo == "trpo" and g.env in TIANSHOU_TRPO_1M for g in groups)
    head = [panel, "group", "runs", "budget (frames)"]
    if any_iqm:
        head.append("final return: IQM [95% CI]")
    head += ["final return: mean [95% CI]", "max of mean curve ± std (at frames)"]
    if any_threshold:
        head += ["threshold", "frames to it, per run"]
        head.append("frames to it: IQM [95% CI]" if any_iqm else "frames to it: mean")
        head.append("fall-back share: mean (runs that fall back / reach it)")
    if tianshou:
        head.append("Tianshou TRPO 1M (max of mean curve ± std, 10 seeds)")
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for g in groups:
        row = [g.panel, g.label, str(g.n), f"{g.budget:,.0f}"]
        if g.stats is not None:
            if any_iqm:
                row.append(_ci(g.stats["iqm"]))
            row.append(_ci(g.stats["mean"]))
        else:
            if any_iqm:
                row.append(f"— (n = {g.n})")
            runs = " / ".join(f"{v:.1f}" for v in g.finals)
            row.append(f"mean (n = {g.n}): {g.finals.mean():.1f} (runs {runs})")
        best, std, at = g.best_of_mean_curve
        row.append(f"{best:.1f} ± {std:.1f} ({at:,.0f})")
        if any_threshold:
            if g.threshold is None:
                row += ["—", "—", "—", "—"]
            else:
                per_run = " ".join(
                    _k(f) if hit else f"≥{_k(f)}" for f, hit in zip(g.reach, g.reached, strict=True)
                )
                row += [f"{g.threshold:g}", f"{per_run} ({int(g.reached.sum())}/{g.n} reach it)"]
                if g.reach_stats is not None:
                    row.append("IQM " + _ci(g.reach_stats, "{:,.0f}"))
                else:
                    row.append(f"mean (n = {g.n}): {g.reach.mean():,.0f}")
                shares = g.fallback[~np.isnan(g.fallback)]
                row.append(
                    f"{shares.mean():.2f} ({int((shares > 0).sum())}/{len(shares)})"
                    if len(shares)
                    else "— (none reach it)"
                )
        if tianshou:
            ref = TIANSHOU_TRPO_1M.get(g.env) if g.algo == "trpo" else None
            row.append(f"{ref[0]:,.0f} ± {ref[1]:,.0f}" if ref else "—")
        lines.append("| " + " | ".join(row) + " |")
    pairs = _pairs(groups, versus)
    a_name, b_name = ("Beta", "Gaussian") if versus == "dist" else ("A", "B")
    if pairs:
        cols = [
            panel,
            f"group{'' if versus == 'dist' else ': A vs B'}",
            f"P({a_name} > {b_name}) [95% CI]",
            f"final return: {a_name} − {b_name} "
            f"({'IQM, or mean below 4 runs' if any_iqm else 'means'})",
            f"frames to the threshold: {a_name} / {b_name} [95% CI]",
        ]
        if any_threshold:
            cols.append(f"P({a_name} falls back less) [95% CI]")
        lines += ["", "| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
        by_rest: dict[tuple[str, str], list] = defaultdict(list)
        for b, g, rest in pairs:
            c = compare(b, g, reps)
            by_rest[(rest, g.label)].append((b, g))
            poi = _ci(c["poi"], "{:.2f}") if c["poi"][1] is not None else (
                f"{c['poi'][0]:.2f} (n = {b.n}, {g.n}: no interval)"
            )  # fmt: skip
            if c["ratio"] is None:
                ratio = "—"
            elif c["ratio"][1] is not None:
                ratio = _ci(c["ratio"], "{:.2f}")
            else:
                ratio = f"{c['ratio'][0]:.2f} (means, n = {b.n}, {g.n}: no interval)"
            if versus != "dist":
                name = f"{versus}={_value(b, versus)} vs {versus}={_value(g, versus)}"
                name += "" if rest == "—" else f" ({rest})"
            elif len({x.label for _, x, _ in pairs if x.panel == b.panel}) == 1:
                name = rest
            else:
                name = f"{rest} vs {g.label}"
            row = [b.panel, name, poi, f"{c['diff']:+.1f}", ratio]
            if any_threshold:
                steady = c["steady"]
                if steady is None:
                    row.append("—")
                elif steady[1] is not None:
                    row.append(_ci(steady, "{:.2f}"))
                else:
                    row.append(
                        f"{steady[0]:.2f} (fewer than {MIN_RUNS_IQM} runs reach it: no interval)"
                    )
            lines.append("| " + " | ".join(row) + " |")
        for (rest, _), tasks in by_rest.items() if versus == "dist" else ():
            agg = aggregate_over_tasks(tasks, reps)
            if agg is not None:
                lines.append(
                    f"| all {len(tasks)} | {rest} | "
                    f"{_ci(agg['poi'], '{:.2f}')} | normalized IQM: Beta "
                    f"{_ci(agg['beta'], '{:.2f}')}, Gaussian {_ci(agg['gaussian'], '{:.2f}')} | — |"
                    + (" — |" if any_threshold else "")
                )
    budget = "--budget" if budget_given else "the last evaluation all runs of the group have"
    caption = [
        "",
        f"Final return: the mean of a run's last {LAST} evaluations within the budget ({budget}). "
        "Max of mean curve: Tianshou's metric, the highest point of the mean curve over runs "
        "within the budget, ± the std over runs at that evaluation. "
        + (
            f"IQM (the 25% trimmed mean) only from {MIN_RUNS_IQM} runs on; below, the mean and "
            "each run. 95% intervals: rliable's stratified bootstrap over runs (percentile, "
            f"{reps:,} replications, seed 0)."
            if any_iqm
            else f"Every group has fewer than {MIN_RUNS_IQM} runs: the mean and each run, no "
            "interquartile mean and no bootstrap interval (too few runs to carry one)."
        ),
    ]
    if any_threshold:
        caption.append(
            "Frames to the threshold (fixed in the preset before the runs, `experiment.thresholds`,"
            " or `--threshold`): a run's first evaluation at or above it; a run that never reaches"
            " it within the budget is counted at the budget (marked ≥: right-censored, so its "
            "true value is larger and a group's frames are a lower bound). Ratio below 1: "
            f"{a_name} reaches it in fewer frames. Fall-back share: the fraction of a run's "
            "evaluations after its first one at or above the threshold that lie below it "
            "(runs that never reach it have none); its mean over the runs that reach it. "
            f"P({a_name} falls back less): rliable's probability of improvement of the shares "
            "(lower is better; ties count half), over the runs that reach the threshold."
        )
    if pairs and versus == "dist":
        caption.append(
            "P(Beta > Gaussian): rliable's probability of improvement of the final returns "
            "(the chance that a random Beta run ends above a random Gaussian run; 0.5: no "
            "difference)"
            + (
                f"; the 'all' rows average it over the {panel} panels and give the IQM of each "
                "distribution's final returns min–max normalized per panel (by the lowest and "
                "highest final return of either distribution in that panel)."
                if any_iqm
                else "."
            )
        )
    elif pairs:
        caption.append(
            f"A vs B: two groups of a panel that differ only in {versus}, B the panel's lowest "
            f"{versus}. P(A > B): rliable's probability of improvement of the final returns (the "
            "chance that a random run of A ends above a random run of B; 0.5: no difference)."
        )
    if tianshou:
        caption.append(
            "Tianshou TRPO 1M: Tianshou's MuJoCo benchmark (v4 tasks, 10 seeds), the max of the "
            "mean curve within 1M steps ± 1 std: compare it with the max-of-mean-curve column."
        )
    return "\n".join(lines + caption) + "\n"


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
    """Write ``report.md`` (:func:`report_table`) and ``report.png``: per panel the learning
    curves (IQM with its 95% pointwise stratified-bootstrap band from 4 runs on; below, the
    mean with the runs' min–max) above the performance profiles of the final returns (the
    fraction of runs ending above τ, with its 95% band).

    Args:
        sweep_dir: a sweep directory or a curves CSV written by ``--curves``, or several of
            them (their runs are put together, e.g. one sweep per task; one without a finished
            run is left out, with a line on stderr).
        metric: the curve (a sweep's; a CSV holds one).
        panel: ``env`` or an override key (e.g. ``replay_ratio``).
        threshold: the return to reach (default: the preset's, see :func:`summarize`).
        budget: cut the curves at these frames.
        reps: bootstrap replications.
        out: the directory to write to (default: the (first) sweep directory; for a CSV, the
            current directory, as ``<csv stem>_report.md`` and ``.png``).
        versus: the override the comparison table pairs groups by: ``dist`` (Beta against
            Gaussian), or another key, each of its values against the panel's lowest (e.g.
            ``--panel dist --versus replay_ratio``).
    """
    from rliable import library as rly

    sources = _sources(sweep_dir)
    source = sources[0]
    curves = []
    for s in sources:
        try:
            curves += load_curves(s, metric, panel)
        except FileNotFoundError:
            if len(sources) == 1:
                raise
            # One of several (e.g. a sweep still on its first jobs): report the others.
            print(f"beta-rl-report: no finished runs under {s}; left out", file=sys.stderr)
    if not curves:
        raise FileNotFoundError(f"no finished runs under {', '.join(map(str, sources))}")
    runs = [(c.algo, c.env, c.dist, c.seed, frozenset(c.overrides.items())) for c in curves]
    if len(set(runs)) < len(runs):
        twice = next(r for r in runs if runs.count(r) > 1)
        raise KeyError(f"the run {twice[:4]} {sorted(twice[4])} is in two of {sources}")
    if len(sources) > 1:  # one labelling over all sources: what tells their runs apart
        curves = _labelled(curves, [(c.panel, c.overrides) for c in curves], panel)
    by_group: dict[tuple[str, str], list[Curve]] = defaultdict(list)
    for c in curves:
        by_group[(c.panel, c.label)].append(c)
    # A bad --versus fails before the bootstrap (one run per group stands for it: same labels).
    if versus != "dist" and not _pairs([by_group[k][0] for k in sorted(by_group)], versus):
        labels = sorted({label for _, label in by_group})
        raise KeyError(f"--versus {versus}: no two groups of a panel differ only in it "
                       f"(the groups: {', '.join(labels)})")  # fmt: skip
    groups = [summarize(by_group[k], threshold, budget, reps) for k in sorted(by_group)]
    panels = sorted({g.panel for g in groups})
    fig = Figure(figsize=(5.5 * len(panels), 7.4), dpi=100)
    axes = fig.subplots(2, len(panels), squeeze=False)
    for col, name in enumerate(panels):
        ax, prof = axes[0, col], axes[1, col]
        mine = [g for g in groups if g.panel == name]
        finals = np.concatenate([g.finals for g in mine])
        pad = 0.05 * (finals.max() - finals.min()) or 1.0  # the profile's both ends in view
        taus = np.linspace(finals.min() - pad, finals.max() + pad, 101)
        from scipy.stats import trim_mean  # here: a training run's end-of-run plot needs no scipy

        for g in mine:
            if g.n >= MIN_RUNS_IQM:
                # Pointwise, as rliable's sample-efficiency curves: the runs are resampled
                # at each evaluation (the evaluations are the "tasks" of the score matrix).
                point, ci = _bootstrap(g.curves, lambda s: trim_mean(s, 0.25, axis=0), reps)
                band = "IQM, 95% CI"
            else:
                point, ci = g.curves.mean(0), np.stack([g.curves.min(0), g.curves.max(0)])
                band = "mean, min–max"
            (line,) = ax.plot(g.grid, point, label=f"{g.label} (n={g.n}): {band}")
            ax.fill_between(g.grid, ci[0], ci[1], alpha=0.2, color=line.get_color())
            scores = {"x": g.finals.reshape(-1, 1)}
            with _root_logging_kept():
                profile, bands = (
                    rly.create_performance_profile(
                        scores, taus, custom_profile_func=_profile, reps=reps
                    )
                    if g.n >= MIN_RUNS_IQM
                    else ({"x": _profile(scores["x"], taus)}, None)
                )
            prof_band = ": 95% CI" if bands is not None else ""
            prof.plot(
                taus, profile["x"], color=line.get_color(), label=f"{g.label} (n={g.n}){prof_band}"
            )
            if bands is not None:
                prof.fill_between(taus, *bands["x"], alpha=0.2, color=line.get_color())
        shown = {g.threshold for g in mine if g.threshold is not None}
        for t in shown:
            ax.axhline(t, color="grey", ls="--", lw=1, label=f"threshold {t:g}")
        # The legend names each line's statistic and band (the title would not fit a panel).
        ax.set_title(f"{name}: learning curves", fontsize=9)
        ax.set_xlabel("environment frames")
        ax.xaxis.set_major_formatter(EngFormatter())
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        prof.set_title(f"{name}: performance profiles of the final returns", fontsize=9)
        prof.set_xlabel(f"τ (final return: mean of the last {LAST} evaluations)")
        prof.set_ylabel("fraction of runs with final return > τ")
        prof.set_ylim(-0.02, 1.02)
        prof.grid(alpha=0.3)
        prof.legend(fontsize=7)
    fig.tight_layout()
    if out is None and source.suffix == ".csv" and source.is_file():
        out, stem = Path.cwd(), f"{source.stem}_report"
    else:
        out, stem = Path(out or source), "report"
    out.mkdir(parents=True, exist_ok=True)
    png, md = out / f"{stem}.png", out / f"{stem}.md"
    fig.savefig(png)
    md.write_text(report_table(groups, panel, reps, budget is not None, versus))
    return png, md


def _profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The score distribution: the fraction of runs above each τ (rliable's
    ``run_score_deviation``, vectorized over τ)."""
    return (np.asarray(scores).reshape(-1, 1) > np.asarray(taus)[None]).mean(0)


#: The config keys a tuning sweep (``+experiment=fig4_1_tune``) varies, besides the seed.
TUNED_KEYS = (
    "algo.lr_actor",
    "algo.lr_critic",
    "algo.normalize_advantage",
    "dist.sigma",
    "dist.sigma_init",
)


def final_return(run_dir: str | Path, metric: str = "eval/return", last: int = LAST) -> float:
    """The selection rule's number: the mean of a run's last ``last`` evaluations."""
    values = [v for _, v in read_metrics(run_dir)[metric][-last:]]
    return float(np.mean(values))


def _sources(sweep_dir: str | Path | Sequence[str | Path]) -> list[Path]:
    """One path, or several, as a list."""
    if isinstance(sweep_dir, (str, Path)):
        return [Path(sweep_dir)]
    return [Path(s) for s in sweep_dir]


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
    header = ["algo", "env", "dist", "seed", "frames", "value", "overrides"]
    rows: list[list] = []
    seen: dict[tuple, Path] = {}

    def add(source: Path, run: tuple, points: list[list]) -> None:
        if run in seen and seen[run] != source:
            raise KeyError(f"{source}: the run {run[:4]} {sorted(run[4])} is also in {seen[run]}")
        seen[run] = source
        rows.extend(points)

    for source in _sources(sweep_dir):
        if source.suffix == ".csv" and source.is_file():
            with open(source, newline="") as f:
                reader = csv.DictReader(f)
                if reader.fieldnames != header:
                    raise KeyError(f"{source}: columns {reader.fieldnames}; allowed: {header}")
                for row in reader:
                    run = (*(row[k] for k in header[:4]), frozenset(json.loads(row["overrides"])))
                    add(source, run, [[row[k] for k in header]])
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
        raise FileNotFoundError(
            f"no finished runs under {', '.join(map(str, _sources(sweep_dir)))}"
        )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")  # OUT may be one of the sources
    with open(partial, "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows([header, *rows])
    partial.replace(out)
    return out


def frames_to(run_dir: str | Path, threshold: float, metric: str = "eval/return") -> int | None:
    """The frames of a run's first evaluation at or above ``threshold`` (None: never)."""
    for frames, value in read_metrics(run_dir)[metric]:
        if value >= threshold:
            return int(frames)
    return None


def _tuning_runs(source: Path) -> list[tuple[tuple, int, float]]:
    """``((algo, env, dist, settings), seed, score)`` of every finished run of a tuning sweep
    directory, or of a curves CSV written from one (``--curves``): ``settings`` are the run's
    :data:`TUNED_KEYS` values, ``score`` its :func:`final_return` (−inf for a failed run)."""
    runs = []
    if source.suffix == ".csv":
        curves: dict[tuple, list[tuple[int, float]]] = defaultdict(list)
        with open(source, newline="") as f:
            for row in csv.DictReader(f):
                if not row.get("overrides"):
                    raise KeyError(f"{source}: no overrides column; write it again with --curves")
                key = (row["seed"], row["overrides"])
                curves[key].append((int(row["frames"]), float(row["value"])))
        for (seed, overrides), points in curves.items():
            cfg = _composed(tuple(o for o in json.loads(overrides) if not o.startswith("seed=")))
            values = [v for _, v in sorted(points)[-LAST:]]
            runs.append((_tuning_key(cfg), int(seed), float(np.mean(values))))
        return runs
    for config_file in sorted(source.glob("**/.hydra/config.yaml")):
        run = config_file.parent.parent
        failed = (run / "FAILED").exists()  # diverged or crashed: the setting cannot win
        if not failed and not (run / "learning_curve.png").exists():
            print(f"beta-rl-report: skipping unfinished run {run}", file=sys.stderr)
            continue
        cfg = OmegaConf.load(config_file)
        score = float("-inf") if failed else final_return(run)
        runs.append((_tuning_key(cfg), int(cfg.seed), score))
    return runs


def _tuning_key(cfg) -> tuple:
    settings = tuple(
        (k, OmegaConf.select(cfg, k)) for k in TUNED_KEYS if OmegaConf.select(cfg, k) is not None
    )
    return (cfg.algo.name, cfg.env.name, cfg.dist.name, settings)


@cache
def _composed(overrides: tuple[str, ...]):
    """The config a run with these command-line overrides composes to (without ``hydra``)."""
    from hydra import compose, initialize_config_module

    with initialize_config_module("beta_rl.conf", version_base=None):
        return compose("config", overrides=list(overrides))


def tuning(sources: str | Path | Sequence[str | Path], write: str | Path | None = None) -> str:
    """The table of a tuning sweep and its winners.

    ``sources`` are the sweep's directories and curves CSVs written from them (``--curves``),
    put together: e.g. the committed CSV of the first selection seeds and a sweep that adds
    seeds. Every finished run is grouped by (env, dist, the :data:`TUNED_KEYS` it sets); a
    group's score is the mean over its seeds of :func:`final_return`, −inf if a run failed
    (diverged: a NaN stopped it, see ``<run>/FAILED``). A group that lacks a seed another group
    of its (env, dist) has (a run that failed before a CSV was written, or did not finish) is
    listed with its seeds but cannot win. Per (env, dist) the complete group with the
    highest score wins; with ``write``, those of its settings that differ from the config
    groups' own values go to ``write/<algo>_<env>_<dist>.yaml``, the ``tuned`` config group that
    ``conf/config.yaml`` reads for that combination (a winner equal to the groups' values gets no
    file, and a stale one is removed: the default job's values stay in ``conf/algo/ac.yaml``).

    Returns:
        The markdown table (winners in bold), one row per group.

    Raises:
        FileNotFoundError: no finished run in any source.
        KeyError: a run (seed and settings) in two sources, or a CSV without overrides.
    """
    paths = _sources(sources)
    groups: dict[tuple, list[tuple[int, float]]] = defaultdict(list)
    for source in paths:
        for key, seed, value in _tuning_runs(source):
            if seed in (s for s, _ in groups.get(key, ())):
                raise KeyError(f"{source}: seed {seed} of {_settings(key)} is in two sources")
            groups[key].append((seed, value))
    sweep_dir = ", ".join(map(str, paths))
    if not groups:
        raise FileNotFoundError(f"no finished runs under {sweep_dir}")
    score = {k: float(np.mean([v for _, v in runs])) for k, runs in groups.items()}
    seeds_of: dict[tuple, set[int]] = defaultdict(set)
    for key, runs in groups.items():
        seeds_of[key[:3]] |= {s for s, _ in runs}
    best: dict[tuple, tuple] = {}
    for key in groups:
        head = key[:3]
        if {s for s, _ in groups[key]} != seeds_of[head]:
            continue  # incomplete: cannot win
        if head not in best or score[key] > score[best[head]]:
            best[head] = key
    lines = [
        "| algo | env | dist | settings | seeds | final return per seed | mean |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key in sorted(groups, key=lambda k: (k[:3], -score[k])):
        runs = sorted(groups[key])
        mark = "**" if best.get(key[:3]) == key else ""
        settings = _settings(key)
        per_seed = ", ".join(f"{v:.1f}" for _, v in runs)
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {mark}{settings}{mark} | "
            f"{','.join(str(s) for s, _ in runs)} | {per_seed} | {mark}{score[key]:.1f}{mark} |"
        )
    if write is not None:
        Path(write).mkdir(parents=True, exist_ok=True)
        for (algo, env, dist), key in sorted(best.items()):
            defaults = _untuned_config(algo, env, dist)
            body: dict = {}
            for k, v in key[3]:
                if OmegaConf.select(defaults, k) != v:  # only what differs from the groups' YAML
                    group, name = k.split(".")
                    body.setdefault(group, {})[name] = v
            target = Path(write) / f"{algo}_{env}_{dist}.yaml"
            if not body:  # the winner is the groups' own default (e.g. conf/algo/ac.yaml's)
                target.unlink(missing_ok=True)
                continue
            seeds = ",".join(str(s) for s, _ in sorted(groups[key]))
            named = " + ".join(
                p.name if p.suffix == ".csv" else f"{p.resolve().parent.name}/{p.resolve().name}"
                for p in paths
            )
            n = len([k for k in groups if k[:3] == (algo, env, dist)])
            text = (
                f"# @package _global_\n# Chosen by `beta-rl-report --tuning` from "
                f"{named}:\n# the best mean final return "
                f"({score[key]:.1f}) over seeds {seeds} among {n} settings.\n"
                "# Command-line overrides still win.\n"
            )
            target.write_text(text + OmegaConf.to_yaml(OmegaConf.create(body)))
    return "\n".join(lines) + "\n"


def _settings(key: tuple) -> str:
    """A tuning group's settings as ``lr_actor=0.1 lr_critic=1.0 ...``."""
    return " ".join(f"{k.split('.')[-1]}={v}" for k, v in key[3])


def _untuned_config(algo: str, env: str, dist: str):
    """The composed config of ``algo=… env=… dist=…`` without the ``tuned`` group, resolved."""
    from hydra import compose, initialize_config_module

    with initialize_config_module("beta_rl.conf", version_base=None):
        cfg = compose("config", overrides=[f"algo={algo}", f"env={env}", f"dist={dist}", "~tuned"])
    OmegaConf.resolve(cfg)
    return cfg


def atv_rollouts(
    run_dirs: Sequence[str | Path], out: str | Path, episodes: int = 3, seed: int = 123
) -> Path:
    """One row per run of the off-road task, one column per episode: a deterministic episode
    (mean action) of the policy in ``RUN_DIR/checkpoints/last.pt`` on procedural maps seeded
    ``seed, seed + 1, ...`` (the same maps for every run), drawn at its end with the path driven.
    The return of each episode is written in the figure."""
    import gymnasium as gym
    import torch
    from tensordict import TensorDict
    from torchrl.envs import ExplorationType, set_exploration_type

    from beta_rl.checkpoint import load_checkpoint
    from beta_rl.envs import env_kwargs
    from beta_rl.envs.offroad import GYM_ID
    from beta_rl.trainers.loop import algorithm_class

    fig = Figure(figsize=(2.6 * episodes, 2.9 * len(run_dirs)), dpi=100)
    axes = fig.subplots(len(run_dirs), episodes, squeeze=False)
    for row, run in zip(axes, run_dirs, strict=True):
        state = load_checkpoint(Path(run) / "checkpoints" / "last.pt")
        cfg = OmegaConf.create(state["config"])
        if cfg.env.id != GYM_ID:
            raise KeyError(f"{run}: env.id={cfg.env.id}; --rollouts draws the off-road task only")
        algo = algorithm_class(cfg)(cfg, torch.device("cpu"))  # the run's networks
        algo.loss.load_state_dict(state["loss"])
        actor = algo.actor
        env = gym.make(GYM_ID, render_mode="rgb_array", **env_kwargs(cfg.env))
        for e, ax in enumerate(row):
            obs, _ = env.reset(seed=seed + e)
            total, done = 0.0, False
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                while not done:
                    td = TensorDict({k: torch.as_tensor(v) for k, v in obs.items()})
                    obs, reward, terminated, truncated, _ = env.step(actor(td)["action"].numpy())
                    total, done = total + reward, terminated or truncated
            ax.imshow(env.render())
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"return {total:.1f}", fontsize=8)
            if e == 0:
                ratio = f" r={cfg.replay_ratio}" if cfg.algo.name == "acer" else ""
                ax.set_ylabel(f"{cfg.algo.name} {cfg.dist.name}{ratio} s{cfg.seed}", fontsize=8)
        env.close()
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="beta-rl-report", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument(
        "sweep_dir",
        type=Path,
        nargs="+",
        help="sweeps or curves CSVs written by --curves, put together (--rollouts: run"
        " directories)",
    )
    parser.add_argument("--metric", default="eval/return")
    parser.add_argument("--panel", default="env", help="env, or an override key (replay_ratio)")
    parser.add_argument(
        "--versus",
        default="dist",
        metavar="KEY",
        help="compare groups that differ in this override: dist (Beta against Gaussian, the"
        " default), or e.g. replay_ratio (each value against the panel's lowest; with --panel"
        " dist)",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        help="the return to reach (default: the preset's experiment.thresholds.<env>)",
    )
    parser.add_argument("--budget", type=float, metavar="FRAMES", help="cut the curves here")
    parser.add_argument(
        "--reps", type=int, default=REPS, help=f"bootstrap replications (default {REPS:,})"
    )
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="write report.md/.png here (default: the sweep)"
    )
    parser.add_argument("--rollouts", type=Path, metavar="OUT.png", help="draw ATV rollouts")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument(
        "--tuning", action="store_true", help="the table and winners of a tuning sweep"
    )
    parser.add_argument(
        "--write-tuned", type=Path, metavar="DIR", help="with --tuning: write the winners' YAMLs"
    )
    parser.add_argument(
        "--curves", type=Path, metavar="OUT.csv", help="also write every run's curve to one CSV"
    )
    args = parser.parse_args(argv)
    if args.reps < 1:
        parser.error(f"--reps {args.reps}: allowed: a positive number of replications")

    def run(action):
        """The action's result, or its one-line error and exit code 2."""
        try:
            return action()
        except (FileNotFoundError, KeyError) as err:
            print(f"beta-rl-report: error: {err.args[0] if err.args else err}", file=sys.stderr)
            sys.exit(2)

    def curves() -> None:
        """``--curves``, after the table has read the sources: OUT may be one of them."""
        if args.curves:
            print(f"wrote {run(lambda: export_curves(args.sweep_dir, args.curves, args.metric))}")

    if args.tuning:
        print(run(lambda: tuning(args.sweep_dir, args.write_tuned)), end="")
        return curves()
    if args.rollouts:
        print(f"wrote {run(lambda: atv_rollouts(args.sweep_dir, args.rollouts, args.episodes))}")
        return curves()
    png, md = run(
        lambda: report(
            args.sweep_dir,
            args.metric,
            args.panel,
            args.threshold,
            args.budget,
            args.reps,
            args.out,
            args.versus,
        )
    )
    print(md.read_text(), end="")
    print(f"wrote {png} and {md}")
    curves()


if __name__ == "__main__":
    main()
