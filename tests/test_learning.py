"""Learning tests. The gate (fast suite, `make test`): the default job must still learn, on two
seeds. The `slow` ones (`make test-all`) run TRPO and longer budgets."""

from __future__ import annotations

import numpy as np
import pytest

from beta_rl.loggers import read_metrics
from beta_rl.train import train
from tests.conftest import compose_config

GATE_FRAMES = 120_000  # Beta passes about -400 by 60,000-80,000 frames (README, Figure 4.1)


@pytest.mark.parametrize("seed", [0, 1])
def test_gate_default_actor_critic_learns_pendulum(tmp_path, seed):
    """The default job (Beta actor-critic on Pendulum, the tuned defaults) on two seeds: the
    mean of its last two evaluations gains at least 400 on the untrained policy (about -1,100)
    and beats -700. A policy that does not learn stays at -1,100 to -1,500."""
    cfg = compose_config(
        f"seed={seed}", f"total_frames={GATE_FRAMES}", "logger=none", "eval.interval_frames=20000"
    )
    train(cfg, tmp_path)
    evals = read_metrics(tmp_path)["eval/return"]
    assert evals[0][0] == 0
    untrained, final = evals[0][1], float(np.mean([v for _, v in evals[-2:]]))
    assert final - untrained > 400 and final > -700, f"untrained {untrained:.0f}, final {evals}"


@pytest.mark.slow  # 44 s: over the fast suite's 4 minutes on 2 cores
def test_trpo_learns_inverted_pendulum_within_100k_frames(tmp_path):
    """TRPO with the Beta policy: from about 5-10 (untrained) to at least 500 of the 1,000
    steps within 100,000 frames (it balances the whole episode by 60,000-80,000)."""
    cfg = compose_config(
        "algo=trpo",
        "env=inverted_pendulum",
        "total_frames=100000",
        "logger=none",
        "eval.interval_frames=50000",
        "algo.num_workers=1",
    )
    train(cfg, tmp_path)
    evals = read_metrics(tmp_path)["eval/return"]
    assert evals[0][1] < 100 and evals[-1][1] >= 500, evals


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 5])
def test_actor_critic_reaches_the_mountaincar_goal(tmp_path, seed):
    """The Beta actor-critic with its tuned defaults drives up the hill: a deterministic return
    of at least 80 (the goal's +100 less the action cost) at the default budget. Seeds 0 and 5
    never reached the goal with the plain TD error (lr_actor 0.03); the protocol's setting with
    the normalized TD error reaches it on all ten (README, Figure 4.1)."""
    cfg = compose_config("env=mountaincar", f"seed={seed}", "logger=none")
    train(cfg, tmp_path)
    evals = read_metrics(tmp_path)["eval/return"]
    assert np.mean([v for _, v in evals[-3:]]) >= 80, evals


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
