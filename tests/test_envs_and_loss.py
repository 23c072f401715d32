"""The env factory (real gymnasium tasks through TorchRL) and the §4.1 actor-critic loss."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from beta_rl.envs import make_env, observation_samples
from beta_rl.errors import ConfigError
from beta_rl.objectives import ActorCriticLoss
from beta_rl.trainers.actor_critic import build

MOUNTAINCAR = "MountainCarContinuous-v0"
PENDULUM = "Pendulum-v1"


@pytest.mark.parametrize("env_id", [MOUNTAINCAR, PENDULUM], ids=["mountaincar", "pendulum"])
def test_make_env_passes_torchrl_checks(env_id):
    env = make_env(env_id, envs=3, seed=0)
    assert env.batch_size == (3,)
    check_env_specs(env)
    assert env.factory.max_episode_steps in (200, 999)
    assert env.factory(2).batch_size == (2,)  # more copies of the same task


def test_env_receives_the_clipped_action_and_the_data_keeps_the_policy_action():
    outs = []
    for value in (5.0, 1.0):
        env = make_env(MOUNTAINCAR, envs=2, seed=7)
        td = env.reset()
        td["action"] = torch.full((2, 1), value)
        outs.append(env.step(td))
    torch.testing.assert_close(outs[0]["next", "observation"], outs[1]["next", "observation"])
    assert (outs[0]["action"] == 5.0).all(), (
        "the stored action is the unclipped one (§3.2, approach 1)"
    )


def test_nan_action_is_rejected():
    env = make_env(PENDULUM, envs=1, seed=0)
    td = env.reset()
    td["action"] = torch.full((1, 1), float("nan"))
    with pytest.raises(ValueError, match="NaN action"):
        env.step(td)


def test_unknown_env_id_is_a_config_error():
    with pytest.raises(ConfigError, match="env.id=NoSuchEnv-v9"):
        make_env("NoSuchEnv-v9")


def test_observation_samples_cover_a_bounded_space():
    env = make_env(PENDULUM, envs=2, seed=0)
    x = observation_samples(env, 1000, seed=0)
    assert x.shape == (1000, 3)
    assert x[:, 2].min() < -6 and x[:, 2].max() > 6  # θ̇ spans [-8, 8]


def _setup(dist="beta"):
    env = make_env(PENDULUM, envs=8, seed=0)
    actor, critic = build(env.action_spec_unbatched, observation_samples(env, 1000, 0), dist=dist)
    # Non-zero critic weights, so V(s') matters.
    torch.nn.init.normal_(critic.module[1].weight, std=1.0)
    with torch.no_grad():
        batch = env.rollout(3, actor, break_when_any_done=False)
    return actor, critic, batch


@pytest.mark.parametrize("terminated", [False, True])
def test_advantage_is_the_one_step_td_error(terminated):
    actor, critic, batch = _setup()
    batch["next", "terminated"][:] = terminated
    batch["next", "done"][:] = terminated
    gamma = 0.9
    loss = ActorCriticLoss(actor, critic, gamma=gamma)
    out = loss(batch)
    with torch.no_grad():
        v = critic(batch.clone())["state_value"]
        v_next = critic(batch["next"].clone())["state_value"]
    delta = batch["next", "reward"] + gamma * v_next * (0.0 if terminated else 1.0) - v
    assert out["advantage_mean"].item() == pytest.approx(delta.mean().item(), rel=1e-4, abs=1e-4)
    expected_critic = ((v - (delta + v)) ** 2).mean()  # (V(s) − target)², target = δ + V(s)
    assert out["loss_critic"].item() == pytest.approx(expected_critic.item(), rel=1e-4)


def test_normalized_advantage_divides_by_the_running_rms_and_leaves_the_critic():
    actor, critic, batch = _setup()
    plain = ActorCriticLoss(actor, critic)
    norm = ActorCriticLoss(actor, critic, normalize_advantage=True)
    ms = None  # float64 reference of the running mean of δ²
    for scale in (1.0, 30.0, 0.01):  # rewards of very different scales, one update each
        b = batch.clone()
        b["next", "reward"] = b["next", "reward"] * scale
        ref, out = plain(b.clone()), norm(b.clone())
        with torch.no_grad():
            delta = b["next", "reward"] + 0.995 * critic(b["next"].clone())["state_value"]
            delta = (delta - critic(b.clone())["state_value"]).double()
        m = delta.pow(2).mean()
        ms = m if ms is None else 0.99 * ms + 0.01 * m
        assert norm.advantage_ms.item() == pytest.approx(ms.item(), rel=1e-5)
        # log π·δ is linear in δ, the entropy term does not read it, the critic loss neither.
        expected = ref["loss_objective"].double() / (ms.sqrt() + 1e-8)
        assert out["loss_objective"].item() == pytest.approx(expected.item(), rel=1e-4)
        assert out["loss_critic"].item() == pytest.approx(ref["loss_critic"].item(), rel=1e-6)
        assert out["advantage_abs"].item() == pytest.approx(ref["advantage_abs"].item())
    # The running scale is state: it goes into the checkpointed state_dict and comes back.
    again = ActorCriticLoss(actor, critic, normalize_advantage=True)
    again.load_state_dict(norm.state_dict())
    assert again.advantage_ms.item() == norm.advantage_ms.item()
    assert "advantage_ms" not in plain.state_dict()  # checkpoints of plain runs as before


def test_gradients_reach_only_their_own_networks():
    actor, critic, batch = _setup("gaussian")
    loss = ActorCriticLoss(actor, critic)
    out = loss(batch)
    out["loss_critic"].backward(retain_graph=True)
    assert all(p.grad is None or (p.grad == 0).all() for p in actor.parameters())
    assert any(p.grad is not None and (p.grad != 0).any() for p in critic.parameters())
    for p in critic.parameters():
        p.grad = None
    (out["loss_objective"] + out["loss_entropy"]).backward()
    assert all(p.grad is None or (p.grad == 0).all() for p in critic.parameters())
    assert any(p.grad is not None and (p.grad != 0).any() for p in actor.parameters())


def test_observation_samples_of_an_unbounded_space_come_from_a_rollout():
    env = make_env("InvertedPendulum-v5", envs=4, seed=0)
    x = observation_samples(env, 400, seed=0)
    assert x.shape == (400, 4) and x.dtype == torch.float32
    assert x.std(0).min() > 0  # real, varied states, not samples of an infinite box


@pytest.mark.parametrize("env_id, horizon", [("Pendulum-v1", 200), ("InvertedPendulum-v5", 1000)])
def test_evaluate_returns_the_mean_first_episode_return(env_id, horizon):
    from torch import nn
    from torchrl.envs import ExplorationType, set_exploration_type

    from beta_rl.policies import make_actor
    from beta_rl.trainers.common import evaluate

    env_a, env_b = make_env(env_id, envs=3, seed=5), make_env(env_id, envs=3, seed=5)
    torch.manual_seed(0)
    obs_dim = env_a.observation_spec["observation"].shape[-1]
    actor = make_actor(nn.Linear(obs_dim, 2), env_a.action_spec_unbatched, "beta")
    got = evaluate(env_a, actor, horizon)["eval/return"]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env_b.rollout(horizon, actor, break_when_any_done=False)
    reward, done = td["next", "reward"].squeeze(-1), td["next", "done"].squeeze(-1).int()
    first = (done.cumsum(-1) - done) == 0  # steps up to and including the first done
    assert got == pytest.approx((reward * first).sum(-1).mean().item(), rel=1e-5)
