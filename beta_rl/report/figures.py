"""Figures: one run's learning curve, and a report's curves and performance profiles."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend
from matplotlib.ticker import EngFormatter

from beta_rl.loggers import read_metrics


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


def _profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The score distribution: the fraction of runs above each τ (rliable's
    ``run_score_deviation``, vectorized over τ)."""
    return (np.asarray(scores).reshape(-1, 1) > np.asarray(taus)[None]).mean(0)


def report_figure(groups: Sequence, metric: str, reps: int) -> Figure:
    """Per panel the learning curves (IQM with its 95% pointwise stratified-bootstrap band from
    4 runs on; below, the mean with the runs' min–max) above the performance profiles of the
    final returns (the fraction of runs ending above τ, with its 95% band)."""
    # Here: a training run's end-of-run plot (above) needs neither scipy nor pandas (runs).
    from rliable import library as rly
    from scipy.stats import trim_mean

    from beta_rl.report.runs import LAST
    from beta_rl.report.stats import MIN_RUNS_IQM, _root_logging_kept, bootstrap

    panels = sorted({g.panel for g in groups})
    fig = Figure(figsize=(5.5 * len(panels), 7.4), dpi=100)
    axes = fig.subplots(2, len(panels), squeeze=False)
    for col, name in enumerate(panels):
        ax, prof = axes[0, col], axes[1, col]
        mine = [g for g in groups if g.panel == name]
        finals = np.concatenate([g.finals for g in mine])
        pad = 0.05 * (finals.max() - finals.min()) or 1.0  # the profile's both ends in view
        taus = np.linspace(finals.min() - pad, finals.max() + pad, 101)
        for g in mine:
            if g.n >= MIN_RUNS_IQM:
                # Pointwise, as rliable's sample-efficiency curves: the runs are resampled
                # at each evaluation (the evaluations are the "tasks" of the score matrix).
                point, ci = bootstrap(g.curves, lambda s: trim_mean(s, 0.25, axis=0), reps)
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
        for t in {g.threshold for g in mine if g.threshold is not None}:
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
    return fig
