"""Chapter 3 / appendix A analysis (beta_rl.analysis): exact values, Monte Carlo, figures.

Monte Carlo tolerances: every Monte Carlo mean is compared with its exact value within
``Z = 4.5`` standard errors (the standard error is estimated from the same draws). The seeds are
fixed, so the tests are deterministic; for a fresh seed, a Gaussian error exceeds 4.5 standard
errors with probability 7e-6, so even the ~50 comparisons below would all pass with probability
above 0.999. Each test also checks that its standard errors are small enough for the comparison to
mean something.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import integrate, special, stats

from beta_rl import analysis as A

Z = 4.5
SIGMAS = (0.05, 0.1, 0.2, 0.3, 0.4)


@pytest.fixture(scope="module")
def setup() -> A.BoundarySetup:
    return A.BoundarySetup()


@pytest.fixture(scope="module")
def bias(setup: A.BoundarySetup) -> dict[str, np.ndarray]:
    return A.boundary_bias(SIGMAS, setup, n_samples=100_000, seed=1)


def expected_shortfall(z: np.ndarray) -> np.ndarray:
    """E[(X − z)⁺] for X ~ N(0, 1)."""
    return stats.norm.pdf(z) - z * stats.norm.sf(z)


# -- (a) §3.2, Figure 3.1 ------------------------------------------------------------------------
def test_setup_reward_is_padded_beyond_the_bounds(setup):
    a = np.array([-1.5, -1.0, 0.9, 1.0, 1.7])
    r = setup.reward(a)
    assert r[2] == pytest.approx(1.0)  # the peak, at 0.9·high
    assert r[0] == r[1] and r[3] == r[4]  # "replicated" padding
    assert setup.reward_extended(1.7) < setup.reward(1.7)  # over-estimated outside the bound
    scaled = A.BoundarySetup.for_interval(0.0, 4.0)
    assert (scaled.mu, scaled.center, scaled.width) == pytest.approx((3.6, 3.8, 0.4))
    with pytest.raises(ValueError):
        A.BoundarySetup(mu=1.5)


def test_gaussian_quadrature_matches_independent_closed_forms(setup, bias):
    mu, c, w, lo, hi = setup.mu, setup.center, setup.width, setup.low, setup.high
    r_lo, r_hi = float(setup.reward(lo)), float(setup.reward(hi))
    s = np.asarray(SIGMAS)
    z_lo, z_hi = (lo - mu) / s, (hi - mu) / s
    # Gaussian bump convolved with the Gaussian policy: E[r̃] = w/√(w²+σ²) exp(−(μ−c)²/(2(w²+σ²))).
    var = w**2 + s**2
    extended = -(mu - c) / var * w / np.sqrt(var) * np.exp(-((mu - c) ** 2) / (2 * var))
    np.testing.assert_allclose(bias["extended_quad"], extended, rtol=1e-9, atol=1e-11)
    # The true gradient by central differences of the objective (quadrature + atoms).
    h = 1e-5
    fd = [
        (A.gaussian_objective(setup, si, mu + h) - A.gaussian_objective(setup, si, mu - h))
        / (2 * h)
        for si in SIGMAS
    ]
    np.testing.assert_allclose(bias["true_quad"], fd, rtol=1e-6)
    # Approach 2: bias = −r(high)·E[(X − z_h)⁺]/σ + r(low)·E[(z_l − X)⁺]/σ (derived in the module).
    bias2 = (-r_hi * expected_shortfall(z_hi) + r_lo * expected_shortfall(-z_lo)) / s
    np.testing.assert_allclose(bias["bias_approach2"], bias2, rtol=1e-8, atol=1e-12)
    # Approach 1 against r̃: the two tail integrals of §3.2, ∫ π ∇log π [Q(±h) − Q(a)].
    for i, si in enumerate(SIGMAS):

        def tail(a, bound_reward, si=si):
            score = (a - mu) / si**2
            return stats.norm.pdf(a, mu, si) * score * (bound_reward - setup.reward_extended(a))

        thesis = integrate.quad(tail, -np.inf, lo, args=(r_lo,))[0]
        thesis += integrate.quad(tail, hi, np.inf, args=(r_hi,))[0]
        assert bias["bias_thesis"][i] == pytest.approx(thesis, rel=1e-7, abs=1e-11)


def test_monte_carlo_agrees_with_quadrature(bias):
    for key in (*A.GAUSSIAN_KEYS, "beta"):
        mc, quad, se = bias[f"{key}_mc"], bias[f"{key}_quad"], bias[f"{key}_se"]
        assert np.all(se > 0) and np.all(se < 0.05 * np.abs(quad)), (key, se)  # meaningful
        assert np.all(np.abs(mc - quad) <= Z * se), (key, (mc - quad) / se)


def test_approach1_and_censored_likelihood_are_unbiased_for_the_clipped_objective(bias):
    # Score-function estimators of E[f(a)] are unbiased for any f, here f = r∘clip (approach 1);
    # the censored density is the exact law of the clipped action.
    np.testing.assert_allclose(bias["bias_approach1"], 0.0, atol=1e-9)
    np.testing.assert_allclose(bias["bias_censored"], 0.0, atol=1e-9)


def test_approach2_is_biased_towards_the_interior_once_sigma_reaches_the_bound(bias):
    sig, b2, true = bias["sigma"], bias["bias_approach2"], bias["true_quad"]
    assert np.all(b2 < 0)  # r ≥ 0 and r(high) > r(low): the bias pulls μ away from the bound
    assert abs(b2[sig == 0.05][0]) < 1e-3  # σ = d/4: hardly any mass outside
    large = sig >= 0.2  # σ ≥ distance to the bound
    assert np.all(np.abs(b2[large]) > 0.25 * true[large])
    small = sig <= 0.3
    assert np.all(np.diff(np.abs(b2[small])) > 0)  # grows with σ up to 1.5× the distance
    # Monte Carlo sees it too (difference of two independent-error means, conservatively).
    mc_bias = bias["approach2_mc"] - bias["true_mc"]
    se = np.hypot(bias["approach2_se"], bias["true_se"])
    assert np.all(mc_bias[large] < -Z * se[large])


def test_thesis_bias_of_approach1_against_the_extended_reward(bias):
    """§3.2's bias of g'_q (against r̃): positive (towards the bound) and growing with σ; against
    the same reference approach 2's two biases partly cancel, so here it is the smaller one."""
    sig, bt = bias["sigma"], bias["bias_thesis"]
    assert abs(bt[0]) < 1e-3
    assert np.all(bt[1:] > 0)
    assert np.all(np.diff(bt[sig <= 0.3]) > 0)
    assert np.all(np.abs(bias["bias_thesis_approach2"][1:]) < bt[1:])


