"""The analysis of thesis chapter 3 and appendix A, computed exactly and by Monte Carlo.

* **Figure 3.1 / §3.2 (boundary bias).** :func:`boundary_bias` gives, over a grid of σ, the expected
  policy gradient with respect to the mean of a Gaussian policy whose actions are clipped to
  ``[low, high]`` (approach 1 and approach 2 of §3.2, plus the censored likelihood for contrast),
  and of the Beta policy of §3.3 with the same mean and variance; each by quadrature and by a
  seeded Monte Carlo estimate with its standard error, next to the true gradient. :func:`plot_bias`
  draws it.
* **Appendix A (Fisher information).** :func:`fisher_normal` (Eq. D2) and :func:`fisher_beta`
  (the trigamma matrix of A.2), and their Monte Carlo estimates :func:`fisher_normal_mc` and
  :func:`fisher_beta_mc` (the mean outer product of the score, Eq. 3.4, with autograd scores from
  ``torch.distributions``).
* **Figure 3.3 (Beta log-likelihood).** :func:`beta_loglik_curves` and :func:`plot_loglik`.

``python -m beta_rl.analysis [OUTDIR]`` writes ``fig3_1_bias.png`` and ``fig3_3_loglik.png`` into
OUTDIR (default ``docs/``) and prints the numbers.

What the mathematics gives for §3.2 (each is checked in ``tests/test_analysis.py``). Write J(μ) =
E_{a~N(μ,σ)}[r(clip(a))], the objective the agent actually gets, and z_l = (low − μ)/σ,
z_h = (high − μ)/σ:

* Approach 1 (log-density of the unclipped action) is an *unbiased* estimator of ∂J/∂μ: the score
  function estimator is unbiased for E[f(a)] for any integrable f, here f = r∘clip. The bias the
  thesis derives for g'_q is measured against the gradient of E_{a~N}[r̃(a)], where r̃ is the reward
  extended beyond the bounds (Figure 3.1's "over-estimation of rewards outside the boundary"): its
  two tail integrals are :func:`boundary_bias`'s ``bias_thesis``, positive in the example (μ near
  the upper bound, r̃ falling beyond it: clipping pads the reward there and pushes μ towards it).
* Approach 2 (Gaussian log-density of the clipped action) is biased against J for any σ:
  bias = −r(high)·E[(X − z_h)⁺]/σ + r(low)·E[(z_l − X)⁺]/σ with X ~ N(0, 1), negative in the
  example (r ≥ 0, largest at the upper bound: it pulls μ back into the interior), and changed by
  a constant added to the reward (the baseline no longer integrates to zero, as §3.2 remarks).
* The censored likelihood (point masses Φ(z_l), 1 − Φ(z_h) at the bounds) is the exact law of the
  clipped action, so its score function estimator is unbiased (Fujita & Maeda, "Clipped Action
  Policy Gradient", ICML 2018).
* The Beta policy has no mass outside the bounds and is unbiased against its own objective.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend
from scipy import integrate, optimize, special, stats

__all__ = [
    "BoundarySetup",
    "FisherEstimate",
    "beta_gradient_fd",
    "beta_gradient_mc",
    "beta_gradient_quad",
    "beta_loglik_curves",
    "beta_objective_quad",
    "beta_score_mean",
    "beta_shape_from_moments",
    "boundary_bias",
    "diagonal_curvature",
    "fisher_beta",
    "fisher_beta_mc",
    "fisher_normal",
    "fisher_normal_mc",
    "gaussian_gradients_mc",
    "gaussian_gradients_quad",
    "gaussian_objective",
    "main",
    "plot_bias",
    "plot_loglik",
]

#: The Gaussian estimators of :func:`gaussian_gradients_quad`, in table order.
GAUSSIAN_KEYS = ("true", "approach1", "approach2", "censored", "extended")
_QUAD = dict(epsabs=1e-13, epsrel=1e-11, limit=200)


# ------------------------------------------------------------------------------------------------
# (a) §3.2, Figure 3.1: the bias due to the boundary effect
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BoundarySetup:
    """The one-dimensional example of §3.2 and Figure 3.1.

    The action space is ``[low, high]`` (§3.2 takes [−h, h] without loss of generality). The thesis
    fixes no reward for Figure 3.1, only that it "peaks (assuming a single mode) at a good action
    close to the boundary"; the choice here is a Gaussian bump

        r̃(a) = offset + exp(−(a − center)² / (2·width²)),

    defined on the whole real line (the extension r̃ that Figure 3.1 contrasts with the padded
    reward), while the environment pays r(a) = r̃(clip(a, low, high)). The defaults, for [−1, 1],
    put the peak at ``center = 0.9·high``, give it ``width = 0.2`` (a tenth of the interval) and
    fix the policy mean at ``mu = 0.8``, a distance 0.2 from the bound.

    Attributes:
        low: lower action bound.
        high: upper action bound.
        mu: the policy's mean μ (the Gaussian's location, the Beta's mean), in action units.
        center: the reward's peak.
        width: the reward's width (standard deviation of the bump).
        offset: a constant added to the reward; only approach 2 depends on it.
    """

    low: float = -1.0
    high: float = 1.0
    mu: float = 0.8
    center: float = 0.9
    width: float = 0.2
    offset: float = 0.0

    def __post_init__(self) -> None:
        if not self.low < self.mu < self.high:
            raise ValueError(f"need low < mu < high; got {self.low}, {self.mu}, {self.high}")
        if self.width <= 0:
            raise ValueError(f"width={self.width}: must be positive")

    @classmethod
    def for_interval(cls, low: float, high: float, **kwargs: float) -> BoundarySetup:
        """The default example mapped affinely from [−1, 1] to ``[low, high]`` (§3.2's scaling)."""
        mid, half = (low + high) / 2, (high - low) / 2
        base = dict(mu=mid + 0.8 * half, center=mid + 0.9 * half, width=0.2 * half)
        return cls(low=low, high=high, **{**base, **kwargs})

    def reward_extended(self, a: np.ndarray | float) -> np.ndarray:
        """r̃(a): the bump on the whole real line (no clipping)."""
        a = np.asarray(a, dtype=float)
        return self.offset + np.exp(-0.5 * ((a - self.center) / self.width) ** 2)

    def reward(self, a: np.ndarray | float) -> np.ndarray:
        """r(a) = r̃(clip(a)): what the environment pays (replicated padding beyond the bounds)."""
        return self.reward_extended(np.clip(a, self.low, self.high))

    def reward_slope(self, a: np.ndarray | float) -> np.ndarray:
        """dr̃/da (the slope of the bump; r itself has slope 0 outside the bounds)."""
        a = np.asarray(a, dtype=float)
        u = (a - self.center) / self.width
        return -u / self.width * np.exp(-0.5 * u**2)


def _quad(f: Callable[[float], float], a: float, b: float, **kwargs: object) -> float:
    return float(integrate.quad(f, a, b, **{**_QUAD, **kwargs})[0])


def _quad_gaussian(f: Callable[[float], float], lo: float, hi: float, mu: float) -> float:
    """∫ f over [lo, hi] (either end may be infinite), split at μ where μ is inside."""
    if np.isfinite(lo) and np.isfinite(hi):
        return _quad(f, lo, hi, points=[mu] if lo < mu < hi else None)
    return _quad(f, lo, hi)


def _scalar_functions(
    setup: BoundarySetup, mu: float, sigma: float
) -> tuple[Callable[[float], float], Callable[[float], float], Callable[[float], float]]:
    """Plain-float r̃, r̃' and the N(μ, σ) density, for fast quadrature integrands."""
    c, w, off = setup.center, setup.width, setup.offset
    norm_const = 1.0 / (sigma * math.sqrt(2 * math.pi))

    def r_ext(a: float) -> float:
        return off + math.exp(-0.5 * ((a - c) / w) ** 2)

    def r_slope(a: float) -> float:
        u = (a - c) / w
        return -u / w * math.exp(-0.5 * u * u)

    def pdf(a: float) -> float:
        return norm_const * math.exp(-0.5 * ((a - mu) / sigma) ** 2)

    return r_ext, r_slope, pdf


def gaussian_objective(setup: BoundarySetup, sigma: float, mu: float | None = None) -> float:
    """J(μ) = E_{a~N(μ,σ)}[r(clip(a))], the objective of §3.2 (inner expectation of Eq. 2.2).

    Quadrature over the interior plus the two atoms of the clipped action.

    Args:
        setup: the example.
        sigma: the Gaussian's standard deviation σ.
        mu: the Gaussian's mean (defaults to ``setup.mu``).

    Returns:
        J(μ).
    """
    mu = setup.mu if mu is None else mu
    r_ext, _, pdf = _scalar_functions(setup, mu, sigma)
    interior = _quad_gaussian(lambda a: r_ext(a) * pdf(a), setup.low, setup.high, mu)
    return (
        interior
        + r_ext(setup.low) * stats.norm.cdf(setup.low, mu, sigma)
        + r_ext(setup.high) * stats.norm.sf(setup.high, mu, sigma)
    )


def gaussian_gradients_quad(setup: BoundarySetup, sigma: float) -> dict[str, float]:
    """Expected policy gradients ∂/∂μ of the §3.2 Gaussian estimators, by quadrature.

    With N the density of Eq. 3.1, s(a) = ∂_μ log N(a; μ, σ) = (a − μ)/σ² (§3.1) and
    a' = clip(a, low, high):

    * ``true``: ∂J/∂μ with J = E[r(clip(a))]; computed pathwise, ∫_low^high r̃'(a) N(a) da
      (r∘clip is Lipschitz, so the derivative passes under the expectation).
    * ``approach1``: E[r(a') s(a)], the estimator g'_q of §3.2 (unclipped action in log π).
    * ``approach2``: E[r(a') s(a')], the estimator g''_q of §3.2: the *Gaussian density* of Eq. 3.1
      evaluated at the clipped action, as the thesis writes log π_θ(a'|s) and as
      :class:`beta_rl.distributions.BoundedNormal` with ``clip="action"`` implements it. Only for
      this density does E[∇ log π(a') V] fail to vanish, which §3.2 remarks on.
    * ``censored``: E[r(a') ∂_μ log p(a')] with p the law of a' (density N inside, point masses
      Φ(z_l) at low and 1 − Φ(z_h) at high): the correct likelihood of the clipped action.
    * ``extended``: ∂/∂μ E_{a~N}[r̃(a)], the gradient if the reward were defined beyond the bounds;
      the reference of the thesis's bias formula for g'_q.

    Args:
        setup: the example.
        sigma: the Gaussian's standard deviation σ.

    Returns:
        A dict keyed by :data:`GAUSSIAN_KEYS`.
    """
    mu, lo, hi = setup.mu, setup.low, setup.high
    r_ext, r_slope, pdf = _scalar_functions(setup, mu, sigma)
    r_lo, r_hi = r_ext(lo), r_ext(hi)

    def score(a: float) -> float:
        return (a - mu) / sigma**2

    interior = _quad_gaussian(lambda a: r_ext(a) * score(a) * pdf(a), lo, hi, mu)
    mass_lo, mass_hi = stats.norm.cdf(lo, mu, sigma), stats.norm.sf(hi, mu, sigma)
    z_lo, z_hi = (lo - mu) / sigma, (hi - mu) / sigma
    # ∂_μ log Φ(z_l) and ∂_μ log(1 − Φ(z_h)), in log space so that tiny masses stay finite.
    atom_score_lo = -np.exp(stats.norm.logpdf(z_lo) - stats.norm.logcdf(z_lo)) / sigma
    atom_score_hi = np.exp(stats.norm.logpdf(z_hi) - stats.norm.logsf(z_hi)) / sigma
    return {
        "true": _quad_gaussian(lambda a: r_slope(a) * pdf(a), lo, hi, mu),
        "approach1": interior
        + r_lo * _quad(lambda a: score(a) * pdf(a), -np.inf, lo)
        + r_hi * _quad(lambda a: score(a) * pdf(a), hi, np.inf),
        "approach2": interior + r_lo * score(lo) * mass_lo + r_hi * score(hi) * mass_hi,
        "censored": interior + r_lo * atom_score_lo * mass_lo + r_hi * atom_score_hi * mass_hi,
        "extended": sum(
            _quad_gaussian(lambda a: r_ext(a) * score(a) * pdf(a), a, b, mu)
            for a, b in ((-np.inf, lo), (lo, hi), (hi, np.inf))
        ),
    }


def gaussian_gradients_mc(
    setup: BoundarySetup, sigma: float, n_samples: int, rng: np.random.Generator
) -> dict[str, tuple[float, float]]:
    """Monte Carlo estimates of :func:`gaussian_gradients_quad`'s expectations (Eq. 2.5).

    One set of draws a = μ + σξ serves every estimator (common random numbers); ``true`` is the
    pathwise estimator r̃'(a)·1{low < a < high}.

    Args:
        setup: the example.
        sigma: the Gaussian's standard deviation σ.
        n_samples: number of draws.
        rng: the random generator.

    Returns:
        ``{key: (mean, standard error)}`` for each key of :data:`GAUSSIAN_KEYS`.
    """
    mu, lo, hi = setup.mu, setup.low, setup.high
    a = mu + sigma * rng.standard_normal(n_samples)
    clipped = np.clip(a, lo, hi)
    r = setup.reward(a)
    score = (a - mu) / sigma**2
    z_lo, z_hi = (lo - mu) / sigma, (hi - mu) / sigma
    atom_lo = -np.exp(stats.norm.logpdf(z_lo) - stats.norm.logcdf(z_lo)) / sigma
    atom_hi = np.exp(stats.norm.logpdf(z_hi) - stats.norm.logsf(z_hi)) / sigma
    censored_score = np.where(a <= lo, atom_lo, np.where(a >= hi, atom_hi, score))
    samples = {
        "true": setup.reward_slope(a) * ((a > lo) & (a < hi)),
        "approach1": r * score,
        "approach2": r * (clipped - mu) / sigma**2,
        "censored": r * censored_score,
        "extended": setup.reward_extended(a) * score,
    }
    return {k: _mean_se(v) for k, v in samples.items()}


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(x.size))


