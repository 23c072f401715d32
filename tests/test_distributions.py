"""ScaledBeta and BoundedNormal against scipy as the independent reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import integrate, optimize, stats
from torch.distributions import kl_divergence

from beta_rl.distributions import BoundedNormal, ScaledBeta

RTOL = 1e-5


def random_beta(seed: int, batch: int = 6, dim: int = 3, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    a = 0.3 + 9.7 * torch.rand(batch, dim, generator=g, dtype=dtype)
    b = 0.3 + 9.7 * torch.rand(batch, dim, generator=g, dtype=dtype)
    low = -5 + 4 * torch.rand(dim, generator=g, dtype=dtype)
    high = low + 0.1 + 6 * torch.rand(dim, generator=g, dtype=dtype)
    return a, b, low, high


def scipy_beta(a, b, low, high):
    return stats.beta(a.numpy(), b.numpy(), loc=low.numpy(), scale=(high - low).numpy())


@pytest.mark.parametrize("seed", range(5))
def test_scaled_beta_matches_scipy(seed):
    a, b, low, high = random_beta(seed)
    d = ScaledBeta(a, b, low, high)
    ref = scipy_beta(a, b, low, high)
    x = d.sample((4,))
    np.testing.assert_allclose(d.log_prob(x).numpy(), ref.logpdf(x.numpy()).sum(-1), rtol=RTOL)
    np.testing.assert_allclose(d.entropy().numpy(), ref.entropy().sum(-1), rtol=RTOL)
    np.testing.assert_allclose(d.mean.numpy(), ref.mean(), rtol=RTOL)
    np.testing.assert_allclose(d.variance.numpy(), ref.var(), rtol=RTOL)
    np.testing.assert_allclose(d.deterministic_sample.numpy(), ref.mean(), rtol=RTOL)
    assert d.batch_shape == (6,) and d.event_shape == (3,)


def test_scaled_beta_float32_matches_scipy():
    a, b, low, high = (t.float() for t in random_beta(11))
    d = ScaledBeta(a, b, low, high)
    torch.manual_seed(0)  # the sample, not the suite's order, decides how close x comes to a bound
    x = d.sample((4,))
    ref = scipy_beta(a.double(), b.double(), low.double(), high.double())
    np.testing.assert_allclose(
        d.log_prob(x).numpy(), ref.logpdf(x.double().numpy()).sum(-1), rtol=1e-4, atol=1e-4
    )


def test_scaled_beta_mode_is_the_density_maximum():
    a = torch.tensor([[1.5, 4.0, 7.0]], dtype=torch.float64)
    b = torch.tensor([[3.0, 1.2, 7.0]], dtype=torch.float64)
    low, high = torch.tensor([-2.0, 0.0, 1.0]), torch.tensor([2.0, 0.5, 3.0])
    mode = ScaledBeta(a, b, low, high).mode[0]
    for i in range(3):
        ref = stats.beta(
            a[0, i].item(), b[0, i].item(), loc=low[i].item(), scale=(high - low)[i].item()
        )
        best = optimize.minimize_scalar(
            lambda x, r=ref: -r.pdf(x),
            bounds=(low[i].item(), high[i].item()),
            method="bounded",
            options={"xatol": 1e-10},
        )
        assert mode[i].item() == pytest.approx(best.x, abs=1e-6)
    # α ≤ 1 < β puts the mode at low, β ≤ 1 < α at high.
    edge = ScaledBeta(torch.tensor([[0.5, 3.0]]), torch.tensor([[2.0, 0.7]]), -1.0, 1.0).mode
    assert edge.tolist() == [[-1.0, 1.0]]


def test_scaled_beta_samples_follow_the_distribution():
    torch.manual_seed(0)
    a, b, low, high = 2.5, 0.8, -3.0, 1.0
    d = ScaledBeta(torch.tensor([[a]]), torch.tensor([[b]]), low, high)
    x = d.sample((20000,)).flatten().numpy()
    assert x.min() >= low and x.max() <= high
    p = stats.kstest(x, stats.beta(a, b, loc=low, scale=high - low).cdf).pvalue
    assert p > 1e-3
    r = d.rsample((20000,)).flatten().detach().numpy()
    assert stats.kstest(r, stats.beta(a, b, loc=low, scale=high - low).cdf).pvalue > 1e-3


@pytest.mark.parametrize("seed", range(4))
def test_scaled_beta_kl_matches_numerical_integration(seed):
    a, b, low, high = random_beta(seed, batch=1, dim=2)
    a2, b2, _, _ = random_beta(seed + 100, batch=1, dim=2)
    # Keep the integrands well-behaved: concentrations ≥ 1 (the policy's own range, §4).
    a, b, a2, b2 = a + 0.7, b + 0.7, a2 + 0.7, b2 + 0.7
    p, q = ScaledBeta(a, b, low, high), ScaledBeta(a2, b2, low, high)
    kl = kl_divergence(p, q).item()
    ref = 0.0
    for i in range(2):
        rp = stats.beta(
            a[0, i].item(), b[0, i].item(), loc=low[i].item(), scale=(high - low)[i].item()
        )
        rq = stats.beta(
            a2[0, i].item(), b2[0, i].item(), loc=low[i].item(), scale=(high - low)[i].item()
        )
        ref += integrate.quad(
            lambda x, rp=rp, rq=rq: rp.pdf(x) * (rp.logpdf(x) - rq.logpdf(x)),
            low[i].item(),
            high[i].item(),
            limit=200,
            epsabs=1e-12,
            epsrel=1e-10,
        )[0]
    assert kl == pytest.approx(ref, rel=RTOL)


def test_scaled_beta_kl_needs_the_same_bounds():
    one = torch.ones(1, 1) * 2
    with pytest.raises(ValueError, match="same low and high"):
        kl_divergence(ScaledBeta(one, one, 0.0, 1.0), ScaledBeta(one, one, 0.0, 2.0))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("conc", [1.0, 1.5, 50.0, 1e4])
def test_scaled_beta_finite_at_bounds_and_for_large_parameters(dtype, conc):
    low, high = torch.tensor([-2.0, 0.0], dtype=dtype), torch.tensor([2.0, 10.0], dtype=dtype)
    a = torch.full((3, 2), conc, dtype=dtype, requires_grad=True)
    b = torch.full((3, 2), conc, dtype=dtype, requires_grad=True)
    d = ScaledBeta(a, b, low, high)
    actions = torch.stack([low, high, (low + high) / 2])  # at low, at high, in the middle
    lp = d.log_prob(actions)
    assert torch.isfinite(lp).all()
    (lp.sum() + d.entropy().sum()).backward()
    assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()
    assert torch.isfinite(d.mean).all() and torch.isfinite(d.mode).all()


def test_scaled_beta_rejects_bad_arguments():
    one = torch.ones(2, 1)
    with pytest.raises(ValueError, match="strictly less than high"):
        ScaledBeta(one, one, 1.0, 1.0)
    with pytest.raises(ValueError, match="same shape"):
        ScaledBeta(one, torch.ones(2, 2), 0.0, 1.0)
    with pytest.raises(ValueError, match="one value per action dimension"):
        ScaledBeta(one, one, torch.zeros(3), torch.ones(3))


def test_scaled_beta_support_and_validation():
    d = ScaledBeta(
        torch.ones(1, 2) * 2,
        torch.ones(1, 2) * 3,
        torch.tensor([-1.0, 0.0]),
        torch.tensor([1.0, 5.0]),
    )
    assert d.support.check(torch.tensor([[0.0, 4.9]])).item()
    assert not d.support.check(torch.tensor([[1.5, 1.0]])).item()


# --- Gaussians of §3.2 ---------------------------------------------------------------------------


def test_bounded_normal_clip_env_uses_the_unclipped_action():
    torch.manual_seed(0)
    loc, scale = torch.tensor([[0.5, -1.0]]), torch.tensor([[2.0, 0.3]])
    d = BoundedNormal(loc, scale, -1.0, 1.0, clip="env")
    a = d.sample((5000,))
    assert (a.abs() > 1).any(), "approach 1 stores actions beyond the bounds"
    ref = stats.norm(loc.numpy(), scale.numpy()).logpdf(a.numpy()).sum(-1)
    np.testing.assert_allclose(d.log_prob(a).numpy(), ref, rtol=1e-5)
    assert d.deterministic_sample.tolist() == [[0.5, -1.0]]


def test_bounded_normal_clip_action_uses_the_clipped_action():
    torch.manual_seed(0)
    loc, scale = torch.tensor([[0.5, -1.0]]), torch.tensor([[2.0, 0.3]])
    low, high = torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 0.0])
    d = BoundedNormal(loc, scale, low, high, clip="action")
    a = d.sample((5000,))
    assert ((a >= low) & (a <= high)).all()
    assert (a == high).any() and (a == low).any(), "clipped samples sit exactly on the bounds"
    raw_ref = stats.norm(loc.numpy(), scale.numpy())
    np.testing.assert_allclose(d.log_prob(a).numpy(), raw_ref.logpdf(a.numpy()).sum(-1), rtol=1e-5)
    # The log-prob at a clipped action is the density at the bound, not the mass beyond it.
    at_bound = torch.tensor([[1.0, 0.0]])
    assert d.log_prob(at_bound).item() == pytest.approx(
        raw_ref.logpdf(at_bound.numpy()).sum(), rel=1e-6
    )


def test_bounded_normal_entropy_and_kl():
    p = BoundedNormal(torch.tensor([[0.1, 0.2]]), torch.tensor([[0.5, 1.5]]), -1.0, 1.0)
    q = BoundedNormal(torch.tensor([[-0.3, 0.0]]), torch.tensor([[0.8, 1.0]]), -1.0, 1.0)
    ref_h = stats.norm([0.1, 0.2], [0.5, 1.5]).entropy().sum()
    assert p.entropy().item() == pytest.approx(ref_h, rel=1e-6)
    ref_kl = 0.0
    for mp, sp, mq, sq in [(0.1, 0.5, -0.3, 0.8), (0.2, 1.5, 0.0, 1.0)]:
        rp, rq = stats.norm(mp, sp), stats.norm(mq, sq)
        ref_kl += integrate.quad(
            lambda x, rp=rp, rq=rq: rp.pdf(x) * (rp.logpdf(x) - rq.logpdf(x)), -20, 20
        )[0]
    assert kl_divergence(p, q).item() == pytest.approx(ref_kl, rel=1e-5)


def test_bounded_normal_rejects_bad_arguments():
    with pytest.raises(ValueError, match="clip='nope'"):
        BoundedNormal(torch.zeros(1, 1), torch.ones(1, 1), clip="nope")
    with pytest.raises(ValueError, match="strictly less than high"):
        BoundedNormal(torch.zeros(1, 1), torch.ones(1, 1), 2.0, -2.0)
