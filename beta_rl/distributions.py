"""Policy distributions for bounded continuous actions.

* :class:`ScaledBeta` is the Beta policy of the thesis (§3.3, Eq. 3.2): an independent Beta per
  action dimension, rescaled from ``[0, 1]`` to the action interval ``[low, high]``.
* :class:`BoundedNormal` is the Gaussian policy of §3.1 (Eq. 3.1) for a bounded action space, in
  either of the two ways of clipping that §3.2 analyses (``clip="env"`` or ``clip="action"``).

* :class:`BetaMixture` is a mixture of K such Betas over the whole action vector, the multimodal
  policy that §3.2 points to ("one might need to consider the use of a mixture model") and that
  Chapter 5 names as future work ("mixtures of Beta distributions for multimodal stochastic
  policies").

All have event dimension 1: ``log_prob`` and ``entropy`` sum over the action dimensions (§4: the
action dimensions are assumed independent; in the mixture, within each component). TorchRL has no
scaled Beta or Beta mixture (``torch.distributions.MixtureSameFamily`` has neither bounds, a KL
nor an entropy), and its Gaussians do not implement §3.2's approach 2, so these are written here.

Also here, for every policy distribution of the project: the KL divergence of TorchRL's
``TruncatedNormal`` (exact, in closed form; TorchRL registers none) and :func:`policy_entropy`,
the one entropy that TRPO's and ACER's bonus use (analytic, else a reparameterized estimate).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from types import ModuleType
from typing import TYPE_CHECKING

import torch
from torch import distributions as D
from torch.distributions import constraints

from beta_rl import when_imported
from beta_rl.arguments import CLIP_MODES  # the two clipping approaches of §3.2

if TYPE_CHECKING:
    from torchrl.modules import TruncatedNormal

__all__ = [
    "CLIP_MODES",
    "BetaMixture",
    "BoundedNormal",
    "ScaledBeta",
    "analytic_entropy",
    "policy_entropy",
    "policy_kl",
]

_EMPTY = torch.Size()


def _as_bounds(
    low: torch.Tensor | float, high: torch.Tensor | float, like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cast ``low``/``high`` to ``like``'s dtype and device and check they fit its event shape."""
    low = torch.as_tensor(low, dtype=like.dtype, device=like.device)
    high = torch.as_tensor(high, dtype=like.dtype, device=like.device)
    event = like.shape[-1:]
    for name, bound in (("low", low), ("high", high)):
        if bound.ndim > 1 or (bound.ndim == 1 and bound.shape != event):
            raise ValueError(
                f"{name} has shape {tuple(bound.shape)}; allowed: a scalar or one value per "
                f"action dimension, shape {tuple(event)}"
            )
    # Under torch.compile (PPO's minibatch step) the bounds are the actor's, checked when it was
    # built; a data-dependent branch would split the graph.
    if not torch.compiler.is_compiling() and not bool((high > low).all()):
        raise ValueError(
            f"low={low.tolist()} and high={high.tolist()}: every low must be strictly less than high"
        )
    return low, high


