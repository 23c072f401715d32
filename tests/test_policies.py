"""Heads, make_actor and RBF features with real TorchRL modules and specs."""

from __future__ import annotations

import pytest
import torch
from conftest import compose_config  # pytest puts tests/ on sys.path
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded, Unbounded
from torchrl.envs import ExplorationType, set_exploration_type

from beta_rl import policies
from beta_rl.distributions import BoundedNormal, ScaledBeta
from beta_rl.errors import ConfigError
from beta_rl.models import RBFFeatures
from beta_rl.policies import (
    ALL_DISTS,
    DISTS,
    BetaHead,
    GaussianHead,
    PolicyFamily,
    SamplingPolicy,
    head_size,
    make_actor,
    mean_of,
    param_keys,
    register_family,
)
from beta_rl.train import validate
from beta_rl.trainers.common import policy_metrics

LOW = torch.tensor([-2.0, 0.0, 10.0])
HIGH = torch.tensor([2.0, 1.0, 40.0])


def spec(dim: int = 3) -> Bounded:
    return Bounded(low=LOW[:dim], high=HIGH[:dim], shape=(dim,))


def obs(batch: int = 64, dim: int = 5) -> TensorDict:
    return TensorDict({"observation": torch.randn(batch, dim)}, batch_size=[batch])


@pytest.mark.parametrize("dist", DISTS)
@pytest.mark.parametrize("dim", [1, 3])
def test_actor_outputs_parameters_actions_and_log_prob(dist, dim):
    torch.manual_seed(0)
    actor = make_actor(nn.Linear(5, 2 * dim), spec(dim), dist)
    td = actor(obs())
    keys = ("alpha", "beta") if dist == "beta" else ("loc", "scale")
    for key in (*keys, "action", "action_log_prob"):
        assert key in td.keys()  # noqa: SIM118 (TensorDict keys)
    assert td["action"].shape == (64, dim)
    assert td["action_log_prob"].shape == (64,)
    if dist != "gaussian":  # clip=env Gaussians may exceed the bounds; the env clips them
        assert ((td["action"] >= LOW[:dim]) & (td["action"] <= HIGH[:dim])).all()
    # The behaviour distribution can be rebuilt from the stored parameters.
    rebuilt = actor.get_dist(td.select(*keys, "observation"))
    torch.testing.assert_close(rebuilt.log_prob(td["action"]), td["action_log_prob"])
    assert torch.isfinite(td["action_log_prob"]).all()


@pytest.mark.parametrize("dist", ALL_DISTS)
def test_the_collectors_sampling_policy_draws_what_the_actor_draws(dist):
    """SamplingPolicy (the collectors' policy) writes the actor's entries with the actor's
    draws for a seed, and under DETERMINISTIC is the actor (the mean)."""
    torch.manual_seed(0)
    actor = make_actor(
        nn.Linear(5, head_size(dist, 3, {"components": 2})),
        spec(3),
        dist,
        **({"components": 2} if dist == "beta_mixture" else {}),
    )
    policy = SamplingPolicy(actor)
    assert list(policy.parameters()) == list(actor.parameters())
    assert set(policy.state_dict()) == {f"actor.{k}" for k in actor.state_dict()}
    td = obs()
    for seed in (1, 2):
        torch.manual_seed(seed)
        want = actor(td.clone())
        torch.manual_seed(seed)
        got = policy(td.clone())
        assert set(got.keys()) == set(want.keys())
        for key in want.keys():  # noqa: SIM118 (a TensorDict iterates over its rows)
            assert torch.equal(got[key], want[key]), key
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(policy(td.clone())["action"], actor(td.clone())["action"])
        torch.manual_seed(3)
        a = policy(td.clone())["action"]
        torch.manual_seed(4)
        torch.testing.assert_close(policy(td.clone())["action"], a)  # no draw


def test_beta_head_is_softplus_plus_one():
    x = torch.tensor([[-50.0, 0.0, 3.0, 2.0]])
    a, b = BetaHead()(x)
    torch.testing.assert_close(a, torch.nn.functional.softplus(x[:, :2]) + 1)
    torch.testing.assert_close(b, torch.nn.functional.softplus(x[:, 2:]) + 1)
    assert (a >= 1).all() and (b >= 1).all()


