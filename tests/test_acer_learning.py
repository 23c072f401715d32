"""ACER learns: the Beta policy at replay ratio 4 solves InvertedPendulum within a budget of the
fast suite (`make test`), and InvertedDoublePendulum within 200,000 frames, compiled and with two
Hogwild learners (`make test-all`)."""

from __future__ import annotations

import pytest

from beta_rl.loggers import read_metrics
from beta_rl.train import train
from tests.conftest import compose_config

#: Seed 0 evaluates at 605 at 16,000 frames and 1,000 at 24,000 (replay from 1,000 frames on).
IP_FRAMES = 28_000


def test_acer_beta_at_replay_ratio_4_solves_inverted_pendulum(tmp_path):
    """From under 100 (untrained) to an evaluation of at least 950 of the 1,000 steps."""
    cfg = compose_config(
        "algo=acer",
        "dist=beta",
        "env=inverted_pendulum",
        "replay_ratio=4",
        f"total_frames={IP_FRAMES}",
        "algo.num_workers=1",
        "algo.replay_start_frames=1000",
        "eval.interval_frames=4000",
        "eval.episodes=2",
        "logger=csv",
    )
    train(cfg, tmp_path)
    evals = read_metrics(tmp_path)["eval/return"]
    assert evals[0][0] == 0 and evals[0][1] < 100, evals
    assert max(v for _, v in evals) >= 950, evals


@pytest.mark.slow  # 2-4 min on 2 cores
def test_acer_beta_solves_inverted_double_pendulum_compiled_with_two_learners(tmp_path):
    """At least 9,000 within 200,000 frames, with algo.compile=true and algo.learners=2."""
    cfg = compose_config(
        "algo=acer",
        "dist=beta",
        "env=inverted_double_pendulum",
        "replay_ratio=4",
        "total_frames=200000",
        "algo.compile=true",
        "algo.learners=2",
        "eval.interval_frames=10000",
        "eval.episodes=5",
        "logger=csv",
    )
    train(cfg, tmp_path)
    evals = read_metrics(tmp_path)["eval/return"]
    assert max(v for _, v in evals) >= 9000, evals
