"""Figures from runs' ``metrics.csv`` files."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from beta_rl.loggers import read_metrics  # noqa: E402

__all__ = ["aggregate", "plot_learning_curve"]


def plot_learning_curve(run_dir: str | Path, title: str = "") -> Path:
    """Write ``learning_curve.png``: training episode returns and deterministic evaluation
    returns against environment frames."""
    run_dir = Path(run_dir)
    series = read_metrics(run_dir)
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100)
    for key, label, style in (
        ("train/episode_return", "train (stochastic)", dict(alpha=0.5, lw=1)),
        ("eval/return", "eval (mean action)", dict(lw=2, marker="o", ms=3)),
    ):
        if key in series:
            x, y = zip(*series[key], strict=True)
            ax.plot(x, y, label=label, **style)
    ax.set_xlabel("environment frames")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = run_dir / "learning_curve.png"
    fig.savefig(out)
    plt.close(fig)
    return out


def aggregate(
    run_dirs: Sequence[str | Path], metric: str = "eval/return", grid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard deviation over runs of one metric, interpolated on a common frame grid.

    Returns:
        ``(frames, mean, std)``; the grid defaults to the first run's logged frames, cut to the
        shortest run.
    """
    curves = []
    for d in run_dirs:
        x, y = zip(*read_metrics(d)[metric], strict=True)
        curves.append((np.asarray(x, float), np.asarray(y, float)))
    if grid is None:
        end = min(c[0][-1] for c in curves)
        grid = curves[0][0][curves[0][0] <= end]
    values = np.stack([np.interp(grid, x, y) for x, y in curves])
    return grid, values.mean(0), values.std(0)