def test_gaussian_head_units_and_sigma_modes():
    center, half = torch.tensor([1.0]), torch.tensor([3.0])
    loc, scale = GaussianHead(center, half, "softplus")(torch.tensor([[0.5, 0.0]]))
    assert loc.item() == pytest.approx(1.0 + 3.0 * 0.5)
    # softplus models σ²: σ = h·sqrt(softplus(0)) = 3·sqrt(log 2)
    assert scale.item() == pytest.approx(3.0 * torch.log(torch.tensor(2.0)).sqrt().item(), rel=1e-5)
    _, scale = GaussianHead(center, half, "tanh")(torch.tensor([[0.0, -100.0], [0.0, 100.0]]))
    assert scale[0].item() == pytest.approx(1e-4, rel=1e-3) and scale[1].item() == pytest.approx(
        3.0
    )


@pytest.mark.parametrize("sigma", ["softplus", "tanh"])
@pytest.mark.parametrize("ratio", [0.05, 0.5, 0.8])
def test_gaussian_head_sigma_init_sets_the_initial_sigma_and_keeps_the_gradient(sigma, ratio):
    center, half = torch.tensor([0.0, 1.0]), torch.tensor([2.0, 0.5])
    x = torch.zeros(1, 4, requires_grad=True)
    _, scale = GaussianHead(center, half, sigma, sigma_init=ratio)(x)
    torch.testing.assert_close(scale, ratio * half[None], rtol=1e-5, atol=1e-7)
    scale.sum().backward()
    assert (x.grad[:, 2:] > 0).all()  # σ still follows the network's output


def test_gaussian_head_sigma_init_out_of_reach_is_a_one_line_error():
    half = torch.tensor([1.0])
    with pytest.raises(ConfigError, match=r"dist.sigma_init=1.0: must be in \(0.0001, 1\)"):
        GaussianHead(torch.zeros(1), half, "tanh", sigma_init=1.0)
    with pytest.raises(ConfigError, match=r"dist.sigma_init=0: must be > 0"):
        GaussianHead(torch.zeros(1), half, "softplus", sigma_init=0)


def test_deterministic_mode_uses_the_mean():
    actor = make_actor(nn.Linear(5, 6), spec(3), "beta")
    td = obs()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(td.clone())
    d = ScaledBeta(out["alpha"], out["beta"], LOW, HIGH)
    torch.testing.assert_close(out["action"], d.mean)


def test_gaussian_clip_modes_reach_the_distribution():
    net = nn.Linear(5, 2)
    nn.init.constant_(net.bias, 5.0)  # μ far beyond the upper bound, large σ
    a_env = make_actor(net, spec(1), "gaussian", clip="env")(obs())
    a_act = make_actor(net, spec(1), "gaussian", clip="action")(obs())
    assert (a_env["action"] > HIGH[0]).any()
    assert (a_act["action"] <= HIGH[0]).all() and (a_act["action"] == HIGH[0]).any()
    assert isinstance(make_actor(net, spec(1), "gaussian").get_dist(a_env), BoundedNormal)


def test_unfitting_action_spaces_raise_config_errors():
    with pytest.raises(ConfigError, match="bounded continuous action space"):
        make_actor(nn.Linear(5, 2), Unbounded(shape=(1,)), "beta")
    with pytest.raises(ConfigError, match="dist=nope"):
        make_actor(nn.Linear(5, 2), spec(1), "nope")
    with pytest.raises(ConfigError, match="dist.clip=sideways"):
        make_actor(nn.Linear(5, 2), spec(1), "gaussian", clip="sideways")


class ShiftedBetaHead(nn.Module):
    """α, β = softplus(x) + 2: a head no built-in family has."""

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a, b = x.chunk(2, dim=-1)
        return torch.nn.functional.softplus(a) + 2.0, torch.nn.functional.softplus(b) + 2.0