class ScaledBeta(D.Distribution):
    """Independent Beta distributions rescaled to ``[low, high]`` (thesis §3.3).

    π(a|s) = ∏ᵢ f((aᵢ − lowᵢ)/(highᵢ − lowᵢ); αᵢ, βᵢ) / (highᵢ − lowᵢ), with f the Beta density of
    Eq. 3.2. The arguments are exactly the network outputs plus the bounds, as in TorchRL's
    ``TruncatedNormal``, so a ``ProbabilisticActor`` can build it from stored parameters.

    Args:
        concentration1: α, shape ``[..., d]``, positive.
        concentration0: β, same shape as α, positive.
        low: lower action bound: a scalar or shape ``[d]``.
        high: upper action bound: a scalar or shape ``[d]``; strictly above ``low``.
        validate_args: as for ``torch.distributions``.

    Raises:
        ValueError: if α and β differ in shape, or the bounds do not fit or ``low >= high``.
    """

    arg_constraints = {
        "concentration1": constraints.positive,
        "concentration0": constraints.positive,
    }
    has_rsample = True

    def __init__(
        self,
        concentration1: torch.Tensor,
        concentration0: torch.Tensor,
        low: torch.Tensor | float = 0.0,
        high: torch.Tensor | float = 1.0,
        validate_args: bool | None = None,
    ) -> None:
        if concentration1.shape != concentration0.shape:
            raise ValueError(
                f"concentration1 has shape {tuple(concentration1.shape)} and concentration0 "
                f"{tuple(concentration0.shape)}: they must have the same shape [..., action_dim]"
            )
        if concentration1.ndim == 0:
            raise ValueError("concentration1 is a scalar: allowed shapes are [..., action_dim]")
        self.low, self.high = _as_bounds(low, high, concentration1)
        self.scale = self.high - self.low
        self.concentration1 = concentration1
        self.concentration0 = concentration0
        self.base = D.Beta(concentration1, concentration0, validate_args=False)
        super().__init__(
            batch_shape=concentration1.shape[:-1],
            event_shape=concentration1.shape[-1:],
            validate_args=validate_args,
        )

    # -- unit-interval helpers -------------------------------------------------------------------
    def _to_unit(self, value: torch.Tensor) -> torch.Tensor:
        """Map actions to [0, 1], clamped by a dtype-aware epsilon so that log f stays finite."""
        eps = torch.finfo(value.dtype).eps
        return ((value - self.low) / self.scale).clamp(eps, 1.0 - eps)

    def _from_unit(self, x: torch.Tensor) -> torch.Tensor:
        return (self.low + self.scale * x).clamp(self.low, self.high)

    # -- torch.distributions API -----------------------------------------------------------------
    @property
    def support(self) -> constraints.Constraint:
        return constraints.independent(constraints.interval(self.low, self.high), 1)

    @property
    def mean(self) -> torch.Tensor:
        return self.low + self.scale * self.base.mean

    @property
    def mode(self) -> torch.Tensor:
        """The density's maximum. For α, β > 1 it is (α − 1)/(α + β − 2) in unit space; with α ≤ 1 < β
        it is ``low``, with β ≤ 1 < α ``high``; where both are ≤ 1 there is no single mode and the
        mean is returned."""
        a, b = self.concentration1, self.concentration0
        interior = (a - 1) / (a + b - 2).clamp_min(torch.finfo(a.dtype).tiny)
        unit = torch.where(
            (a > 1) & (b > 1),
            interior,
            torch.where(
                b > 1, torch.zeros_like(a), torch.where(a > 1, torch.ones_like(a), a / (a + b))
            ),
        )
        return self.low + self.scale * unit

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The mean: always inside the bounds, and defined for every α, β (DESIGN.md pitfalls)."""
        return self.mean

    @property
    def variance(self) -> torch.Tensor:
        return self.scale**2 * self.base.variance

    def sample(self, sample_shape: torch.Size = _EMPTY) -> torch.Tensor:
        with torch.no_grad():
            return self._from_unit(self.base.sample(sample_shape))

    def rsample(self, sample_shape: torch.Size = _EMPTY) -> torch.Tensor:
        return self._from_unit(self.base.rsample(sample_shape))

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """log π(a) summed over action dimensions, with the −log(high − low) Jacobian.

        Actions at (or, by rounding, just beyond) the bounds are clamped into the open unit interval,
        so the result is finite for every action in ``[low, high]``. Computed in float64 and
        returned in the inputs' dtype: log f = (α − 1)·log x + (β − 1)·log(1 − x) − log B(α, β) is
        a sum of terms of size ~α·log α that cancel to a few units, which float32 cannot hold for
        large α, β.
        """
        if self._validate_args:
            self._validate_sample(value)
        dtype = torch.promote_types(value.dtype, self.concentration1.dtype)
        eps = torch.finfo(value.dtype).eps  # the input's: the same clamp as in its own dtype
        low, scale = self.low.to(torch.float64), self.scale.to(torch.float64)
        unit = ((value.to(torch.float64) - low) / scale).clamp(eps, 1.0 - eps)
        a, b = self.concentration1.to(torch.float64), self.concentration0.to(torch.float64)
        log_f = D.Beta(a, b, validate_args=False).log_prob(unit)
        return (log_f - torch.log(scale)).sum(-1).to(dtype)

    def entropy(self) -> torch.Tensor:
        """Differential entropy: the Beta's entropy plus log(high − low), summed over dimensions.

        Computed in float64 for the reason given in :meth:`log_prob` (the log-Beta and digamma
        terms cancel); returned in the concentrations' dtype."""
        a, b = self.concentration1.to(torch.float64), self.concentration0.to(torch.float64)
        h = D.Beta(a, b, validate_args=False).entropy() + torch.log(self.scale.to(torch.float64))
        return h.sum(-1).to(self.concentration1.dtype)


