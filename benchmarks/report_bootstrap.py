"""Time of the statistics inside a report's bootstrap: rliable's IQM and probability of
improvement (through scipy) against beta_rl.report.stats' equal-bit-for-bit versions, and the
whole claims table, in one run (``python benchmarks/report_bootstrap.py``)."""

from __future__ import annotations

import time

import numpy as np
from rliable import metrics

from beta_rl.report import claims
from beta_rl.report.stats import REPS, bootstrap, iqm, probability_of_improvement


def _timed(func, *args) -> float:
    start = time.perf_counter()
    func(*args)
    return time.perf_counter() - start


def main() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(10, 1)), rng.normal(size=(10, 1))
    cases = {
        "P(X > Y)": (
            lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
            lambda a, b: np.array([probability_of_improvement(a, b)]),
        ),
        "IQM(X) / IQM(Y)": (
            lambda a, b: np.array([metrics.aggregate_iqm(a) / metrics.aggregate_iqm(b)]),
            lambda a, b: np.array([iqm(a) / iqm(b)]),
        ),
    }
    print(f"one stratified bootstrap of 10 against 10 runs, {REPS:,} replications (s):")
    for name, (theirs, ours) in cases.items():
        assert (bootstrap([x, y], theirs, REPS)[1] == bootstrap([x, y], ours, REPS)[1]).all()
        t_theirs, t_ours = (
            _timed(bootstrap, [x, y], theirs, REPS),
            _timed(bootstrap, [x, y], ours, REPS),
        )
        print(f"  {name}: rliable {t_theirs:.2f}, beta_rl {t_ours:.2f}: {t_theirs / t_ours:.1f}x")
    start = time.perf_counter()
    judged = claims.claims()
    print(f"the claims table ({sum(len(c['comparisons']) for c in judged)} comparisons): "
          f"{time.perf_counter() - start:.1f} s")  # fmt: skip


if __name__ == "__main__":
    main()
