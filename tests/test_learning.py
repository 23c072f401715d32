"""Slow learning tests: the §4.1 actor-critic must improve on its untrained policy; TRPO must
solve InvertedPendulum."""

from __future__ import annotations

import numpy as np
import pytest

from beta_rl.loggers import read_metrics
from beta_rl.train import train
from tests.conftest import compose_config

SEEDS = (0, 1, 2)
BUDGET = 300_000  # frames per seed (about 2 minutes each on 2 CPU cores)
MARGIN = 300.0  # required gain of the mean deterministic return over the untrained policy


@pytest.mark.slow
def test_beta_actor_critic_improves_pendulum(tmp_path):
    start, final = [], []
    for seed in SEEDS:
        cfg = compose_config(
            f"seed={seed}", f"total_frames={BUDGET}", "logger=none", "eval.interval_frames=50000"
        )
        train(cfg, tmp_path / f"s{seed}")
        evals = read_metrics(tmp_path / f"s{seed}")["eval/return"]
        assert evals[0][0] == 0
        start.append(evals[0][1])
        final.append(np.mean([v for _, v in evals[-2:]]))  # the last two evaluations
    gain = np.mean(final) - np.mean(start)
    assert gain > MARGIN, f"untrained {np.mean(start):.0f}, trained {np.mean(final):.0f}"


@pytest.mark.slow
@pytest.mark.parametrize("dist", ["beta", "gaussian"])
def test_trpo_solves_inverted_pendulum(tmp_path, dist):
    """Issue 3's check: TRPO with either policy balances the pole for the whole 1000-step
    episode within 250,000 frames (both got there by 60,000–80,000 frames on 3 seeds)."""
    cfg = compose_config(
        "algo=trpo",
        "env=inverted_pendulum",
        f"dist={dist}",
        "total_frames=250000",
        "logger=none",
        "eval.interval_frames=25000",
    )
    train(cfg, tmp_path)
    evals = read_metrics(tmp_path)["eval/return"]
    assert evals[-1][1] == pytest.approx(1000.0), evals