class BoundedNormal(D.Distribution):
    """Independent Gaussians (Eq. 3.1) for a bounded action space, clipped as in §3.2.

    * ``clip="env"``: approach 1. ``sample`` returns the unclipped Gaussian sample ``a``; the
      environment clips it (beta-rl's envs always clip actions to the action spec) and
      ``log_prob(a)`` is the Gaussian log-density of the *unclipped* action.
    * ``clip="action"``: approach 2. ``sample`` returns ``a' = clip(a, low, high)``; that clipped
      action is sent to the environment, stored, and its Gaussian log-density ``log_prob(a')`` is
      used in the policy gradient: the more biased estimator g''_q of §3.2.

    ``entropy`` and the KL divergence are those of the underlying Gaussian in both modes.

    Args:
        loc: μ, shape ``[..., d]``.
        scale: σ (the standard deviation), same shape, positive.
        low: lower action bound (scalar or ``[d]``).
        high: upper action bound (scalar or ``[d]``).
        clip: ``"env"`` or ``"action"``.
        validate_args: as for ``torch.distributions``.
    """

    arg_constraints = {"loc": constraints.real, "scale": constraints.positive}
    support = constraints.independent(constraints.real, 1)
    has_rsample = True

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        low: torch.Tensor | float = -1.0,
        high: torch.Tensor | float = 1.0,
        clip: str = "env",
        validate_args: bool | None = None,
    ) -> None:
        if clip not in CLIP_MODES:
            raise ValueError(f"clip={clip!r}; allowed: {', '.join(CLIP_MODES)}")
        if loc.shape != scale.shape:
            raise ValueError(
                f"loc has shape {tuple(loc.shape)} and scale {tuple(scale.shape)}: they must match"
            )
        if loc.ndim == 0:
            raise ValueError("loc is a scalar: allowed shapes are [..., action_dim]")
        self.low, self.high = _as_bounds(low, high, loc)
        self.clip = clip
        self.loc = loc
        self.scale = scale
        self.base = D.Normal(loc, scale, validate_args=False)
        super().__init__(
            batch_shape=loc.shape[:-1], event_shape=loc.shape[-1:], validate_args=validate_args
        )

    def _clip(self, a: torch.Tensor) -> torch.Tensor:
        return a.clamp(self.low, self.high) if self.clip == "action" else a

    @property
    def mean(self) -> torch.Tensor:
        """The Gaussian's μ (not the mean of the clipped action)."""
        return self.loc

    @property
    def mode(self) -> torch.Tensor:
        return self.loc

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """μ clipped to the bounds: the action the environment executes for the mean."""
        return self.loc.clamp(self.low, self.high)

    @property
    def variance(self) -> torch.Tensor:
        return self.scale**2

    def sample(self, sample_shape: torch.Size = _EMPTY) -> torch.Tensor:
        with torch.no_grad():
            return self._clip(self.base.sample(sample_shape))

    def rsample(self, sample_shape: torch.Size = _EMPTY) -> torch.Tensor:
        return self._clip(self.base.rsample(sample_shape))

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """The Gaussian log-density of ``value``, summed over action dimensions (both modes: in
        mode ``"action"`` the stored value is already the clipped action)."""
        return self.base.log_prob(value).sum(-1)

    def entropy(self) -> torch.Tensor:
        return self.base.entropy().sum(-1)


