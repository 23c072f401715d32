"""TRPO's pieces on small real policies: CG, Fisher-vector products, one step, keys, gradients."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torch.nn.utils import parameters_to_vector
from torchrl.data import Bounded
from torchrl.modules import ValueOperator

from beta_rl.distributions import policy_kl
from beta_rl.objectives.trpo import TRPOLoss, conjugate_gradient, fisher_vector_product
from beta_rl.policies import head_size, make_actor


@pytest.mark.parametrize("n", [1, 5, 40])
def test_conjugate_gradient_solves_spd_systems(n):
    g = torch.Generator().manual_seed(n)
    m = torch.randn(n, n, generator=g, dtype=torch.float64)
    a = m @ m.T + 0.5 * torch.eye(n, dtype=torch.float64)
    b = torch.randn(n, generator=g, dtype=torch.float64)
    x, residual = conjugate_gradient(lambda v: a @ v, b, iters=4 * n, residual_tol=1e-20)
    torch.testing.assert_close(x, torch.linalg.solve(a, b), rtol=1e-6, atol=1e-8)
    assert residual < 1e-6


def tiny(dist: str, obs_dim: int = 3, act_dim: int = 2, batch: int = 256, seed: int = 0):
    torch.manual_seed(seed)
    spec = Bounded(low=-torch.ones(act_dim), high=2 * torch.ones(act_dim), shape=(act_dim,))
    out = head_size(dist, act_dim)
    net = nn.Sequential(nn.Linear(obs_dim, 8), nn.Tanh(), nn.Linear(8, out))
    actor = make_actor(net, spec, dist)
    critic = ValueOperator(
        nn.Sequential(nn.Linear(obs_dim, 8), nn.Tanh(), nn.Linear(8, 1)), in_keys=["observation"]
    )
    obs = torch.randn(batch, obs_dim)
    with torch.no_grad():
        td = actor(TensorDict({"observation": obs}, [batch]))
    td["advantage"] = td["action"].sum(-1, keepdim=True) - 1.0  # a synthetic advantage
    td["value_target"] = torch.randn(batch, 1)
    return actor, critic, td


def kl_hessian(actor, fixed, td, params) -> torch.Tensor:
    """The Hessian of TRPO's mean KL(fixed‖π_θ) on ``td`` in the actor's parameters ``params``
    (in the order of ``actor.named_parameters()``), at their current values."""
    names = [n for n, _ in actor.named_parameters()]

    def kl_of(flat: torch.Tensor) -> torch.Tensor:
        chunks, i = [], 0
        for p in params:
            chunks.append(flat[i : i + p.numel()].view_as(p))
            i += p.numel()
        out = torch.func.functional_call(
            actor, dict(zip(names, chunks, strict=True)), (td.select("observation").clone(),)
        )
        return policy_kl(fixed, actor.build_dist_from_params(out), td["action"]).mean()

    return torch.autograd.functional.hessian(kl_of, parameters_to_vector(params).detach())


@pytest.mark.parametrize("dist", ["beta", "gaussian", "beta_mixture"])
def test_fisher_vector_product_is_the_kl_hessian(dist):
    """For the mixture: the Hessian of its KL bound (what TRPO constrains)."""
    actor, critic, td = tiny(dist, batch=32)
    loss = TRPOLoss(actor, critic)
    params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    with torch.no_grad(), loss._actor():
        fixed = actor.get_dist(td)

    theta = parameters_to_vector(params).detach()
    hessian = kl_hessian(actor, fixed, td, params)
    v = torch.randn_like(theta)
    damping = 0.1
    with loss._actor():
        fvp = fisher_vector_product(
            lambda: policy_kl(fixed, actor.get_dist(td), td["action"]).mean(),
            params,
            damping=damping,
        )
        got = fvp(v)
    torch.testing.assert_close(got, hessian @ v + damping * v, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    "dist", ["beta", "gaussian", "tanh_normal", "truncated_normal", "beta_mixture"]
)
def test_one_step_respects_the_trust_region_and_improves(dist):
    actor, critic, td = tiny(dist)
    loss = TRPOLoss(actor, critic, max_kl=0.01)
    before = -loss(td)["loss_objective"].item()
    info = loss.policy_step(td)
    after = -loss(td)["loss_objective"].item()
    assert info.kl <= 1.5 * 0.01 + 1e-6
    assert after >= before - 1e-7
    if info.accepted:
        assert after > before and info.line_search_steps >= 1
    assert loss(td)["kl"].item() == pytest.approx(info.kl, rel=1e-4, abs=1e-7)


def test_a_rejected_step_keeps_the_parameters():
    actor, critic, td = tiny("beta")
    loss = TRPOLoss(actor, critic, max_kl=0.01, accept_ratio=1e9)  # nothing can be accepted
    theta = parameters_to_vector(list(actor.parameters())).clone()
    info = loss.policy_step(td)
    assert not info.accepted
    torch.testing.assert_close(parameters_to_vector(list(actor.parameters())), theta)


def test_keys_can_be_renamed():
    actor, critic, td = tiny("gaussian")
    loss = TRPOLoss(actor, critic)
    loss.set_keys(advantage="adv", value_target="vt")
    td.rename_key_("advantage", "adv")
    td.rename_key_("value_target", "vt")
    out = loss(td)
    assert torch.isfinite(out["loss_objective"]) and torch.isfinite(out["loss_critic"])
    with pytest.raises(KeyError):
        loss(td.exclude("vt"))


def test_critic_gradients_reach_only_the_critic():
    actor, critic, td = tiny("beta")
    loss = TRPOLoss(actor, critic)
    loss(td)["loss_critic"].backward()
    assert all(p.grad is None for p in actor.parameters())
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in critic.parameters())