def beta_shape_from_moments(
    mean: float, std: float, low: float = -1.0, high: float = 1.0
) -> tuple[float, float]:
    """α, β of the Beta policy π(a) = f((a − low)/(high − low); α, β) (§3.3) with this mean and std.

    With m = (mean − low)/(high − low), v = (std/(high − low))² and κ = m(1 − m)/v − 1:
    α = mκ, β = (1 − m)κ.

    Args:
        mean: mean of the action, inside ``(low, high)``.
        std: standard deviation of the action.
        low: lower action bound.
        high: upper action bound.

    Returns:
        ``(alpha, beta)``.

    Raises:
        ValueError: if no Beta on the interval has these moments (v ≥ m(1 − m)).
    """
    width = high - low
    m, v = (mean - low) / width, (std / width) ** 2
    if not 0 < m < 1 or not 0 < v < m * (1 - m):
        raise ValueError(
            f"no Beta on [{low}, {high}] has mean {mean} and std {std} "
            f"(need std < {width * np.sqrt(max(m * (1 - m), 0.0)):.4g})"
        )
    kappa = m * (1 - m) / v - 1
    return m * kappa, (1 - m) * kappa


def _beta_score_coefficients(
    mean: float, std: float, low: float, high: float
) -> tuple[float, float, float]:
    """(c_x, c_1mx, c_0) with ∂ log π/∂μ = c_x log x + c_1mx log(1 − x) + c_0 (see
    :func:`beta_score_mean`)."""
    width = high - low
    alpha, beta = beta_shape_from_moments(mean, std, low, high)
    kappa = alpha + beta
    m, v = alpha / kappa, (std / width) ** 2
    d_alpha = (kappa + m * (1 - 2 * m) / v) / width
    d_beta = (-kappa + (1 - m) * (1 - 2 * m) / v) / width
    psi_k = special.digamma(kappa)
    c_0 = d_alpha * (psi_k - special.digamma(alpha)) + d_beta * (psi_k - special.digamma(beta))
    return float(d_alpha), float(d_beta), float(c_0)


