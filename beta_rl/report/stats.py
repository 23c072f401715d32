"""The statistics of a group of runs and of two groups against each other, all rliable's
(Agarwal et al., NeurIPS 2021): IQM, the stratified bootstrap over runs (percentile, 95%), the
probability of improvement; and the two metrics a claim is judged by: the final return and the
frames to a threshold."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from beta_rl.report.runs import LAST, preset_thresholds

#: IQM only from this many runs on: with 3 the 25% trimmed mean trims nothing (it is the mean).
MIN_RUNS_IQM = 4
#: Bootstrap replications of every interval (rliable's stratified bootstrap, percentile, 95%);
#: ``--reps``. 2,000 keeps a 10-seed report to seconds; rliable's default is 50,000.
REPS = 2000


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


def bootstrap(scores, func, reps: int) -> tuple[np.ndarray, np.ndarray]:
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
    """The interquartile mean of all values: rliable's ``aggregate_iqm`` (scipy's 25%
    ``trim_mean`` over the flattened scores), computed as scipy does (the same partition), without
    scipy's per-call dispatch, which dominates a bootstrap's time; equal bit for bit
    (``tests/test_report.py``)."""
    a = np.asarray(values, float).ravel()
    low = int(0.25 * a.size)
    high = a.size - low
    return float(np.mean(np.partition(a, (low, high - 1))[low:high]))


def bootstrap_ci(values: np.ndarray, stat=iqm, reps: int = REPS) -> tuple[float, float]:
    """A 95% interval of ``stat`` over runs: rliable's stratified bootstrap (one task), seeded."""
    x = np.asarray(values, float).reshape(-1, 1)
    _, ci = bootstrap(x, lambda s: np.array([stat(s.ravel())]), reps)
    return float(ci[0, 0]), float(ci[1, 0])


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's ``metrics.probability_of_improvement`` of two ``runs × tasks`` matrices: per task
    the Mann–Whitney U statistic over all run pairs, U / (n·m) (ties count half; 0.5 where the
    two columns are equal), averaged over tasks.

    U is counted here over the pairs (wins + ties / 2, integers and halves, so exact) instead of
    through scipy's ``mannwhitneyu``, whose per-call overhead dominates a bootstrap
    (``benchmarks/report_bootstrap.py``): the value is the same bit for bit
    (``tests/test_report.py`` checks it against rliable's).
    """
    probs = []
    for task in range(x.shape[1]):
        a, b = x[:, task], y[:, task]
        if np.array_equal(a, b):
            probs.append(0.5)
            continue
        wins = np.sum(a[:, None] > b[None, :]) + 0.5 * np.sum(a[:, None] == b[None, :])
        probs.append(wins / (a.size * b.size))
    return float(np.mean(probs))


def _poi(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.array([probability_of_improvement(x, y)])


def _iqm_and_mean(s: np.ndarray) -> np.ndarray:
    """IQM and rliable's ``aggregate_mean`` (the mean over tasks of the mean over runs)."""
    return np.array([iqm(s), np.mean(np.mean(s, axis=0))])


def fallback_share(values: np.ndarray, threshold: float) -> float:
    """The fraction of a run's evaluations after its first one at or above ``threshold`` that
    lie below it (0: it never falls back; NaN: it never reaches the threshold). The measure of
    the thesis' "plummets ..., then repeats" (§4.2, ACER), C6's stability."""
    hit = np.nonzero(values >= threshold)[0]
    if not hit.size:
        return float("nan")
    later = values[hit[0] + 1 :]
    return float(np.mean(later < threshold)) if later.size else 0.0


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
    threshold: float | None
    reach: np.ndarray | None  # per run: frames of its first evaluation >= threshold (or budget)
    reached: np.ndarray | None  # per run: did it reach the threshold within the budget
    fallback: np.ndarray | None  # per run: its fall-back share, NaN if it never reaches it
    stats: dict | None = None  # {"iqm": (point, lo, hi), "mean": (...)} from MIN_RUNS_IQM runs on
    reach_stats: tuple | None = None  # IQM of reach with its interval, from MIN_RUNS_IQM runs on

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


def _curves(table: pd.DataFrame) -> list[tuple]:
    """Each run's ``(first row, frames, values)`` from its rows, in order of seed (runs of one
    seed in the table's order)."""
    curves = [
        (
            next(rows.itertuples(index=False)),
            rows.frames.to_numpy(float),
            rows.value.to_numpy(float),
        )
        for _, rows in table.groupby("run", sort=False)
    ]
    return sorted(curves, key=lambda c: c[0].seed)


def _cut(frames: np.ndarray, values: np.ndarray, budget: float) -> tuple[np.ndarray, np.ndarray]:
    keep = frames <= budget
    return frames[keep], values[keep]


def per_run(
    table: pd.DataFrame, threshold: float | None = None, budget: float | None = None
) -> Group:
    """The per-run numbers of one group of runs (seeds apart), without intervals.

    Args:
        table: the group's rows, of one metric, with their ``panel`` and ``label``
            (:func:`~beta_rl.report.runs.labelled`).
        threshold: the return to reach; None: the runs' ``experiment.thresholds.<env>``, else the
            preset's (:func:`~beta_rl.report.runs.preset_thresholds`), else none.
        budget: cut the curves at these frames (default: the shortest run's last evaluation).
    """
    curves = _curves(table)
    first = curves[0][0]
    end = min(float(x[-1]) for _, x, _ in curves)
    budget = end if budget is None else min(budget, end)
    cut = [_cut(x, y, budget) for _, x, y in curves]
    finals = np.array([np.mean(y[-LAST:]) for _, y in cut])
    grid = cut[0][0]
    matrix = np.stack([np.interp(grid, x, y) for x, y in cut])
    if threshold is None and not np.isnan(first.threshold):
        threshold = first.threshold
    if threshold is None:
        threshold = preset_thresholds().get((first.algo, first.env))
    reach = reached = fallback = None
    if threshold is not None:
        reach, reached = np.empty(len(curves)), np.zeros(len(curves), bool)
        fallback = np.empty(len(curves))
        for i, (x, y) in enumerate(cut):
            hit = np.nonzero(y >= threshold)[0]
            reached[i] = hit.size > 0
            reach[i] = x[hit[0]] if hit.size else budget  # never: counted at the budget
            fallback[i] = fallback_share(y, threshold)
    return Group(
        first.panel, first.label, first.algo, first.env, first.dist, [c[0].seed for c in curves],
        budget, finals, grid, matrix, threshold, reach, reached, fallback,
    )  # fmt: skip


def summarize(
    table: pd.DataFrame,
    threshold: float | None = None,
    budget: float | None = None,
    reps: int = REPS,
) -> Group:
    """:func:`per_run`, with the IQM and mean of the final returns and the IQM of the frames to
    the threshold, each with its interval, from :data:`MIN_RUNS_IQM` runs on."""
    g = per_run(table, threshold, budget)
    if g.n >= MIN_RUNS_IQM:
        point, ci = bootstrap(g.finals.reshape(-1, 1), _iqm_and_mean, reps)
        g.stats = {k: (point[i], ci[0, i], ci[1, i]) for i, k in enumerate(("iqm", "mean"))}
        if g.reach is not None:
            point, ci = bootstrap(g.reach.reshape(-1, 1), _iqm_and_mean, reps)
            g.reach_stats = (point[0], ci[0, 0], ci[1, 0])
    return g


def point(x: np.ndarray) -> float:
    """IQM from MIN_RUNS_IQM runs on, else the mean: the number a group is summed up by."""
    return iqm(x) if len(x) >= MIN_RUNS_IQM else float(np.mean(x))


def final_poi(a: Group, b: Group, reps: int = REPS) -> tuple:
    """P(A > B) of the final returns (rliable's probability of improvement, the Mann–Whitney U
    statistic over all run pairs), ``(point, lo, hi)`` with its interval when both groups have
    MIN_RUNS_IQM runs, else ``(point, None, None)``."""
    enough = min(a.n, b.n) >= MIN_RUNS_IQM
    return _two_groups(a.finals.reshape(-1, 1), b.finals.reshape(-1, 1), _poi, reps, enough)


def frames_ratio(a: Group, b: Group, reps: int = REPS) -> tuple | None:
    """Frames to the threshold, A / B, of the groups' IQM (or, below MIN_RUNS_IQM runs, mean)
    of per-run frames (a run that never reaches it counted at the budget): ``(point, lo, hi)``,
    ``(point, None, None)`` below MIN_RUNS_IQM runs, or None without a threshold."""
    if a.reach is None or b.reach is None:
        return None
    enough = min(a.n, b.n) >= MIN_RUNS_IQM
    stat = iqm if enough else np.mean

    def ratio(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.array([stat(x) / stat(y)])

    return _two_groups(a.reach.reshape(-1, 1), b.reach.reshape(-1, 1), ratio, reps, enough)


def steadier(a: Group, b: Group, reps: int = REPS) -> tuple | None:
    """P(A's fall-back share < B's) over the runs that reach the threshold (ties count half):
    ``(point, lo, hi)`` with its interval when both groups have MIN_RUNS_IQM such runs,
    ``(point, None, None)`` with fewer, None without a threshold or such runs."""
    if a.fallback is None or b.fallback is None:
        return None
    # Lower shares are better: P(-share_A > -share_B) is P(share_A < share_B).
    fa, fb = (-f[~np.isnan(f)].reshape(-1, 1) for f in (a.fallback, b.fallback))
    if min(len(fa), len(fb)) == 0:
        return None
    return _two_groups(fa, fb, _poi, reps, min(len(fa), len(fb)) >= MIN_RUNS_IQM)


#: The verdicts of the one rule (:func:`verdict`; the claims, `beta-rl-report claims`, and
#: each Beta-against-Gaussian pair of the report).
SUPPORTED, REVERSED, NOT_SUPPORTED, MIXED = "supported", "reversed", "not supported", "mixed"


def side(low: float, high: float, none: float) -> int:
    """+1 when the interval ``[low, high]`` lies below ``none``, -1 when above, 0 when it holds
    ``none`` (no difference shown)."""
    return 1 if high < none else -1 if low > none else 0


def verdict(poi: tuple[float, float], ratio: tuple[float, float] | None) -> str:
    """The rule: A against B from the 95% intervals of P(A > B) of the final return and of the
    frames to the threshold A / B (None: no threshold, the final return alone).

    Returns:
        ``supported`` (better on one metric, worse on neither), ``reversed`` (worse on one,
        better on neither), ``mixed`` (better on one, worse on the other) or ``not supported``
        (no difference on either).
    """
    # A better: P's interval above 0.5, the frames ratio's below 1.
    sides = {-side(*poi, 0.5), side(*ratio, 1.0) if ratio is not None else 0}
    if 1 in sides:
        return MIXED if -1 in sides else SUPPORTED
    return REVERSED if -1 in sides else NOT_SUPPORTED


def compare(a: Group, b: Group, reps: int = REPS) -> dict:
    """Group ``a`` against group ``b`` (Beta against a Gaussian, or one replay ratio against
    another): ``poi`` (:func:`final_poi`), ``diff`` (A − B of the groups' IQM, or mean),
    ``ratio`` (:func:`frames_ratio`) and ``steady`` (:func:`steadier`)."""
    return {
        "poi": final_poi(a, b, reps),
        "diff": point(a.finals) - point(b.finals),
        "ratio": frames_ratio(a, b, reps),
        "steady": steadier(a, b, reps),
    }


def _two_groups(x: np.ndarray, y: np.ndarray, func, reps: int, interval: bool) -> tuple:
    """``func(x, y)`` as ``(point, lo, hi)`` with its interval, or ``(point, None, None)``."""
    if not interval:
        return (float(func(x, y)[0]), None, None)
    p, ci = bootstrap([x, y], func, reps)
    return (p[0], ci[0, 0], ci[1, 0])


def aggregate_over_tasks(pairs: Sequence[tuple[Group, Group]], reps: int = REPS) -> dict | None:
    """P(A > B) over several tasks (rliable: the average over tasks of the per-task
    probability, runs resampled within each task), and the IQM of each group's final
    returns min–max normalized per task (by the lowest and highest final return of either
    group's runs on that task), with intervals. None unless every task has the same number
    of runs (at least MIN_RUNS_IQM) per group: rliable's score matrices are runs × tasks.
    """
    na, nb = {p[0].n for p in pairs}, {p[1].n for p in pairs}
    if len(pairs) < 2 or len(na) > 1 or len(nb) > 1 or min(*na, *nb) < MIN_RUNS_IQM:
        return None
    a = np.stack([p[0].finals for p in pairs], axis=1)  # runs × tasks
    b = np.stack([p[1].finals for p in pairs], axis=1)
    p, ci = bootstrap([a, b], _poi, reps)
    out = {"poi": (p[0], ci[0, 0], ci[1, 0])}
    lo, hi = np.minimum(a.min(0), b.min(0)), np.maximum(a.max(0), b.max(0))
    span = np.where(hi > lo, hi - lo, 1.0)
    for name, s in (("a", a), ("b", b)):
        p, ci = bootstrap((s - lo) / span, lambda x: _iqm_and_mean(x)[:1], reps)
        out[name] = (p[0], ci[0, 0], ci[1, 0])
    return out
