"""Extreme-parameter fuzzing of the policy distributions (float32): log_prob, entropy, KL and their
gradients stay finite for α, β up to 1e6, σ down to 1e-4, means anywhere, actions inside, at and
beyond the bounds."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import kl_divergence
from torchrl.modules import TanhNormal, TruncatedNormal

from beta_rl.distributions import BoundedNormal, ScaledBeta

N = 4096
LOW, HIGH = torch.tensor([-2.0]), torch.tensor([3.0])


def actions(gen: torch.Generator, beyond: bool) -> torch.Tensor:
    """Uniform over the interval (widened by 20% on each side when ``beyond``), with the bounds
    themselves among them."""
    span = 1.4 if beyond else 1.0
    u = torch.rand(N, 1, generator=gen) * span - (span - 1) / 2
    a = LOW + (HIGH - LOW) * u
    a[:64], a[64:128] = LOW, HIGH
    return a


def raw(gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    x = (torch.rand(N, 1, generator=gen) * 12 - 6).requires_grad_()
    y = (torch.rand(N, 1, generator=gen) * 12 - 6).requires_grad_()
    return x, y


def concentration(x):  # 1 + 10^|x|: from 1 up to 1e6
    return 1 + 10 ** x.abs()


def scale(x):  # 1e-4 + 10^(x/1.5 − 2): from 1e-4 up to about 10
    return 1e-4 + 10 ** (x / 1.5 - 2)


DISTS = {
    "beta": lambda x, y: ScaledBeta(concentration(x), concentration(y), LOW, HIGH),
    "gaussian_clip_env": lambda x, y: BoundedNormal(x, scale(y), LOW, HIGH, clip="env"),
    "gaussian_clip_action": lambda x, y: BoundedNormal(x, scale(y), LOW, HIGH, clip="action"),
    "truncated_normal": lambda x, y: TruncatedNormal(x, scale(y), low=LOW, high=HIGH),
    "tanh_normal": lambda x, y: TanhNormal(x, scale(y), low=LOW, high=HIGH),
}
ANALYTIC_KL = ("beta", "gaussian_clip_env", "gaussian_clip_action")


def assert_finite_with_grads(value: torch.Tensor, params, what: str) -> None:
    assert torch.isfinite(value).all(), f"{what}: {(~torch.isfinite(value)).sum()} non-finite"
    grads = torch.autograd.grad(value.sum(), params, allow_unused=True, retain_graph=True)
    for g in grads:
        assert g is None or torch.isfinite(g).all(), f"{what}: non-finite gradient"


@pytest.mark.parametrize("name", sorted(DISTS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_log_prob_entropy_and_kl_stay_finite(name, seed):
    gen = torch.Generator().manual_seed(seed)
    x, y = raw(gen)
    dist = DISTS[name](x, y)
    # TorchRL's TruncatedNormal gives log π = −inf outside its support, as it should; every
    # action it stores comes from its own samples. The others take any action.
    a = actions(gen, beyond=name != "truncated_normal")
    assert_finite_with_grads(dist.log_prob(a), [x, y], f"{name} log_prob")
    assert_finite_with_grads(dist.log_prob(dist.sample()), [x, y], f"{name} log_prob(sample)")
    if name != "tanh_normal":  # TanhNormal has no entropy; the trainers estimate it by sampling
        assert_finite_with_grads(dist.entropy(), [x, y], f"{name} entropy")
    if name in ANALYTIC_KL:
        x2, y2 = raw(gen)
        other = DISTS[name](x2, y2)
        assert_finite_with_grads(kl_divergence(dist, other), [x, y], f"{name} KL")
        kl = kl_divergence(other, dist)
        assert (kl >= -1e-3 * (1 + kl.abs())).all(), f"{name}: negative KL"


def test_beta_kl_in_float32_matches_a_float64_reference_for_huge_concentrations():
    import numpy as np
    from scipy import special as sp

    gen = torch.Generator().manual_seed(3)
    a1, b1, a2, b2 = (concentration(raw(gen)[0]).detach() for _ in range(4))
    kl = kl_divergence(ScaledBeta(a1, b1, LOW, HIGH), ScaledBeta(a2, b2, LOW, HIGH))
    assert kl.dtype == torch.float32
    x1, y1, x2, y2 = (t.double().numpy()[:, 0] for t in (a1, b1, a2, b2))
    ref = (
        sp.betaln(x2, y2)
        - sp.betaln(x1, y1)
        + (x1 - x2) * sp.digamma(x1)
        + (y1 - y2) * sp.digamma(y1)
        + (x2 - x1 + y2 - y1) * sp.digamma(x1 + y1)
    )
    np.testing.assert_allclose(kl.numpy(), ref, rtol=1e-4, atol=1e-4)