def test_reward_offset_moves_only_approach2(setup):
    """A constant added to the reward (a baseline) leaves every unbiased estimator unchanged, but
    E[c·∇log N(a')] = c·(E[(z_l − X)⁺] − E[(X − z_h)⁺])/σ ≠ 0 (§3.2: the baseline no longer
    integrates to zero)."""
    shifted = A.BoundarySetup(offset=1.0)
    for sigma in (0.1, 0.3):
        g0 = A.gaussian_gradients_quad(setup, sigma)
        g1 = A.gaussian_gradients_quad(shifted, sigma)
        for key in ("true", "approach1", "censored", "extended"):
            assert g1[key] == pytest.approx(g0[key], abs=1e-9)
        z_lo, z_hi = (setup.low - setup.mu) / sigma, (setup.high - setup.mu) / sigma
        moved = (expected_shortfall(-z_lo) - expected_shortfall(z_hi)) / sigma
        assert g1["approach2"] - g0["approach2"] == pytest.approx(moved, rel=1e-8)
        assert moved < -0.05


def test_beta_policy_is_unbiased_and_matches_its_moments(setup, bias):
    np.testing.assert_allclose(bias["beta_quad"], bias["beta_true_quad"], rtol=1e-7, atol=1e-8)
    assert np.all(np.abs(bias["bias_beta"]) < 1e-7)
    w = setup.high - setup.low
    for sigma, alpha, beta in zip(SIGMAS, bias["beta_alpha"], bias["beta_beta"], strict=True):
        dist = stats.beta(alpha, beta)
        assert setup.low + w * dist.mean() == pytest.approx(setup.mu)
        assert w * dist.std() == pytest.approx(sigma)
    with pytest.raises(ValueError):  # no Beta with mean 0.8 on [−1, 1] has σ ≥ 2·√(0.9·0.1)
        A.beta_shape_from_moments(0.8, 0.6)


def test_beta_score_matches_torch_autograd():
    low, high, mean, std = -1.0, 1.0, 0.8, 0.2
    x = np.array([0.05, 0.4, 0.85, 0.97, 0.999])
    per_point = []
    for xi in x:
        mu = torch.tensor(mean, dtype=torch.float64, requires_grad=True)
        m, v = (mu - low) / (high - low), (std / (high - low)) ** 2
        kappa = m * (1 - m) / v - 1
        dist = torch.distributions.Beta(m * kappa, (1 - m) * kappa)
        dist.log_prob(torch.tensor(xi, dtype=torch.float64)).backward()
        per_point.append(mu.grad.item())
    ours = A.beta_score_mean(np.log(x), np.log1p(-x), mean, std, low, high)
    np.testing.assert_allclose(ours, per_point, rtol=1e-10)


# -- (b) appendix A: Fisher information ------------------------------------------------------------
@pytest.mark.parametrize(("mu", "sigma", "seed"), [(0.0, 1.0, 0), (0.8, 0.3, 1), (-2.0, 0.05, 2)])
def test_fisher_normal_analytic_vs_monte_carlo_and_quadrature(mu, sigma, seed):
    exact = A.fisher_normal(mu, sigma)
    np.testing.assert_allclose(exact, np.diag([1 / sigma**2, 2 / sigma**2]))
    est = A.fisher_normal_mc(mu, sigma, n_samples=20_000, seed=seed)
    assert np.all(est.stderr < 0.05 * exact.max())
    assert np.all(np.abs(est.mean - exact) <= Z * est.stderr)
    scores = (lambda a: (a - mu) / sigma**2, lambda a: (a - mu) ** 2 / sigma**3 - 1 / sigma)
    dist = stats.norm(mu, sigma)
    for i in range(2):
        for j in range(2):
            ref = dist.expect(lambda a, i=i, j=j: scores[i](a) * scores[j](a))
            assert exact[i, j] == pytest.approx(ref, rel=1e-6, abs=1e-6 * exact.max())


