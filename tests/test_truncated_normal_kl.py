"""An analytic KL divergence for TorchRL's TruncatedNormal, against scipy, and its use in TRPO's
and ACER's trust regions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats
from tensordict import TensorDict
from torch import nn
from torch.distributions import kl_divergence
from torchrl.data import Bounded
from torchrl.modules import TruncatedNormal

from beta_rl.policies import make_actor
from tests.test_acer_average_and_retrace import acer_loss, acer_segments
from tests.test_trpo import kl_hessian

#: (μ_p, σ_p, μ_q, σ_q, low, high): inside, beyond a bound, narrow, wide, at a bound.
TRUNCATED_CASES = [
    (0.2, 0.5, -0.3, 0.8, -1.0, 1.0),
    (1.5, 0.3, 1.2, 0.4, -1.0, 1.0),
    (-0.9, 0.05, -0.8, 0.1, -1.0, 1.0),
    (0.0, 3.0, 0.5, 2.0, -1.0, 2.0),
    (0.1, 0.01, 0.12, 0.015, -1.0, 1.0),
    (3.0, 0.2, 2.0, 0.5, -1.0, 2.0),
    (-0.5, 0.1, 0.6, 0.3, -1.0, 2.0),
]


def scipy_truncated_kl(mp, sp, mq, sq, low, high) -> float:
    p = stats.truncnorm((low - mp) / sp, (high - mp) / sp, loc=mp, scale=sp)
    q = stats.truncnorm((low - mq) / sq, (high - mq) / sq, loc=mq, scale=sq)
    centre = min(max(mp, low), high)
    return integrate.quad(
        lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)),
        low,
        high,
        points=[centre, min(max(centre - 5 * sp, low), high), min(max(centre + 5 * sp, low), high)],
        limit=500,
        epsabs=1e-13,
        epsrel=1e-12,
    )[0]


def test_truncated_normal_kl_matches_scipy():
    params = np.array(TRUNCATED_CASES)
    mp, sp, mq, sq, low, high = (torch.tensor(params[:, i])[:, None] for i in range(6))
    # One action dimension per case; each case has its own bounds.
    rows = []
    for i in range(len(TRUNCATED_CASES)):
        p = TruncatedNormal(mp[i], sp[i], low=low[i], high=high[i])
        q = TruncatedNormal(mq[i], sq[i], low=low[i], high=high[i])
        rows.append(kl_divergence(p, q))
    ours = torch.stack(rows).numpy()
    ref = np.array([scipy_truncated_kl(*case) for case in TRUNCATED_CASES])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-6)
    assert (ref > 1e-3).all()


def test_truncated_normal_kl_sums_over_dimensions_keeps_the_dtype_and_is_zero_at_identity():
    g = torch.Generator().manual_seed(0)
    loc, scale = torch.randn(5, 3, generator=g), 0.1 + torch.rand(5, 3, generator=g)
    low, high = torch.tensor([-1.0, 0.0, -2.0]), torch.tensor([1.0, 3.0, 2.0])
    p = TruncatedNormal(loc, scale, low=low, high=high)
    q = TruncatedNormal(loc + 0.3, scale * 1.5, low=low, high=high)
    kl = kl_divergence(p, q)
    assert kl.shape == (5,) and kl.dtype == torch.float32
    assert torch.equal(kl_divergence(p, p), torch.zeros(5))
    per_dim = [
        scipy_truncated_kl(
            loc[i, j].item(),
            p.base_dist.scale[i, j].item(),
            loc[i, j].item() + 0.3,
            q.base_dist.scale[i, j].item(),
            low[j].item(),
            high[j].item(),
        )
        for i in range(5)
        for j in range(3)
    ]
    np.testing.assert_allclose(kl.numpy(), np.reshape(per_dim, (5, 3)).sum(-1), atol=1e-5)
    with pytest.raises(ValueError, match="same low and high"):
        kl_divergence(p, TruncatedNormal(loc, scale, low=low - 1, high=high))


def test_truncated_normal_kl_is_twice_differentiable_in_both_sides():
    def kl(mp, sp, mq, sq):
        low = torch.tensor([-1.0, -1.0, -1.0], dtype=torch.float64)
        high = torch.tensor([1.0, 2.0, 1.0], dtype=torch.float64)
        p = TruncatedNormal(mp, sp, low=low, high=high)
        return kl_divergence(p, TruncatedNormal(mq, sq, low=low, high=high))

    args = [
        torch.tensor([[0.2, 1.8, -1.3]], dtype=torch.float64),
        torch.tensor([[0.5, 0.2, 0.05]], dtype=torch.float64),
        torch.tensor([[-0.3, 2.5, -1.1]], dtype=torch.float64),
        torch.tensor([[0.8, 0.4, 0.07]], dtype=torch.float64),
    ]
    args = [a.requires_grad_() for a in args]
    assert torch.autograd.gradcheck(kl, args)
    assert torch.autograd.gradgradcheck(kl, args)


def test_truncated_normal_kl_far_in_a_tail_and_at_extreme_parameters():
    """σ down to 1e-4 and means up to 4 units outside [−2, 3] (the fuzz tests' ranges): finite,
    non-negative, finite gradients. Far below the interval both distributions tend to
    low + Exp(λ), λ = (low − μ)/σ², whose KL is log(λ_p/λ_q) + λ_q/λ_p − 1 (up to O(1/α²))."""
    low, high = torch.tensor([-2.0]), torch.tensor([3.0])
    loc_p, scale_p, loc_q, scale_q = -5.5915, 1.0118e-4, -3.9649, 3.4433e-4
    p = TruncatedNormal(torch.tensor([[loc_p]]), torch.tensor([[scale_p]]), low=low, high=high)
    q = TruncatedNormal(torch.tensor([[loc_q]]), torch.tensor([[scale_q]]), low=low, high=high)
    rate_p, rate_q = (-2 - loc_p) / scale_p**2, (-2 - loc_q) / scale_q**2
    limit = math.log(rate_p / rate_q) + rate_q / rate_p - 1
    assert kl_divergence(p, q).item() == pytest.approx(limit, abs=1e-4)  # not negative

    g = torch.Generator().manual_seed(0)
    raw = [(torch.rand(4096, 1, generator=g) * 12 - 6).requires_grad_() for _ in range(4)]
    locs, scales = raw[::2], [1e-4 + 10 ** (x / 1.5 - 2) for x in raw[1::2]]
    p, q = (TruncatedNormal(m, s, low=low, high=high) for m, s in zip(locs, scales, strict=True))
    for kl in (kl_divergence(p, q), kl_divergence(q, p)):
        assert torch.isfinite(kl).all() and (kl >= 0).all()
        grads = torch.autograd.grad(kl.sum(), raw, retain_graph=True)
        assert all(torch.isfinite(grad).all() for grad in grads)


def trpo_kl_hessian(dist: str, batch: int, seed: int = 0) -> torch.Tensor:
    """The Hessian of TRPO's mean KL(π_old‖π_θ) at θ_old over a small actor's parameters
    (float64, so that rounding does not blur the smallest eigenvalue)."""
    torch.manual_seed(seed)
    spec = Bounded(low=-torch.ones(2), high=2 * torch.ones(2), shape=(2,))
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 4)).double()
    actor = make_actor(net, spec, dist)
    obs = torch.randn(batch, 3, dtype=torch.float64)
    with torch.no_grad():
        td = actor(TensorDict({"observation": obs}, [batch]))
        fixed = actor.get_dist(td)
    return kl_hessian(actor, fixed, td, list(actor.parameters()))


def test_trpo_kl_hessian_of_the_truncated_normal_is_positive_semidefinite():
    """A sample estimate of the KL gives an indefinite Hessian; the analytic KL's Hessian at
    θ_old is the Fisher matrix."""
    eig = torch.linalg.eigvalsh(trpo_kl_hessian("truncated_normal", batch=64))
    assert eig.min().item() >= -1e-6, eig[:3]
    assert eig.max().item() > 1e-3


def test_acer_trust_region_uses_the_exact_kl_of_the_truncated_normal():
    loss, actor, _ = acer_loss("truncated_normal")
    with torch.no_grad():  # move the average policy away from the current one
        for p in loss.target_actor_network_params.values(True, True):
            if p.is_floating_point():
                p.add_(0.2)
    td = acer_segments(actor)
    first, second = loss(td)["kl_average"].item(), loss(td)["kl_average"].item()
    obs = td.select("observation")
    avg = actor.build_dist_from_params(loss.policy_statistics(obs, average=True))
    current = actor.build_dist_from_params(loss.policy_statistics(obs))
    exact = kl_divergence(avg, current).mean().item()
    assert first == second == pytest.approx(exact, rel=1e-6)
    assert exact > 1e-3