#: A family defined here, outside beta_rl: ScaledBeta under a new name, head and keys.
SHIFTED_BETA = PolicyFamily(
    name="shifted_beta",
    distribution=ScaledBeta,
    head=lambda low, high, options: ShiftedBetaHead(),
    arguments={"concentration1": "a", "concentration0": "b"},
    statistics={"a": mean_of("a"), "b": mean_of("b")},
)


@pytest.fixture
def shifted_beta(monkeypatch):
    """SHIFTED_BETA registered for one test (the registry is restored afterwards)."""
    monkeypatch.setattr(policies, "FAMILIES", dict(policies.FAMILIES))
    return register_family(SHIFTED_BETA)


def test_a_family_registered_outside_the_library_is_built_validated_and_logged(shifted_beta):
    torch.manual_seed(0)
    assert param_keys("shifted_beta") == ("a", "b")
    assert head_size("shifted_beta", 3) == 6
    actor = make_actor(nn.Linear(5, 6), spec(3), "shifted_beta")
    td = actor(obs())
    assert ((td["action"] >= LOW) & (td["action"] <= HIGH)).all()
    assert (td["a"] >= 2).all() and (td["b"] >= 2).all()
    dist = actor.get_dist(td.select("a", "b", "observation"))
    assert isinstance(dist, ScaledBeta)
    torch.testing.assert_close(dist.log_prob(td["action"]), td["action_log_prob"])
    # The run config's path: validation, the actor from the dist group, the logged statistics.
    cfg = compose_config("dist=beta")
    cfg.dist.name = "shifted_beta"
    validate(cfg)
    td = make_actor(nn.Linear(5, head_size("shifted_beta", 3)), spec(3), "shifted_beta")(obs())
    metrics = policy_metrics(td, "shifted_beta", (LOW, HIGH))
    assert set(metrics) == {"policy/a", "policy/b", "policy/clipped"}
    assert metrics["policy/a"] == pytest.approx(td["a"].mean().item())
    with pytest.raises(ValueError, match="already registered"):
        register_family(SHIFTED_BETA)


def test_a_config_option_its_family_does_not_read_is_a_one_line_error():
    with pytest.raises(ConfigError) as err:
        validate(compose_config("dist=beta", "+dist.clip=action"))
    assert str(err.value) == (
        "dist.clip=action: dist=beta has no option clip; allowed options: none"
    )
    with pytest.raises(ConfigError) as err:
        validate(compose_config("dist=tanh_normal", "+dist.components=3"))
    assert str(err.value) == (
        "dist.components=3: dist=tanh_normal has no option components; allowed options: "
        "dist.sigma, dist.sigma_init"
    )
    with pytest.raises(ConfigError, match="^dist.name=nope; allowed: beta, gaussian, "):
        validate(compose_config("dist=beta", "dist.name=nope"))


def test_rbf_features_are_fixed_seeded_and_approximate_the_kernel():
    mean, std = torch.zeros(3), torch.ones(3)
    f = RBFFeatures(mean, std, seed=3)
    assert f.out_features == 400 and not list(f.parameters())
    x = torch.randn(10, 3)
    torch.testing.assert_close(f(x), RBFFeatures(mean, std, seed=3)(x))
    assert not torch.allclose(f(x), RBFFeatures(mean, std, seed=4)(x))
    # With many components, φ(x)·φ(y) approaches exp(−γ‖x − y‖²) for each bandwidth γ.
    gamma = 0.5
    big = RBFFeatures(mean, std, bandwidths=[gamma], components=40000, seed=0)
    y = x + 0.5 * torch.randn(10, 3)
    approx = (big(x) * big(y)).sum(-1)
    exact = torch.exp(-gamma * ((x - y) ** 2).sum(-1))
    torch.testing.assert_close(approx, exact, atol=0.03, rtol=0)


def test_rbf_features_standardize_with_sample_statistics():
    samples = torch.randn(5000, 2) * torch.tensor([10.0, 0.1]) + torch.tensor([3.0, -1.0])
    f = RBFFeatures.from_samples(samples)
    torch.testing.assert_close(f.obs_mean, samples.mean(0))
    torch.testing.assert_close(f.obs_std, samples.std(0))
