"""ScaledBeta in float32 for large concentrations (a near-deterministic Beta policy): log-prob,
entropy and gradients against scipy and float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from beta_rl.distributions import ScaledBeta


@pytest.mark.parametrize("conc", [1e4, 1e5, 1e6])
def test_scaled_beta_float32_log_prob_and_entropy_match_scipy_for_large_concentrations(conc):
    a = torch.full((1, 1), conc)
    d = ScaledBeta(a, a, -1.0, 1.0)
    ref = stats.beta(conc, conc, loc=-1.0, scale=2.0)
    sd = ref.std()
    x = torch.tensor([[0.0], [sd], [-2 * sd], [3 * sd], [-0.5 * sd]], dtype=torch.float32)
    lp = d.log_prob(x)
    assert lp.dtype == torch.float32 and d.entropy().dtype == torch.float32
    np.testing.assert_allclose(lp.numpy(), ref.logpdf(x.double().numpy())[:, 0], atol=1e-3)
    assert d.entropy().item() == pytest.approx(ref.entropy(), abs=1e-3)
    # Asymmetric, and a batch of several dimensions.
    b = torch.tensor([[conc, 3 * conc]])
    d2 = ScaledBeta(b, b.flip(-1), torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 4.0]))
    refs = [
        stats.beta(conc, 3 * conc, loc=-1.0, scale=2.0),
        stats.beta(3 * conc, conc, loc=0.0, scale=4.0),
    ]
    y = d2.sample((3,))
    expected = sum(r.logpdf(y[..., i].double().numpy()) for i, r in enumerate(refs))
    np.testing.assert_allclose(d2.log_prob(y).numpy(), expected, atol=1e-3)
    assert d2.entropy().item() == pytest.approx(sum(r.entropy() for r in refs), abs=1e-3)


def test_scaled_beta_float32_gradients_follow_the_float64_ones():
    a32 = torch.tensor([[1e5, 2.0]], requires_grad=True)
    b32 = torch.tensor([[1e5, 5.0]], requires_grad=True)
    a64 = a32.detach().double().requires_grad_()
    b64 = b32.detach().double().requires_grad_()
    x = torch.tensor([[0.001, -0.3]])
    for a, b in ((a32, b32), (a64, b64)):
        d = ScaledBeta(a, b, -1.0, 1.0)
        (d.log_prob(x.to(a.dtype)) + d.entropy()).sum().backward()
    torch.testing.assert_close(a32.grad.double(), a64.grad, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(b32.grad.double(), b64.grad, rtol=1e-4, atol=1e-6)
    # rsample stays differentiable, and log_prob passes gradients to the action.
    sample = ScaledBeta(a32, b32, -1.0, 1.0).rsample()
    (g,) = torch.autograd.grad(ScaledBeta(a32, b32, -1.0, 1.0).log_prob(sample).sum(), a32)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
