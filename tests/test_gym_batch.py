"""GymBatchEnv: a batch of gymnasium tasks as one TorchRL env, checked against gymnasium itself
(the same seeds stepped one copy at a time), with TorchRL's own spec checker and collector."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import Bounded, Unbounded
from torchrl.envs.utils import check_env_specs

from beta_rl.envs import make_env
from beta_rl.envs.gym_batch import GymBatchEnv
from beta_rl.errors import ConfigError


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedDoublePendulum-v5"])
def test_passes_torchrl_checks_and_specs_follow_the_spaces(env_id):
    env = make_env(env_id, envs=3, seed=0)
    check_env_specs(env)
    spec = env.observation_spec["observation"]
    assert spec.dtype == torch.float32 and spec.shape == (
        3,
        *gym.spec(env_id).make().observation_space.shape,
    )
    # Pendulum's observation bounds are finite (the §4.1 features sample them); MuJoCo's are not.
    assert isinstance(spec, Bounded if env_id == "Pendulum-v1" else Unbounded)
    assert isinstance(env.action_spec, Bounded)


def test_steps_match_gymnasium_copy_by_copy_across_episode_ends():
    """Same seeds, same actions: every copy's observations, rewards and flags equal a standalone
    gymnasium env's. At an episode's end ``("next", "observation")`` is the final observation
    (not the next episode's first), and the reset copy continues from gymnasium's own reset."""
    n, steps, seed = 3, 40, 11
    env = make_env("InvertedDoublePendulum-v5", envs=n, seed=seed)
    refs = [gym.make("InvertedDoublePendulum-v5") for _ in range(n)]
    ref_obs = [r.reset(seed=seed + i)[0] for i, r in enumerate(refs)]
    rng = np.random.default_rng(0)
    td = env.reset()
    np.testing.assert_allclose(td["observation"].numpy(), np.stack(ref_obs), rtol=1e-6, atol=1e-6)
    ended = 0
    for _ in range(steps):
        action = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
        td["action"] = torch.from_numpy(action)
        out, td = env.step_and_maybe_reset(td)
        for i, ref in enumerate(refs):
            obs, reward, term, trunc, _ = ref.step(action[i])
            np.testing.assert_allclose(
                out["next", "observation"][i].numpy(), obs, rtol=1e-5, atol=1e-6
            )
            assert out["next", "reward"][i].item() == pytest.approx(reward, rel=1e-6)
            assert out["next", "terminated"][i].item() == term
            assert out["next", "truncated"][i].item() == trunc
            if term or trunc:
                ended += 1
                obs, _ = ref.reset()
            np.testing.assert_allclose(td["observation"][i].numpy(), obs, rtol=1e-5, atol=1e-6)
    assert ended >= n  # random actions topple the poles within a few steps: resets were checked


def test_time_limit_truncates_and_keeps_the_final_observation():
    env = make_env("Pendulum-v1", max_episode_steps=5, envs=2, seed=0)
    data = env.rollout(7, break_when_any_done=False)
    truncated = data["next", "truncated"].squeeze(-1)
    assert truncated[:, 4].all() and not truncated[:, :4].any() and not truncated[:, 5:].any()
    assert not data["next", "terminated"].any()
    # The step after the truncation starts a new episode from its reset observation.
    assert not torch.equal(data["next", "observation"][:, 4], data["observation"][:, 5])
    assert data["next", "step_count"][:, 5].eq(1).all()


def test_returned_observations_do_not_change_with_later_steps():
    env = make_env("Pendulum-v1", envs=2, seed=0)
    td = env.reset()
    first = td["observation"].clone()
    held = td["observation"]
    for _ in range(3):
        td["action"] = env.action_spec.rand()
        _, td = env.step_and_maybe_reset(td)
    assert torch.equal(held, first)


def test_collector_batches_hold_consistent_transitions():
    """Through TorchRL's collector: each step's next observation is the following step's
    observation except where the episode ended."""
    env = make_env("InvertedPendulum-v5", envs=4, seed=3)
    collector = Collector(env, None, frames_per_batch=400, total_frames=400)
    batch = next(iter(collector))
    collector.shutdown()
    done = batch["next", "done"].squeeze(-1)[:, :-1]
    same = (batch["next", "observation"][:, :-1] == batch["observation"][:, 1:]).all(-1)
    assert done.any() and (same | done).all() and not same[done].any()


def test_unsupported_spaces_get_one_line():
    with pytest.raises(
        ConfigError, match=r"env.id=FrozenLake-v1: observation space Discrete\(16\)"
    ):
        make_env("FrozenLake-v1", envs=1)
    discrete = GymBatchEnv([lambda: gym.make("CartPole-v1")], "CartPole-v1")
    assert discrete.action_spec.space.n == 2  # kept, so that the policy check names it