class BetaMixture(D.MixtureSameFamily):
    """A mixture of K :class:`ScaledBeta` components on ``[low, high]`` (thesis §3.2, Chapter 5).

    π(a|s) = Σₖ wₖ ∏ᵢ f((aᵢ − lowᵢ)/(highᵢ − lowᵢ); αₖᵢ, βₖᵢ) / (highᵢ − lowᵢ), w = softmax(logits).

    Each component is a joint distribution over the whole action vector (independent across action
    dimensions within a component, as the Beta policy of §4), with K mixture weights per state. A
    mixture per action dimension would need K·d weights and would still be a product over the
    dimensions: it could not say "steer left *and* brake" rather than "left or right, and,
    independently, brake or not", and its modes would multiply to Kᵈ. Joint components model the
    correlated multimodal choices that a mixture is wanted for, with K modes, and ``log_prob``
    stays one log-sum-exp over K. With K = 1 the distribution *is* the Beta policy.

    ``log_prob``, ``sample``, ``mean`` and ``variance`` are ``torch.distributions``'
    ``MixtureSameFamily``'s (exact). Added here, as they have no closed form for a mixture:

    * :attr:`deterministic_sample`: the mean of the heaviest component (the Beta policy's
      deterministic action, its mean, when K = 1). The mixture's mean can fall between two modes,
      where a multimodal policy puts little mass; a component's mean is always inside the bounds.
    * :attr:`mode`: the component mode at which the mixture density is highest.
    * :meth:`entropy`: a deterministic, differentiable *lower bound*, the pairwise-distance
      estimator of Kolchinsky & Tracey (2017, "Estimating mixture entropy with pairwise
      distances", Entropy 19:361) with the Bhattacharyya distance:
      Ĥ = Σᵢ wᵢ H(pᵢ) − Σᵢ wᵢ log Σⱼ wⱼ BC(pᵢ, pⱼ), BC the Bhattacharyya coefficient (closed form
      for Betas). Exact for K = 1 and for identical components, and in the limit of components
      that do not overlap (H(w) + Σᵢ wᵢ H(pᵢ)); never below Σᵢ wᵢ H(pᵢ). A lower bound is the safe
      side for a bonus that the algorithms *maximize* (the entropy bonus of §4): the policy's true
      entropy is at least what is rewarded. :meth:`entropy_upper_bound` is the same estimator with
      the KL divergence, an upper bound. (A Monte Carlo estimate would be noisy, which TRPO's line
      search, comparing surrogates that include the bonus, cannot use, and would need a
      reparameterized sample that the discrete component label does not have.)
    * KL(p‖q) between two mixtures (registered with ``torch.distributions.kl``): the matched-
      component upper bound KL(w_p‖w_q) + Σₖ w_p,ₖ KL(p_k‖q_k) (the chain rule of the KL with the
      component label as a latent, which only increases the divergence). Deterministic and twice
      differentiable, as TRPO's Fisher-vector product needs; exact for K = 1, 0 for identical
      mixtures, and, being an upper bound, it makes TRPO's trust region conservative. Component k
      of p is matched with component k of q: old and new policies come from one network.

    Args:
        logits: unnormalized log mixture weights, shape ``[..., K]``.
        concentration1: α, shape ``[..., K, d]``, positive.
        concentration0: β, same shape as α, positive.
        low: lower action bound: a scalar or shape ``[d]``.
        high: upper action bound: a scalar or shape ``[d]``; strictly above ``low``.
        validate_args: as for ``torch.distributions``.

    Raises:
        ValueError: for shapes that do not fit each other, or bounds as :class:`ScaledBeta`.
    """

    arg_constraints = {
        "logits": constraints.real_vector,
        "concentration1": constraints.positive,
        "concentration0": constraints.positive,
    }
    has_rsample = False

    def __init__(
        self,
        logits: torch.Tensor,
        concentration1: torch.Tensor,
        concentration0: torch.Tensor,
        low: torch.Tensor | float = 0.0,
        high: torch.Tensor | float = 1.0,
        validate_args: bool | None = None,
    ) -> None:
        if concentration1.ndim < 2 or concentration1.shape[:-1] != logits.shape:
            raise ValueError(
                f"logits has shape {tuple(logits.shape)} and concentration1 "
                f"{tuple(concentration1.shape)}: allowed are [..., K] and [..., K, action_dim]"
            )
        self.logits = logits
        self.concentration1 = concentration1
        self.concentration0 = concentration0
        components = ScaledBeta(concentration1, concentration0, low, high, validate_args=False)
        self.low, self.high = components.low, components.high
        super().__init__(
            D.Categorical(logits=logits, validate_args=False),
            components,
            validate_args=validate_args,
        )

    @property
    def log_weights(self) -> torch.Tensor:
        """log wₖ, shape ``[..., K]`` (normalized: ``log_softmax`` of the logits)."""
        return self.mixture_distribution.logits

    @property
    def weights(self) -> torch.Tensor:
        """wₖ, shape ``[..., K]``."""
        return self.mixture_distribution.probs

    def _component(self, values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``values[..., index, :]`` for per-component ``values`` of shape ``[..., K, d]``."""
        index = index[..., None, None].expand(*index.shape, 1, values.shape[-1])
        return values.gather(-2, index).squeeze(-2)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The mean of the heaviest component: inside the bounds, defined for every α, β (the
        Beta policy's mean when K = 1), and on a mode's side rather than between two modes."""
        return self._component(self.component_distribution.mean, self.logits.argmax(-1))

    @property
    def mode(self) -> torch.Tensor:
        """The component mode (:attr:`ScaledBeta.mode`) with the highest mixture density: the
        mixture's mode when the components are apart, an approximation when they overlap."""
        candidates = self.component_distribution.mode.movedim(-2, 0)  # [K, ..., d]
        best = self.log_prob(candidates).argmax(0)
        return self._component(candidates.movedim(0, -2), best)

    def entropy(self) -> torch.Tensor:
        """The Bhattacharyya pairwise lower bound on the differential entropy (see the class
        docstring); exact for K = 1."""
        return self._pairwise_entropy(_pairwise_log_bhattacharyya(self.component_distribution))

    def entropy_upper_bound(self) -> torch.Tensor:
        """The pairwise-distance estimator with the KL divergence: an upper bound on the entropy
        (Kolchinsky & Tracey 2017); exact for K = 1."""
        c = self.component_distribution
        pi = ScaledBeta(
            c.concentration1[..., :, None, :],
            c.concentration0[..., :, None, :],
            self.low,
            self.high,
            validate_args=False,
        )
        pj = ScaledBeta(
            c.concentration1[..., None, :, :],
            c.concentration0[..., None, :, :],
            self.low,
            self.high,
            validate_args=False,
        )
        return self._pairwise_entropy(-D.kl_divergence(pi, pj))

    def _pairwise_entropy(self, log_similarity: torch.Tensor) -> torch.Tensor:
        """Σᵢ wᵢ H(pᵢ) − Σᵢ wᵢ log Σⱼ wⱼ exp(−D(pᵢ, pⱼ)), given −D as ``[..., K, K]``."""
        log_w = self.log_weights
        inner = torch.logsumexp(log_w.unsqueeze(-2) + log_similarity, dim=-1)  # [..., K]
        return (log_w.exp() * (self.component_distribution.entropy() - inner)).sum(-1)


def _pairwise_log_bhattacharyya(c: ScaledBeta) -> torch.Tensor:
    """log BC(pᵢ, pⱼ) = log ∫ √(pᵢ pⱼ) for all pairs of components, shape ``[..., K, K]``.

    For Betas, BC = ∏_d B((αᵢ + αⱼ)/2, (βᵢ + βⱼ)/2) / √(B(αᵢ, βᵢ) B(αⱼ, βⱼ)) (the rescaling to
    ``[low, high]`` cancels). Computed in float64 for the reason given in :func:`_kl_scaled_beta`,
    clamped to ≤ 0 (Cauchy–Schwarz) against rounding, and exactly 0 on the diagonal."""

    def log_beta(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.lgamma(x) + torch.lgamma(y) - torch.lgamma(x + y)

    a, b = c.concentration1.to(torch.float64), c.concentration0.to(torch.float64)
    ai, aj, bi, bj = a[..., :, None, :], a[..., None, :, :], b[..., :, None, :], b[..., None, :, :]
    log_bc = log_beta((ai + aj) / 2, (bi + bj) / 2) - (log_beta(ai, bi) + log_beta(aj, bj)) / 2
    log_bc = log_bc.sum(-1).clamp_max(0.0)
    k = a.shape[-2]
    diagonal = torch.eye(k, dtype=torch.bool, device=a.device)
    return torch.where(diagonal, torch.zeros_like(log_bc), log_bc).to(c.concentration1.dtype)


@D.register_kl(ScaledBeta, ScaledBeta)
def _kl_scaled_beta(p: ScaledBeta, q: ScaledBeta) -> torch.Tensor:
    """KL(p‖q) for two ScaledBetas on the same bounds: the unit-interval Betas' KL (the affine map
    cancels), summed over action dimensions.

    Computed in float64: the closed form subtracts log-Beta and digamma terms that grow like
    α log α, so in float32 it loses everything for large concentrations (α, β ≈ 1e6 gave −2
    instead of 0.24); the result comes back in the inputs' dtype, gradients included."""
    if p.low.shape != q.low.shape or not (
        torch.equal(p.low, q.low) and torch.equal(p.high, q.high)
    ):
        raise ValueError("KL between ScaledBeta distributions needs the same low and high bounds")
    dtype = torch.promote_types(p.concentration1.dtype, q.concentration1.dtype)
    wide = [
        t.to(torch.float64)
        for t in (p.concentration1, p.concentration0, q.concentration1, q.concentration0)
    ]
    kl = D.kl_divergence(D.Beta(wide[0], wide[1]), D.Beta(wide[2], wide[3]))
    return kl.sum(-1).to(dtype)


@D.register_kl(BoundedNormal, BoundedNormal)
def _kl_bounded_normal(p: BoundedNormal, q: BoundedNormal) -> torch.Tensor:
    """KL(p‖q) of the underlying Gaussians, summed over action dimensions."""
    return D.kl_divergence(p.base, q.base).sum(-1)


@D.register_kl(BetaMixture, BetaMixture)
def _kl_beta_mixture(p: BetaMixture, q: BetaMixture) -> torch.Tensor:
    """The matched-component upper bound KL(w_p‖w_q) + Σₖ w_p,ₖ KL(p_k‖q_k) on KL(p‖q) (see
    :class:`BetaMixture`); exact when K = 1. The component KLs are :func:`_kl_scaled_beta`'s
    (float64 inside, same-bounds check)."""
    if p.logits.shape[-1] != q.logits.shape[-1]:
        raise ValueError(
            f"KL between Beta mixtures of {p.logits.shape[-1]} and {q.logits.shape[-1]} "
            "components: the matched-component bound needs the same number K"
        )
    log_wp, log_wq = p.log_weights, q.log_weights
    wp = log_wp.exp()
    components = D.kl_divergence(p.component_distribution, q.component_distribution)  # [..., K]
    return (wp * (log_wp - log_wq)).sum(-1) + (wp * components).sum(-1)


# -- TorchRL's TruncatedNormal: the KL divergence -----------------------------------------------
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
_SQRT_2 = math.sqrt(2.0)
_SQRT_HALF_PI = math.sqrt(math.pi / 2)


def _standard_truncated_moments(
    a: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """log Z, E[t] and E[t²] of the standard normal t truncated to [a, b] (a < b), where
    Z = Φ(b) − Φ(a), E[t] = (φ(a) − φ(b))/Z and E[t²] = 1 + (a·φ(a) − b·φ(b))/Z.

    Accurate wherever the interval lies. It is first reflected, (a, b) → (−b, −a), so that the
    mass is on the upper side (lo ≤ hi, hi > 0, hi ≥ |lo|); then

    * around 0 (lo ≤ 0): Z = (erf(hi/√2) − erf(lo/√2))/2, whose two terms have opposite signs;
    * in the tail (lo > 0): Z/φ(lo) = R(lo) − R(hi)·φ(hi)/φ(lo), with Mills' ratio
      R(x) = Φ(−x)/φ(x) = √(π/2)·erfcx(x/√2) and φ(hi)/φ(lo) = exp(−(hi − lo)(hi + lo)/2), so
      that no exp(−lo²/2) is formed and divided again: done naively, its exponent's rounding
      (lo²·ε) became the ratios' relative error, and the KL's, e.g. KL = −92 with lo = 3.6e4.

    Each branch of ``torch.where`` gets inputs it is finite at, so that the dropped one has a
    finite gradient too."""
    flip = a + b < 0
    lo, hi = torch.where(flip, -b, a), torch.where(flip, -a, b)
    tail = lo > 0
    one = torch.ones_like(lo)
    lo_t, hi_t = torch.where(tail, lo, one), torch.where(tail, hi, 2 * one)
    lo_c, hi_c = torch.where(tail, -one, lo), torch.where(tail, one, hi)
    # The tail: R(lo) − e·R(hi) > 0 with e = φ(hi)/φ(lo).
    mills = lambda x: _SQRT_HALF_PI * torch.special.erfcx(x / _SQRT_2)  # noqa: E731
    e = torch.exp(-0.5 * (hi_t - lo_t) * (hi_t + lo_t))
    scaled_z = mills(lo_t) - e * mills(hi_t)  # Z/φ(lo)
    log_z_tail = -0.5 * lo_t**2 - _LOG_SQRT_2PI + torch.log(scaled_z)
    ra_tail = 1.0 / scaled_z  # φ(lo)/Z
    rb_tail = e * ra_tail  # φ(hi)/Z
    # Around 0.
    z_centre = 0.5 * (torch.erf(hi_c / _SQRT_2) - torch.erf(lo_c / _SQRT_2))
    log_z_centre = torch.log(z_centre)
    ra_centre = torch.exp(-0.5 * lo_c**2 - _LOG_SQRT_2PI) / z_centre
    rb_centre = torch.exp(-0.5 * hi_c**2 - _LOG_SQRT_2PI) / z_centre
    log_z = torch.where(tail, log_z_tail, log_z_centre)
    ra = torch.where(tail, ra_tail, ra_centre)
    rb = torch.where(tail, rb_tail, rb_centre)
    mean = ra - rb
    second = 1.0 + lo * ra - hi * rb
    return log_z, torch.where(flip, -mean, mean), second


def _kl_truncated_normal(p: TruncatedNormal, q: TruncatedNormal) -> torch.Tensor:
    """KL(p‖q) for two TorchRL ``TruncatedNormal`` on the same bounds, in closed form, summed
    over action dimensions.

    log q(x) is quadratic in x on [low, high], so the KL needs only p's first two moments and the
    two normalizers Z = Φ(β) − Φ(α) (α, β the standardized bounds): with t = (x − μ_p)/σ_p,
    E_p[t] = (φ(α_p) − φ(β_p))/Z_p and E_p[t²] = 1 + (α_p φ(α_p) − β_p φ(β_p))/Z_p,

        KL = log(σ_q/σ_p) + log Z_q − log Z_p + ½·E_p[t²]·(σ_p²/σ_q² − 1)
             + (2 σ_p E_p[t]·(μ_p − μ_q) + (μ_p − μ_q)²) / (2 σ_q²),

    exactly 0 for p = q. This is the divergence of the truncated normal itself (TorchRL's
    ``log_prob`` clamps Φ to [1e-6, 1 − 1e-6], so its normalizer is off by up to 2e-6, which
    matters only where little of the Gaussian's mass lies inside the bounds). Computed in float64 by :func:`_standard_truncated_moments` (mass far in one
    tail included) and returned in the inputs' dtype; twice differentiable in both sides'
    parameters, so TRPO's Fisher-vector product is the Fisher matrix (positive semi-definite)
    and ACER's k = ∇φ KL is exact. TorchRL registers no KL for it: without this one TRPO fell
    back to a sample estimate whose Hessian is indefinite on small batches, and ACER to a
    one-sample k."""
    if p.low.shape != q.low.shape or not (
        torch.equal(p.low, q.low) and torch.equal(p.high, q.high)
    ):
        raise ValueError("KL between TruncatedNormal distributions needs the same low and high")
    base_p, base_q = p.base_dist, q.base_dist
    dtype = torch.promote_types(base_p.loc.dtype, base_q.loc.dtype)
    wide = torch.float64
    # base_dist's loc and scale are what log_prob uses (after tanh_loc, scale ≥ 1e-6).
    mu_p, sigma_p = base_p.loc.to(wide), base_p.scale.to(wide)
    mu_q, sigma_q = base_q.loc.to(wide), base_q.scale.to(wide)
    low, high = p.low.to(wide), p.high.to(wide)
    alpha_p, beta_p = (low - mu_p) / sigma_p, (high - mu_p) / sigma_p
    alpha_q, beta_q = (low - mu_q) / sigma_q, (high - mu_q) / sigma_q
    log_z_p, mean_t, mean_t2 = _standard_truncated_moments(alpha_p, beta_p)
    log_z_q, _, _ = _standard_truncated_moments(alpha_q, beta_q)
    gap = mu_p - mu_q
    ratio = sigma_p / sigma_q
    kl = (
        torch.log(sigma_q / sigma_p)
        + (log_z_q - log_z_p)
        + 0.5 * mean_t2 * (ratio**2 - 1.0)
        + (2.0 * sigma_p * mean_t * gap + gap**2) / (2.0 * sigma_q**2)
    )
    return kl.sum(-1).to(dtype)


def _register_truncated_normal_kl(modules: ModuleType) -> None:
    """Register :func:`_kl_truncated_normal` once ``torchrl.modules`` is imported: importing
    TorchRL here would load its environments (and MuJoCo) for every user of this module."""
    D.register_kl(modules.TruncatedNormal, modules.TruncatedNormal)(_kl_truncated_normal)


when_imported("torchrl.modules", _register_truncated_normal_kl)


# -- the entropy bonus --------------------------------------------------------------------------
def analytic_entropy(dist: D.Distribution) -> torch.Tensor | None:
    """``dist.entropy()``, or ``None`` where the distribution has none (``NotImplementedError``,
    e.g. TorchRL's ``TanhNormal``)."""
    try:
        return dist.entropy()
    except NotImplementedError:
        return None


@contextlib.contextmanager
def _seeded(seed: int | None) -> Iterator[None]:
    """Draw from torch's generators seeded with ``seed`` (``None``: as they are), leaving their
    state as it was afterwards."""
    if seed is None:
        yield
        return
    cuda = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    with torch.random.fork_rng(devices=cuda):
        torch.manual_seed(seed)
        yield


def policy_entropy(dist: D.Distribution, *, seed: int | None = None) -> torch.Tensor:
    """H[π(·|s)] per state, for the entropy bonus of TRPO and ACER (thesis §4, c_H = 0.001).

    The analytic entropy where the distribution has one (:class:`ScaledBeta`,
    :class:`BoundedNormal`, TorchRL's ``TruncatedNormal``; :class:`BetaMixture`'s lower bound).
    Else the one-sample reparameterized estimate −log π(x), x = ``rsample()``: unbiased, and, the
    sample moving with the parameters, so is its gradient: E[−∇_θ log π_θ(x_θ)] = ∇_θ H. (−log π
    of a *fixed* sample, such as a stored action, has the right value but a gradient of zero in
    expectation, E_π[∇ log π] = 0, which made the bonus do nothing for ``tanh_normal``.) TorchRL's
    ``TanhNormal`` scores its own pre-tanh sample (``rsample_and_log_prob``) rather than invert a
    saturated tanh.

    Args:
        dist: the policy at the current parameters.
        seed: draw the estimate's noise with this seed (torch's global generators are left as they
            were): calls with the same seed see the same noise, so the estimate is one smooth
            function of the parameters, as TRPO's line search needs when it compares surrogates.
            Unused where the entropy is analytic.

    Raises:
        NotImplementedError: for a distribution with neither an entropy nor ``rsample``.
    """
    entropy = analytic_entropy(dist)
    if entropy is not None:
        return entropy
    if not dist.has_rsample:
        raise NotImplementedError(
            f"{type(dist).__name__} has neither an analytic entropy nor rsample: the entropy "
            "bonus needs one of them"
        )
    with _seeded(seed):
        sample_and_score = getattr(dist, "rsample_and_log_prob", None)
        if sample_and_score is not None:
            _, log_prob = sample_and_score()
        else:
            log_prob = dist.log_prob(dist.rsample())
    return -log_prob


def policy_kl(
    p: D.Distribution, q: D.Distribution, samples: torch.Tensor | None = None
) -> torch.Tensor:
    """KL(p‖q) per state, for TRPO's trust region and ACER's average-policy constraint.

    The analytic KL where ``torch.distributions`` has one registered (:class:`ScaledBeta`,
    :class:`BoundedNormal`, TorchRL's ``TruncatedNormal``; TorchRL's ``TanhNormal``, through
    torch's rule for transformed distributions; :class:`BetaMixture`'s upper bound).
    Else the Monte-Carlo estimate log p(x) − log q(x) over samples x of ``p``: ``samples`` when
    given (TRPO's stored actions, which π_old drew), else one fresh ``p.sample()`` (detached), so
    the estimate's gradient with respect to q's parameters is unbiased in either case.
    """
    try:
        return D.kl_divergence(p, q)
    except NotImplementedError:
        x = p.sample() if samples is None else samples
        return p.log_prob(x) - q.log_prob(x)