def beta_score_mean(
    log_x: np.ndarray, log_1mx: np.ndarray, mean: float, std: float, low: float, high: float
) -> np.ndarray:
    """∂ log π(a)/∂μ for the Beta policy reparameterized by its mean μ at fixed std σ (§3.3, A.2).

    Chain rule through :func:`beta_shape_from_moments`: with the A.2 scores
    ∂_α log f = log x + ψ(α + β) − ψ(α) and ∂_β log f = log(1 − x) + ψ(α + β) − ψ(β),
    κ = α + β, dα/dm = κ + m(1 − 2m)/v, dβ/dm = −κ + (1 − m)(1 − 2m)/v and dm/dμ = 1/(high − low).
    The Jacobian 1/(high − low) of the affine map does not depend on μ.

    Args:
        log_x: log x of the unit-interval action x = (a − low)/(high − low).
        log_1mx: log(1 − x) (passed separately so that x near 1 keeps its precision).
        mean: μ.
        std: σ.
        low: lower action bound.
        high: upper action bound.

    Returns:
        The score, shaped like ``log_x``.
    """
    c_x, c_1mx, c_0 = _beta_score_coefficients(mean, std, low, high)
    return c_x * np.asarray(log_x) + c_1mx * np.asarray(log_1mx) + c_0