@pytest.mark.parametrize(
    ("alpha", "beta", "seed"), [(2.0, 2.0, 0), (0.7, 3.0, 1), (10.0, 20.0, 2), (1.5, 6.0, 3)]
)
def test_fisher_beta_analytic_vs_monte_carlo_and_quadrature(alpha, beta, seed):
    exact = A.fisher_beta(alpha, beta)
    est = A.fisher_beta_mc(alpha, beta, n_samples=20_000, seed=seed)
    assert np.all(est.stderr < 0.05 * np.abs(exact).max())
    assert np.all(np.abs(est.mean - exact) <= Z * est.stderr)
    psi = special.digamma
    scores = (
        lambda x: np.log(x) + psi(alpha + beta) - psi(alpha),
        lambda x: np.log1p(-x) + psi(alpha + beta) - psi(beta),
    )
    dist = stats.beta(alpha, beta)
    for i in range(2):
        for j in range(2):
            ref = dist.expect(lambda x, i=i, j=j: scores[i](x) * scores[j](x))
            assert exact[i, j] == pytest.approx(ref, rel=1e-6)


def test_fisher_shrinks_for_the_beta_and_grows_for_the_normal_as_policies_sharpen():
    """§3.3.1: the Normal's Fisher information ∝ 1/σ² blows up as σ → 0, the Beta's goes to 0."""
    normal = [A.fisher_normal(0.0, s)[0, 0] for s in (1.0, 0.3, 0.1, 0.03)]
    assert np.all(np.diff(normal) > 0)
    beta = np.array([A.fisher_beta(k, k) for k in (1.0, 2.0, 5.0, 10.0, 50.0, 200.0)])
    assert np.all(np.diff(np.abs(beta).reshape(len(beta), -1), axis=0) < 0)
    assert np.abs(beta[-1]).max() < 3e-3


# -- (c) Figure 3.3 ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def loglik() -> dict[str, np.ndarray]:
    return A.beta_loglik_curves(
        true_alphas=(2, 5, 10, 20), alphas=np.linspace(0.05, 25, 500), n_samples=20_000, seed=3
    )


def test_loglik_peaks_at_the_sampling_parameter(loglik):
    k0, n = loglik["true_alpha"], 20_000
    se = 1 / np.sqrt(n * A.diagonal_curvature(k0))  # asymptotic s.e. of the maximum-likelihood k
    assert np.all(np.abs(loglik["argmax"] - k0) <= Z * se)
    grid = loglik["alpha"]
    grid_argmax = grid[np.argmax(loglik["loglik"], axis=1)]
    assert np.all(np.abs(grid_argmax - loglik["argmax"]) <= grid[1] - grid[0])


def test_loglik_curves_are_concave_and_flatten_as_the_beta_sharpens(loglik):
    grid, curves, k0 = loglik["alpha"], loglik["loglik"], loglik["true_alpha"]
    step = grid[1] - grid[0]
    second = np.diff(curves, n=2, axis=1) / step**2
    assert np.all(second < 0)
    # The curvature at k0 is data-independent: ψ₁(k) − ψ₁(k + ½) (duplication formula).
    exact = special.polygamma(1, k0) - special.polygamma(1, k0 + 0.5)
    np.testing.assert_allclose(loglik["curvature"], exact, rtol=1e-12)
    idx = np.searchsorted(grid, k0)
    at_k0 = -second[np.arange(len(k0)), idx - 1]  # centred on grid[idx]
    np.testing.assert_allclose(at_k0, A.diagonal_curvature(grid[idx]), rtol=1e-3)
    assert np.all(np.diff(loglik["curvature"]) < 0)
    assert loglik["curvature"][-1] == pytest.approx(1 / (2 * 20.0**2), rel=0.05)
    # Flatter: the drop from the peak over a fixed ±2 in α = β shrinks as k0 grows.
    drops = [
        curve.max() - np.interp([m - 2, m + 2], grid, curve).max()
        for curve, m in zip(curves, loglik["argmax"], strict=True)
    ]
    assert np.all(np.diff(drops) < 0)


# -- figures and CLI ------------------------------------------------------------------------------
def test_cli_writes_both_figures_and_prints_the_tables(tmp_path, capsys):
    """main() calls plot_bias and plot_loglik (one test, as each figure takes seconds to render)."""
    out = tmp_path / "figs"
    assert A.main([str(out), "--samples", "4000", "--fisher-samples", "2000"]) == 0
    for name in ("fig3_1_bias.png", "fig3_3_loglik.png"):
        png = out / name
        assert png.stat().st_size > 1000
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "approach2" in text and "bias appr.2" in text and "Fisher" in text
    assert "-0.44454" in text  # approach 2's bias at σ = 0.3, by quadrature (seed-independent)
