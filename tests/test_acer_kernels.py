"""ACER's policy terms: each closed form (log π, H, KL and their φ-gradients; the draws) against
the distribution objects and float64 autograd, term by term."""

from __future__ import annotations

import pytest
import torch

from beta_rl.distributions import BoundedNormal, ScaledBeta
from beta_rl.objectives.acer_kernels import (
    AutogradTerms,
    BetaTerms,
    NormalTerms,
    policy_terms,
)

LOW, HIGH = torch.tensor([-1.0, 0.0, 2.0]), torch.tensor([2.0, 0.5, 6.0])


def statistics(dist: str, seed: int):
    """φ of the current and of the average policy for 40 states × 3 action dimensions (float64),
    and actions inside the bounds (two per state: a and a′), a few at the bounds."""
    g = torch.Generator().manual_seed(seed)
    shape = (40, 3)
    if dist == "beta":
        phi = [1 + 4 * torch.rand(shape, generator=g, dtype=torch.float64) for _ in "ab"]
        avg = [
            p * torch.exp(0.3 * torch.randn(shape, generator=g, dtype=torch.float64)) for p in phi
        ]
    else:
        loc = LOW + (HIGH - LOW) * torch.rand(shape, generator=g, dtype=torch.float64)
        scale = 0.05 + torch.rand(shape, generator=g, dtype=torch.float64)
        phi = [loc, scale]
        avg = [loc + 0.2 * torch.randn(shape, generator=g), scale * 1.3]
    actions = LOW + (HIGH - LOW) * torch.rand((2, *shape), generator=g, dtype=torch.float64)
    actions[0, :3] = LOW.double()  # at the bounds: the Beta's log-prob is clamped there
    actions[1, :3] = HIGH.double()
    return phi, avg, actions


def distribution(dist: str, stats, clip: str = "env"):
    if dist == "beta":
        return ScaledBeta(*stats, LOW, HIGH)
    return BoundedNormal(*stats, LOW, HIGH, clip=clip)


def closed_form(dist: str, stats, clip: str = "env"):
    if dist == "beta":
        return BetaTerms(stats, LOW.double(), HIGH.double())
    return NormalTerms(stats, LOW.double(), HIGH.double(), clip)


CASES = [("beta", "env"), ("gaussian", "env"), ("gaussian", "action")]


@pytest.mark.parametrize("dist, clip", CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_each_closed_form_term_is_its_distributions_autograd_gradient(dist, clip, seed):
    phi, avg, actions = statistics(dist, seed)
    coeff = torch.randn(actions.shape[:-1], generator=torch.Generator().manual_seed(seed + 9))
    coeff = coeff.double()

    def autograd(term):
        leaves = [p.clone().requires_grad_(True) for p in phi]
        value = term(distribution(dist, leaves, clip))
        grads = torch.autograd.grad(value.sum(), leaves, allow_unused=True)
        return value.detach(), [
            torch.zeros_like(p) if d is None else d for d, p in zip(grads, phi, strict=True)
        ]

    # log π(a|φ), weighted per action: the first two terms of the policy objective
    lp_ref, dlp_ref = autograd(lambda d: coeff * d.log_prob(actions))
    # H[π_φ]: the entropy bonus
    h_ref, dh_ref = autograd(lambda d: d.entropy())
    # KL(π_avg‖π_φ): the trust region's k
    kl_ref, dkl_ref = autograd(
        lambda d: torch.distributions.kl_divergence(distribution(dist, avg), d)
    )

    for terms in (
        closed_form(dist, phi, clip),
        AutogradTerms(lambda s: distribution(dist, s, clip), phi),
    ):
        log_prob, entropy, kl = terms.log_prob(actions), terms.entropy(), terms.kl(avg)
        torch.testing.assert_close(coeff * log_prob, lp_ref, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(entropy, h_ref, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(kl, kl_ref, rtol=1e-10, atol=1e-12)
        # g with one term at a time, and k
        g_log_prob, k = terms.gradients(coeff, 0.0)
        g_entropy, _ = terms.gradients(torch.zeros_like(coeff), 1.0)
        pairs = [*zip(g_log_prob, dlp_ref, strict=True), *zip(g_entropy, dh_ref, strict=True)]
        pairs += list(zip(k, dkl_ref, strict=True))
        for ours, ref in pairs:
            torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-12)
        # the combination: c·∇ log π + c_H·∇H
        g, _ = terms.gradients(coeff, 0.37)
        for ours, a, b in zip(g, dlp_ref, dh_ref, strict=True):
            torch.testing.assert_close(ours, a + 0.37 * b, rtol=1e-10, atol=1e-12)
    assert all(d.abs().max() > 1e-3 for d in (*dlp_ref, *dkl_ref))  # no term is trivially 0
    assert dh_ref[-1].abs().max() > 1e-3
    # The behaviour policy's log-prob (no gradient), for ρ′.
    mu = closed_form(dist, phi, clip).behaviour_log_prob(avg, actions[1])
    torch.testing.assert_close(
        mu, distribution(dist, avg, clip).log_prob(actions[1]), rtol=1e-12, atol=1e-12
    )


def test_the_beta_draws_follow_the_scaled_beta():
    a = torch.tensor([[0.7, 3.0, 8.0]])
    b = torch.tensor([[2.0, 3.0, 1.5]])
    torch.manual_seed(0)
    draws = BetaTerms([a, b], LOW, HIGH).sample((100_000,))
    ref = ScaledBeta(a, b, LOW, HIGH)
    assert draws.shape == (100_000, 1, 3)
    assert ((draws >= LOW) & (draws <= HIGH)).all()
    se = (ref.variance / 100_000).sqrt()
    assert ((draws.mean(0) - ref.mean).abs() < 5 * se).all()
    torch.testing.assert_close(draws.var(0), ref.variance, rtol=0.03, atol=0)


@pytest.mark.parametrize("clip", ["env", "action"])
def test_the_normal_draws_are_the_bounded_normals(clip):
    loc, scale = torch.tensor([[0.5, 0.2, 5.0]]), torch.tensor([[2.0, 0.1, 3.0]])
    torch.manual_seed(3)
    ours = NormalTerms([loc, scale], LOW, HIGH, clip).sample((7,))
    torch.manual_seed(3)
    torch.testing.assert_close(ours, BoundedNormal(loc, scale, LOW, HIGH, clip=clip).sample((7,)))


def test_the_closed_forms_serve_only_their_distributions():
    from torchrl.modules import TanhNormal

    factory, closed = policy_terms(ScaledBeta, ["concentration1", "concentration0"], {})
    assert closed and isinstance(factory([torch.ones(2, 1), torch.ones(2, 1)]), BetaTerms)
    _, closed = policy_terms(ScaledBeta, ["concentration1", "concentration0"], {}, False)
    assert not closed
    factory, closed = policy_terms(TanhNormal, ["loc", "scale"], {"low": -1.0, "high": 1.0})
    assert not closed and isinstance(factory([torch.zeros(2, 1), torch.ones(2, 1)]), AutogradTerms)