def _beta_side(
    h: Callable[[float, float], float], p: float, q: float, t_end: float, log_b: float
) -> float:
    """∫₀^t_end h(log t, log(1 − t)) t^{p−1}(1 − t)^{q−1} dt / B, the near-end part of a Beta
    expectation. For p < 1 the substitution t = u^{1/p} removes the algebraic singularity at 0
    (t^{p−1} dt = du/p) and keeps log t exact even where t underflows."""
    if p >= 1:

        def f(t: float) -> float:
            lt, l1t = math.log(t), math.log1p(-t)
            return h(lt, l1t) * math.exp((p - 1) * lt + (q - 1) * l1t - log_b)

        return _quad(f, 0.0, t_end)

    def g(u: float) -> float:
        lt = math.log(u) / p
        l1t = math.log1p(-math.exp(lt))
        return h(lt, l1t) * math.exp((q - 1) * l1t - log_b) / p

    return _quad(g, 0.0, t_end**p)


def _beta_expect(h: Callable[[float, float], float], alpha: float, beta: float) -> float:
    """E[h(log x, log(1 − x))] for x ~ Beta(α, β) by quadrature, split at the mean: x near 0 and
    y = 1 − x near 1 are each integrated in their own variable, so both ends keep full precision
    (for β ≪ 1 most of the mass lies closer to 1 than a double can resolve in x)."""
    m, log_b = alpha / (alpha + beta), float(special.betaln(alpha, beta))
    left = _beta_side(h, alpha, beta, m, log_b)
    right = _beta_side(lambda ly, l1y: h(l1y, ly), beta, alpha, 1 - m, log_b)
    return left + right


def _unit_reward(setup: BoundarySetup) -> Callable[[float, float], float]:
    """r(a) as a function of (log x, log(1 − x)), a = low + (high − low) x."""
    r_ext, _, _ = _scalar_functions(setup, setup.mu, 1.0)
    lo, hi = setup.low, setup.high

    def r(log_x: float, log_1mx: float) -> float:
        if log_x < log_1mx:  # x < 1/2: measure from low
            return r_ext(lo + (hi - lo) * math.exp(log_x))
        return r_ext(hi - (hi - lo) * math.exp(log_1mx))

    return r


def beta_objective_quad(setup: BoundarySetup, sigma: float, mu: float | None = None) -> float:
    """J_Beta(μ) = E_{a~π}[r(a)] for the Beta policy with mean μ and std σ, by quadrature.

    Args:
        setup: the example.
        sigma: the policy's standard deviation (matched to the Gaussian's σ).
        mu: the policy's mean (defaults to ``setup.mu``).

    Returns:
        J_Beta(μ).
    """
    mu = setup.mu if mu is None else mu
    alpha, beta = beta_shape_from_moments(mu, sigma, setup.low, setup.high)
    return _beta_expect(_unit_reward(setup), alpha, beta)


def beta_gradient_quad(setup: BoundarySetup, sigma: float) -> float:
    """E_{a~π}[r(a) ∂_μ log π(a)] for the Beta policy (Eq. 2.4 with the score of
    :func:`beta_score_mean`), by quadrature.

    Args:
        setup: the example.
        sigma: the policy's standard deviation.

    Returns:
        The expected score-function gradient with respect to the mean.
    """
    alpha, beta = beta_shape_from_moments(setup.mu, sigma, setup.low, setup.high)
    c_x, c_1mx, c_0 = _beta_score_coefficients(setup.mu, sigma, setup.low, setup.high)
    r = _unit_reward(setup)
    return _beta_expect(lambda lx, l1x: r(lx, l1x) * (c_x * lx + c_1mx * l1x + c_0), alpha, beta)


def beta_gradient_fd(setup: BoundarySetup, sigma: float, step: float | None = None) -> float:
    """The Beta policy's true gradient ∂J_Beta/∂μ, by finite differences of
    :func:`beta_objective_quad` (central, with one Richardson step: error O(step⁴)).

    Args:
        setup: the example.
        sigma: the policy's standard deviation (held fixed).
        step: the difference step (default 10⁻³ of the interval width).

    Returns:
        ∂J_Beta/∂μ.
    """
    h = 1e-3 * (setup.high - setup.low) if step is None else step

    def central(d: float) -> float:
        return (
            beta_objective_quad(setup, sigma, setup.mu + d)
            - beta_objective_quad(setup, sigma, setup.mu - d)
        ) / (2 * d)

    return (4 * central(h / 2) - central(h)) / 3


