"""ACER's average policy network and its observation statistics, and the Retrace targets where
values they must not read are non-finite (Wang et al. 2016, Algorithm 3)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from beta_rl.models import RunningNorm
from beta_rl.objectives.acer import retrace_targets
from tests.test_acer import segments, tiny_loss

# -- ACER's average policy and the observation statistics ------------------------------------------


def acer_loss(dist: str = "beta", seed: int = 0):
    """tests/test_acer.py's small ACER loss (σ by softplus), with its shared RunningNorm."""
    norm = RunningNorm(3)
    loss, actor = tiny_loss(dist, seed=seed, sigma="softplus", norm=norm)
    return loss, actor, norm


def acer_segments(actor, batch: int = 4, steps: int = 6, seed: int = 0) -> TensorDict:
    """tests/test_acer.py's segments, with observations away from 0 (so statistics move)."""
    return segments(actor, batch, steps, seed, obs_loc=1.0, obs_scale=3.0)


def test_acer_average_policy_reads_new_observation_statistics_at_once():
    from beta_rl.trainers.acer import update_observation_statistics

    loss, actor, norm = acer_loss()
    td = acer_segments(actor)
    assert loss(td)["kl_average"].item() == 0.0  # the average network starts as a copy
    # The trainer's update of the statistics after a batch: the average policy sees them too.
    update_observation_statistics(norm, loss, 4 * torch.randn(100, 3) + 2)
    assert norm.count.item() == 100
    assert loss(td)["kl_average"].item() == pytest.approx(0.0, abs=1e-12)
    # What the trainer did before: the statistics change, the average network's copy does not,
    # and the next update's k is computed against a different policy.
    norm.update(4 * torch.randn(100, 3) - 2)
    assert loss(td)["kl_average"].item() > 1e-5


# -- Retrace targets with non-finite values where they must not matter -----------------------------


def test_retrace_ignores_the_bootstrap_of_a_terminated_step():
    """V(final observation) = ∞ after a termination: the recursion never reads it."""
    zeros = torch.zeros(1, 2, dtype=torch.float64)
    rewards = torch.ones(1, 2, dtype=torch.float64)
    next_values = torch.tensor([[0.0, math.inf]], dtype=torch.float64)
    ended = torch.tensor([[True, True]])
    q_ret = retrace_targets(
        rewards, zeros, zeros, next_values, torch.ones_like(zeros), ended, ended, gamma=0.99
    )
    assert q_ret.tolist() == [[1.0, 1.0]]


def test_retrace_non_finite_values_in_a_later_episode_do_not_reach_an_earlier_one():
    gamma = 0.9
    rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)
    values = torch.tensor([[0.5, 0.25, 0.0, math.inf]], dtype=torch.float64)  # V(s_3) = ∞
    q_values = torch.tensor([[0.1, 0.2, 0.0, 0.0]], dtype=torch.float64)
    next_values = torch.tensor([[0.25, 0.75, 0.0, 0.0]], dtype=torch.float64)
    traces = torch.tensor([[1.0, 0.5, 1.0, 1.0]], dtype=torch.float64)
    truncated = torch.tensor([[False, True, False, False]])  # the first episode ends at step 1
    terminated = torch.zeros_like(truncated)
    q_ret = retrace_targets(
        rewards, q_values, values, next_values, traces, terminated, truncated, gamma=gamma
    )[0]
    q1 = 2.0 + gamma * 0.75  # a truncation bootstraps from V(final observation)
    q0 = 1.0 + gamma * (0.5 * (q1 - 0.2) + 0.25)
    torch.testing.assert_close(q_ret[:2], torch.tensor([q0, q1], dtype=torch.float64))
    assert q_ret[2].item() == math.inf  # step 2 reads V(s_3): there the ∞ shows, as it should
    assert q_ret[3].item() == 4.0


def test_retrace_a_zero_trace_cuts_what_follows():
    """c_{t+1} = 0 (a vanishing importance ratio): Q^ret_t = r_t + γ·V(s_{t+1}), whatever follows."""
    gamma = 0.9
    rewards = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    values = torch.tensor([[0.0, 0.5, 0.0]], dtype=torch.float64)
    q_values = torch.tensor([[0.0, math.inf, -math.inf]], dtype=torch.float64)
    next_values = torch.zeros(1, 3, dtype=torch.float64)
    traces = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    never = torch.zeros(1, 3, dtype=torch.bool)
    q_ret = retrace_targets(
        rewards, q_values, values, next_values, traces, never, never, gamma=gamma
    )[0]
    assert q_ret[0].item() == pytest.approx(1.0 + gamma * 0.5)