def _log_gamma_variates(shape: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """log G for G ~ Gamma(shape), without underflow for small shapes (G = G'·U^{1/shape} with
    G' ~ Gamma(shape + 1), U ~ U(0, 1))."""
    return np.log(rng.standard_gamma(shape + 1.0, n)) + np.log(rng.uniform(size=n)) / shape


def _beta_log_variates(
    alpha: float, beta: float, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(log x, log(1 − x)) for x ~ Beta(α, β), through two Gamma variates."""
    g1, g2 = _log_gamma_variates(alpha, n, rng), _log_gamma_variates(beta, n, rng)
    total = np.logaddexp(g1, g2)
    return g1 - total, g2 - total


def beta_gradient_mc(
    setup: BoundarySetup, sigma: float, n_samples: int, rng: np.random.Generator
) -> tuple[float, float]:
    """Monte Carlo estimate of :func:`beta_gradient_quad` (Eq. 2.5).

    Args:
        setup: the example.
        sigma: the policy's standard deviation.
        n_samples: number of draws.
        rng: the random generator.

    Returns:
        ``(mean, standard error)``.
    """
    lo, hi = setup.low, setup.high
    alpha, beta = beta_shape_from_moments(setup.mu, sigma, lo, hi)
    log_x, log_1mx = _beta_log_variates(alpha, beta, n_samples, rng)
    a = lo + (hi - lo) * np.exp(log_x)
    return _mean_se(setup.reward(a) * beta_score_mean(log_x, log_1mx, setup.mu, sigma, lo, hi))


def boundary_bias(
    sigmas: Sequence[float] | np.ndarray | None = None,
    setup: BoundarySetup | None = None,
    n_samples: int = 200_000,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Figure 3.1's bias (§3.2) as σ grows: policy gradients w.r.t. the mean, exact and sampled.

    For each σ: the Gaussian estimators of :func:`gaussian_gradients_quad` (keys ``true``,
    ``approach1``, ``approach2``, ``censored``, ``extended``) and the Beta policy with the same
    mean and variance (``beta``: its score-function gradient; ``beta_true``: ∂J_Beta/∂μ by finite
    differences of its objective). Each estimator ``k`` has ``k_quad`` (quadrature) and, except
    ``beta_true``, ``k_mc`` and ``k_se`` (Monte Carlo mean and standard error). Biases, by
    quadrature, against the objective each policy actually gets:

    * ``bias_approach1``, ``bias_approach2``, ``bias_censored``: estimator − ``true_quad``;
    * ``bias_beta``: ``beta_quad`` − ``beta_true_quad``;
    * ``bias_thesis``: ``approach1_quad`` − ``extended_quad``, the bias of g'_q as §3.2 writes it
      (two tail integrals of π ∇log π [Q(±h) − Q(a)]); ``bias_thesis_approach2`` the same for g''_q.

    Beta entries are NaN where no Beta has the σ (σ ≥ (high − low)·√(m(1 − m))). ``beta_alpha``,
    ``beta_beta`` hold its shape parameters; in the default example β < 1 from σ ≈ 0.18 on, outside
    the α, β > 1 regime of §3.3 (the score-function gradient is still unbiased there).

    Args:
        sigmas: the σ grid (default 0.05, 0.10, …, 0.50 in units of the half-width).
        setup: the example (default :class:`BoundarySetup`).
        n_samples: Monte Carlo draws per σ and policy.
        seed: seed of the ``numpy.random.Generator``.

    Returns:
        A dict of arrays, one entry per σ, plus ``sigma``.
    """
    setup = BoundarySetup() if setup is None else setup
    half = (setup.high - setup.low) / 2
    sig = np.linspace(0.05, 0.5, 10) * half if sigmas is None else np.asarray(sigmas, float)
    rng = np.random.default_rng(seed)
    keys = [f"{k}_{s}" for k in (*GAUSSIAN_KEYS, "beta") for s in ("quad", "mc", "se")]
    out = {
        k: np.full(sig.size, np.nan) for k in [*keys, "beta_true_quad", "beta_alpha", "beta_beta"]
    }
    for i, s in enumerate(sig):
        for k, v in gaussian_gradients_quad(setup, s).items():
            out[f"{k}_quad"][i] = v
        for k, (m, se) in gaussian_gradients_mc(setup, s, n_samples, rng).items():
            out[f"{k}_mc"][i], out[f"{k}_se"][i] = m, se
        try:
            out["beta_alpha"][i], out["beta_beta"][i] = beta_shape_from_moments(
                setup.mu, s, setup.low, setup.high
            )
        except ValueError:
            continue
        out["beta_quad"][i] = beta_gradient_quad(setup, s)
        out["beta_true_quad"][i] = beta_gradient_fd(setup, s)
        out["beta_mc"][i], out["beta_se"][i] = beta_gradient_mc(setup, s, n_samples, rng)
    for k in ("approach1", "approach2", "censored"):
        out[f"bias_{k}"] = out[f"{k}_quad"] - out["true_quad"]
    out["bias_beta"] = out["beta_quad"] - out["beta_true_quad"]
    out["bias_thesis"] = out["approach1_quad"] - out["extended_quad"]
    out["bias_thesis_approach2"] = out["approach2_quad"] - out["extended_quad"]
    out["sigma"] = sig
    return out


def plot_bias(
    path: str | Path,
    result: dict[str, np.ndarray] | None = None,
    setup: BoundarySetup | None = None,
    sigma_shown: float = 0.15,
) -> Path:
    """Write the Figure 3.1 analysis as a PNG: the setting, the gradients and their biases vs σ.

    Left: r̃ (dashed) against the padded reward r(clip(a)) the environment pays, the Gaussian
    N(μ, σ) and the Beta policy of the same mean and std (σ = ``sigma_shown``). Middle: expected
    gradients w.r.t. μ by quadrature (lines) and Monte Carlo (markers, ±2 standard errors). Right:
    biases against each policy's own objective, and the thesis's g'_q bias (against r̃).

    Args:
        path: the PNG to write.
        result: output of :func:`boundary_bias` (computed with ``setup`` if omitted).
        setup: the example (default :class:`BoundarySetup`).
        sigma_shown: the σ of the policies drawn in the left panel.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    setup = BoundarySetup() if setup is None else setup
    res = boundary_bias(setup=setup) if result is None else result
    fig = Figure(figsize=(16, 4.6), dpi=110)
    ax0, ax1, ax2 = fig.subplots(1, 3)

    lo, hi, half = setup.low, setup.high, (setup.high - setup.low) / 2
    a = np.linspace(lo - half, hi + half, 801)
    ax0.plot(a, setup.reward_extended(a), "k--", lw=1, label="r̃(a): reward beyond the bounds")
    ax0.plot(a, setup.reward(a), "k", lw=2, label="r(clip(a)): what the env pays")
    over = a > hi
    ax0.fill_between(
        a[over], setup.reward_extended(a[over]), setup.reward(a[over]), color="C3", alpha=0.25,
        label="over-estimated by clipping",
    )  # fmt: skip
    pdf = stats.norm.pdf(a, setup.mu, sigma_shown)
    ax0.plot(a, pdf / pdf.max(), "C0", label=f"N(μ={setup.mu:g}, σ={sigma_shown:g}) (scaled)")
    try:
        alpha, beta = beta_shape_from_moments(setup.mu, sigma_shown, lo, hi)
        x = np.linspace(lo, hi, 801)[1:-1]
        bpdf = stats.beta.pdf((x - lo) / (hi - lo), alpha, beta)
        ax0.plot(x, bpdf / bpdf.max(), "C2", label="Beta, same μ, σ (scaled)")
    except ValueError:
        pass
    for b in (lo, hi):
        ax0.axvline(b, color="gray", lw=0.8)
    ax0.set_ylim(-0.05, 1.35)
    ax0.set_xlabel("action a")
    ax0.set_title("Fig. 3.1 setting: reward peaked near the bound")
    ax0.legend(fontsize=7, loc="upper left")

    sig = res["sigma"]
    curves = (
        ("true", "true ∂J/∂μ, J = E[r(clip a)]", "k"),
        ("approach1", "approach 1: ∇log N(a) (= true)", "C0"),
        ("approach2", "approach 2: ∇log N(a')", "C3"),
        ("censored", "censored likelihood of a' (= true)", "C1"),
        ("extended", "∂/∂μ E[r̃(a)] (thesis reference)", "C7"),
        ("beta", "Beta: ∇log π(a)", "C2"),
    )
    for k, label, c in curves:
        style = dict(lw=3, alpha=0.35) if k == "true" else dict(lw=1.3)
        ax1.plot(sig, res[f"{k}_quad"], color=c, label=label, **style)
        ax1.errorbar(sig, res[f"{k}_mc"], 2 * res[f"{k}_se"], fmt="o", ms=3, color=c, capsize=2)
    ax1.plot(sig, res["beta_true_quad"], "C2:", lw=2, label="Beta: true ∂J_Beta/∂μ")
    ax1.set_xlabel("σ")
    ax1.set_ylabel("E[gradient w.r.t. μ]")
    ax1.set_title(f"Policy gradient at μ = {setup.mu:g} (lines: quad, dots: MC ± 2 SE)")
    ax1.legend(fontsize=7)

    biases = (
        ("bias_approach2", "approach 2 − true", "C3"),
        ("bias_approach1", "approach 1 − true (= 0)", "C0"),
        ("bias_censored", "censored − true (= 0)", "C1"),
        ("bias_beta", "Beta − true Beta gradient (= 0)", "C2"),
        ("bias_thesis", "approach 1 − ∂E[r̃] (the §3.2 formula)", "C7"),
        ("bias_thesis_approach2", "approach 2 − ∂E[r̃]", "C5"),
    )
    for key, label, c in biases:
        ax2.plot(sig, res[key], color=c, label=label, marker=".")
    beta_lt_1 = res["beta_beta"] < 1
    if beta_lt_1.any():
        ax2.axvspan(
            sig[beta_lt_1].min(), sig.max(), color="C2", alpha=0.07, label="Beta with β < 1"
        )
    ax2.axhline(0, color="gray", lw=0.8)
    ax2.set_xlabel("σ")
    ax2.set_ylabel("bias of the expected gradient")
    ax2.set_title(f"Bias vs σ, by quadrature (μ is {hi - setup.mu:g} from the bound)")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path


# ------------------------------------------------------------------------------------------------
# (b) Appendix A: Fisher information
# ------------------------------------------------------------------------------------------------
class FisherEstimate(NamedTuple):
    """A Monte Carlo Fisher matrix: the mean outer product of the score and its standard error."""

    mean: np.ndarray
    stderr: np.ndarray


def fisher_normal(mu: float, sigma: float) -> np.ndarray:
    """Fisher information of N(μ, σ) w.r.t. (μ, σ): diag(1/σ², 2/σ²) (appendix A.1, Eq. D2).

    Args:
        mu: the mean (the matrix does not depend on it).
        sigma: the standard deviation.

    Returns:
        The 2×2 matrix.
    """
    del mu
    return np.diag([1.0 / sigma**2, 2.0 / sigma**2])


def fisher_beta(alpha: float, beta: float) -> np.ndarray:
    """Fisher information of Beta(α, β) w.r.t. (α, β) (appendix A.2):
    [[ψ₁(α) − ψ₁(α+β), −ψ₁(α+β)], [−ψ₁(α+β), ψ₁(β) − ψ₁(α+β)]], ψ₁ the trigamma function.

    Args:
        alpha: α > 0.
        beta: β > 0.

    Returns:
        The 2×2 matrix.
    """
    t_ab = special.polygamma(1, alpha + beta)
    return np.array(
        [
            [special.polygamma(1, alpha) - t_ab, -t_ab],
            [-t_ab, special.polygamma(1, beta) - t_ab],
        ]
    )


def _fisher_from_scores(scores: torch.Tensor) -> FisherEstimate:
    s = scores.detach().numpy()
    products = s[:, :, None] * s[:, None, :]
    return FisherEstimate(products.mean(0), products.std(0, ddof=1) / np.sqrt(len(s)))


def _per_sample_scores(
    make: Callable[[torch.Tensor, torch.Tensor], torch.distributions.Distribution],
    params: tuple[float, float],
    x: np.ndarray,
) -> torch.Tensor:
    """Autograd scores ∇_θ log p(x_i; θ) for every sample: each sample gets its own leaf copy of
    the parameters, so one backward pass gives all the per-sample gradients."""
    p1, p2 = (
        torch.full((len(x),), float(p), dtype=torch.float64, requires_grad=True) for p in params
    )
    make(p1, p2).log_prob(torch.from_numpy(x)).sum().backward()
    return torch.stack([p1.grad, p2.grad], dim=1)


def fisher_normal_mc(
    mu: float, sigma: float, n_samples: int = 100_000, seed: int = 0
) -> FisherEstimate:
    """Monte Carlo Fisher information of N(μ, σ) w.r.t. (μ, σ): E[∇log π ∇log πᵀ] (Eq. 3.4).

    Samples from a seeded ``numpy.random.Generator``; scores by autograd through
    ``torch.distributions.Normal.log_prob``.

    Args:
        mu: the mean.
        sigma: the standard deviation.
        n_samples: number of draws.
        seed: the generator's seed.

    Returns:
        The estimate and its elementwise standard error.
    """
    x = np.random.default_rng(seed).normal(mu, sigma, n_samples)
    return _fisher_from_scores(_per_sample_scores(torch.distributions.Normal, (mu, sigma), x))


def fisher_beta_mc(
    alpha: float, beta: float, n_samples: int = 100_000, seed: int = 0
) -> FisherEstimate:
    """Monte Carlo Fisher information of Beta(α, β) w.r.t. (α, β) (Eq. 3.4, appendix A.2).

    Samples from a seeded ``numpy.random.Generator``; scores by autograd through
    ``torch.distributions.Beta.log_prob``.

    Args:
        alpha: α > 0.
        beta: β > 0.
        n_samples: number of draws.
        seed: the generator's seed.

    Returns:
        The estimate and its elementwise standard error.
    """
    x = np.random.default_rng(seed).beta(alpha, beta, n_samples)
    x = np.clip(x, np.finfo(float).tiny, 1 - np.finfo(float).epsneg)
    return _fisher_from_scores(_per_sample_scores(torch.distributions.Beta, (alpha, beta), x))


# ------------------------------------------------------------------------------------------------
# (c) Figure 3.3: the averaged log-likelihood of Beta samples along α = β
# ------------------------------------------------------------------------------------------------
def diagonal_curvature(k: np.ndarray | float) -> np.ndarray:
    """−d²/dk² of the averaged log-likelihood along α = β = k (Figure 3.3's curves).

    The Beta log-density along the diagonal is log Γ(2k) − 2 log Γ(k) + (k − 1)(log x + log(1 − x)),
    linear in the data, so its second derivative 4ψ₁(2k) − 2ψ₁(k) does not depend on the samples:
    the curvature is 2ψ₁(k) − 4ψ₁(2k) = ψ₁(k) − ψ₁(k + ½) (duplication formula), i.e. the Fisher
    information of A.2 along the direction (1, 1). It is positive (every curve is concave) and
    decays like 1/(2k²): the sharper the Beta, the flatter the curve (§3.3.1).

    Args:
        k: the common value α = β.

    Returns:
        The curvature.
    """
    k = np.asarray(k, dtype=float)
    return 2 * special.polygamma(1, k) - 4 * special.polygamma(1, 2 * k)


def beta_loglik_curves(
    true_alphas: Sequence[float] = tuple(range(2, 21, 2)),
    alphas: np.ndarray | None = None,
    n_samples: int = 10_000,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Figure 3.3: averaged log-likelihood (1/N) Σᵢ log f(xᵢ; α, α) of Beta samples, against α = β.

    For each k₀ in ``true_alphas`` draw N samples xᵢ ~ f(x; k₀, k₀) (Eq. 3.2) and evaluate the
    averaged log-likelihood on a grid of α = β from (nearly) 0 to 20. The caption writes the sum
    Σᵢ; dividing by N only rescales each curve and makes them comparable. The maximum is near k₀
    for large N, and the curves flatten as k₀ grows (see :func:`diagonal_curvature`).

    Args:
        true_alphas: the k₀ = α = β the samples are drawn from, one curve each (the default ten
            curves take matplotlib's ten default colours, blue, orange, …, cyan, as in the thesis).
        alphas: the evaluation grid (default 0.05 to 20, 400 points).
        n_samples: N.
        seed: seed of the ``numpy.random.Generator``.

    Returns:
        ``alpha`` (grid), ``true_alpha``, ``loglik`` (one row per curve), ``argmax`` (the maximizing
        k of each curve, solved exactly from 2ψ(2k) − 2ψ(k) = −mean(log x + log(1 − x))) and
        ``curvature`` (:func:`diagonal_curvature` at each k₀).
    """
    grid = np.linspace(0.05, 20.0, 400) if alphas is None else np.asarray(alphas, dtype=float)
    true = np.asarray(true_alphas, dtype=float)
    rng = np.random.default_rng(seed)
    mean_logs = np.empty(true.size)
    for i, k0 in enumerate(true):
        log_x, log_1mx = _beta_log_variates(k0, k0, n_samples, rng)
        mean_logs[i] = np.mean(log_x + log_1mx)
    const = special.gammaln(2 * grid) - 2 * special.gammaln(grid)
    loglik = const[None, :] + (grid[None, :] - 1) * mean_logs[:, None]

    def slope(k: float, s: float) -> float:
        return 2 * (special.digamma(2 * k) - special.digamma(k)) + s

    # The slope decreases strictly in k (concavity), from +∞ at 0 to 2 log 2 + s < 0 at ∞
    # (x(1 − x) ≤ 1/4, with equality only at x = 1/2).
    argmax = np.array(
        [optimize.brentq(slope, 1e-8, 1e8, args=(s,), xtol=1e-12, rtol=1e-12) for s in mean_logs]
    )
    return {
        "alpha": grid,
        "true_alpha": true,
        "loglik": loglik,
        "argmax": argmax,
        "curvature": diagonal_curvature(true),
    }


def plot_loglik(path: str | Path, result: dict[str, np.ndarray] | None = None) -> Path:
    """Write Figure 3.3 as a PNG: averaged log-likelihood curves, and their curvature at the peak.

    Args:
        path: the PNG to write.
        result: output of :func:`beta_loglik_curves` (computed with defaults if omitted).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    res = beta_loglik_curves() if result is None else result
    fig = Figure(figsize=(13, 4.6), dpi=110)
    ax0, ax1 = fig.subplots(1, 2)
    grid = res["alpha"]
    for i, (k0, curve) in enumerate(zip(res["true_alpha"], res["loglik"], strict=True)):
        c = f"C{i % 10}"
        ax0.plot(grid, curve, color=c, label=f"samples from\nα = β = {k0:g}")
        j = int(np.argmax(curve))
        ax0.plot(grid[j], curve[j], "o", color=c, ms=4)
    ax0.set_ylim(max(np.min(res["loglik"]), -2.0), np.max(res["loglik"]) + 0.1)
    ax0.set_xlabel("α = β")
    ax0.set_ylabel("averaged log-likelihood (1/N) Σ log f(xᵢ; α, α)")
    ax0.set_title("Fig. 3.3: Beta log-likelihood along α = β (dots: maxima)")
    ax0.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))

    k = np.geomspace(0.2, 100, 200)
    ax1.loglog(k, diagonal_curvature(k), "k", label="2ψ₁(k) − 4ψ₁(2k) (Fisher along α = β)")
    ax1.loglog(k, 1 / (2 * k**2), "k:", label="1/(2k²)")
    for i, (k0, cv) in enumerate(zip(res["true_alpha"], res["curvature"], strict=True)):
        ax1.loglog(k0, cv, "o", color=f"C{i % 10}", ms=5)
    ax1.set_xlabel("k = α = β of the samples")
    ax1.set_ylabel("curvature −d²/dk² at the peak")
    ax1.set_title("The sharper the Beta, the flatter the curve")
    ax1.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------
def _bias_table(res: dict[str, np.ndarray]) -> list[str]:
    cols = ("true", "approach1", "approach2", "censored", "extended", "beta")
    head = f"{'sigma':>6} " + " ".join(f"{c:>19}" for c in cols) + f" {'beta_true':>10}"
    lines = [head]
    for i, s in enumerate(res["sigma"]):
        cells = [f"{res[f'{c}_quad'][i]:+.4f} ({res[f'{c}_mc'][i]:+.4f})" for c in cols]
        lines.append(f"{s:6.3f} " + " ".join(f"{c:>19}" for c in cells))
        lines[-1] += f" {res['beta_true_quad'][i]:+10.4f}"
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    """Write ``fig3_1_bias.png`` and ``fig3_3_loglik.png`` into OUTDIR and print the numbers.

    Args:
        argv: command-line arguments (default ``sys.argv[1:]``).

    Returns:
        The exit status, 0.
    """
    parser = argparse.ArgumentParser(
        prog="python -m beta_rl.analysis",
        description="Thesis chapter 3 / appendix A analysis: Figures 3.1 (bias) and 3.3.",
    )
    parser.add_argument("outdir", nargs="?", type=Path, default=Path("docs"))
    parser.add_argument("--samples", type=int, default=200_000, help="Monte Carlo draws per σ")
    parser.add_argument(
        "--fisher-samples", type=int, default=100_000, help="Monte Carlo draws per Fisher matrix"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    args.outdir.mkdir(parents=True, exist_ok=True)

    setup = BoundarySetup()
    res = boundary_bias(setup=setup, n_samples=args.samples, seed=args.seed)
    bias_png = plot_bias(args.outdir / "fig3_1_bias.png", res, setup)
    loglik_png = plot_loglik(args.outdir / "fig3_3_loglik.png", beta_loglik_curves(seed=args.seed))

    print(
        f"§3.2 / Fig. 3.1: d/dμ at μ={setup.mu:g} on [{setup.low:g}, {setup.high:g}], reward "
        f"exp(-(a-{setup.center:g})²/(2·{setup.width:g}²)); quadrature (Monte Carlo, "
        f"n={args.samples})"
    )
    print("\n".join(_bias_table(res)))
    print(f"{'sigma':>6} {'bias appr.2':>12} {'bias thesis':>12} {'bias Beta (FD error)':>21}")
    for i, s in enumerate(res["sigma"]):
        print(
            f"{s:6.3f} {res['bias_approach2'][i]:+12.5f} {res['bias_thesis'][i]:+12.5f} "
            f"{res['bias_beta'][i]:+21.2e}"
        )
    n_f = args.fisher_samples
    print(f"Appendix A: Fisher information, analytic vs Monte Carlo (n={n_f})")
    for mu, sigma in ((0.0, 1.0), (0.8, 0.3)):
        exact, est = fisher_normal(mu, sigma), fisher_normal_mc(mu, sigma, n_f, args.seed).mean
        print(f"  Normal(mu={mu:g}, sigma={sigma:g}): {_fmt(exact)} vs MC {_fmt(est)}")
    for alpha, beta in ((2.0, 2.0), (1.5, 6.0)):
        exact, est = fisher_beta(alpha, beta), fisher_beta_mc(alpha, beta, n_f, args.seed).mean
        print(f"  Beta(alpha={alpha:g}, beta={beta:g}): {_fmt(exact)} vs MC {_fmt(est)}")
    print(f"wrote {bias_png} and {loglik_png}")
    return 0


def _fmt(m: np.ndarray) -> str:
    return "[" + "; ".join(" ".join(f"{v:.4f}" for v in row) for row in m) + "]"


if __name__ == "__main__":
    sys.exit(main())
