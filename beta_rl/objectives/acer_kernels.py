"""The three terms of ACER's policy update and their gradients with respect to the distribution
statistics φ: log π(a|φ), the entropy H[π_φ] and KL(π_avg‖π_φ) (Wang et al. 2016, Algorithm 3:
g and k), computed either through the distribution objects and ``autograd.grad`` (any policy
distribution) or in closed form for :class:`~beta_rl.distributions.ScaledBeta` and
:class:`~beta_rl.distributions.BoundedNormal`.

The closed forms are kept because they pay: an ACER update of one 50-step segment is a few
milliseconds, mostly dispatch of small operations, and the closed forms replace an
``autograd.grad`` pass over three distributions, and because ``torch.compile`` can trace them
into one graph with the networks' backward pass (the distributions' constructors check their
arguments with data-dependent branches, which a traced graph cannot hold). Each closed form is
tested against autograd through the distribution objects, term by term
(``tests/test_acer_kernels.py``). Both kinds share one interface, :class:`PolicyTerms`, so
:class:`~beta_rl.objectives.acer.ACERLoss` has one update whichever computes the terms.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import distributions as D

from beta_rl.distributions import BoundedNormal, ScaledBeta, policy_entropy, policy_kl

__all__ = ["AutogradTerms", "BetaTerms", "NormalTerms", "PolicyTerms", "policy_terms"]

Stats = Sequence[torch.Tensor]


class PolicyTerms:
    """The policy terms at the current statistics φ (held fixed: φ's own graph is not used).

    Call :meth:`log_prob`, :meth:`entropy` and :meth:`kl` once each (in any order), then
    :meth:`gradients`. The values come back detached; the gradients are per sample, one tensor
    per statistic, shaped as φ.
    """

    def sample(self, shape: tuple[int, ...] = ()) -> torch.Tensor:
        """Actions drawn from π_φ (no graph)."""
        raise NotImplementedError

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """log π(value|φ) (``value`` may have leading sample dimensions)."""
        raise NotImplementedError

    def behaviour_log_prob(self, behaviour: Stats, value: torch.Tensor) -> torch.Tensor:
        """log μ(value) for the distribution μ of the statistics ``behaviour`` (no gradient)."""
        raise NotImplementedError

    def entropy(self) -> torch.Tensor:
        """H[π_φ] (analytic, else the reparameterized estimate of :func:`policy_entropy`)."""
        raise NotImplementedError

    def kl(self, average: Stats) -> torch.Tensor:
        """KL(π_avg‖π_φ), π_avg of the statistics ``average``."""
        raise NotImplementedError

    def gradients(
        self, c_log_prob: torch.Tensor, entropy_coeff: float
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """g = ∇φ Σ (c_log_prob · log π(value|φ)) + c_H·H[π_φ] over the values of :meth:`log_prob`
        (``c_log_prob`` shaped as its output), and k = ∇φ KL(π_avg‖π_φ)."""
        raise NotImplementedError


class AutogradTerms(PolicyTerms):
    """The terms through the distribution objects (``dist_factory(stats)``) and one
    ``autograd.grad`` call: g and k each have their own copy of φ as leaves."""

    def __init__(self, dist_factory, stats: Stats) -> None:
        self._factory = dist_factory
        self._g_leaves = [s.detach().requires_grad_(True) for s in stats]
        self._k_leaves = [s.detach().requires_grad_(True) for s in stats]
        self._dist = dist_factory(self._g_leaves)
        self._log_prob = self._entropy = self._kl = None

    def sample(self, shape: tuple[int, ...] = ()) -> torch.Tensor:
        with torch.no_grad():
            return self._dist.sample(shape)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        self._log_prob = self._dist.log_prob(value)
        return self._log_prob.detach()

    def behaviour_log_prob(self, behaviour: Stats, value: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self._factory([b.detach() for b in behaviour]).log_prob(value)

    def entropy(self) -> torch.Tensor:
        self._entropy = policy_entropy(self._dist)
        return self._entropy.detach()

    def kl(self, average: Stats) -> torch.Tensor:
        with torch.no_grad():
            avg = self._factory([a.detach() for a in average])
        self._kl = policy_kl(avg, self._factory(self._k_leaves))
        return self._kl.detach()

    def gradients(self, c_log_prob, entropy_coeff):
        objective = (c_log_prob * self._log_prob).sum() + entropy_coeff * self._entropy.sum()
        leaves = [*self._g_leaves, *self._k_leaves]
        # retain_graph: gradients() may be asked again with other coefficients
        grads = torch.autograd.grad(
            objective + self._kl.sum(), leaves, allow_unused=True, retain_graph=True
        )
        grads = [
            torch.zeros_like(x) if d is None else d for d, x in zip(grads, leaves, strict=True)
        ]
        m = len(self._g_leaves)
        return grads[:m], grads[m:]


class _ClosedForm(PolicyTerms):
    """Bookkeeping shared by the closed forms: the φ-gradients of each term, kept from the call
    that computed its value, and their combination into g and k."""

    def __init__(self) -> None:
        self._dlog_prob = self._dentropy = self._dkl = None

    def gradients(self, c_log_prob, entropy_coeff):
        c = c_log_prob.unsqueeze(-1)
        g = [  # Σ over the values' leading sample dimensions, per sample of φ
            ((c.to(d.dtype) * d).reshape(-1, *dh.shape).sum(0) + entropy_coeff * dh).to(self.dtype)
            for d, dh in zip(self._dlog_prob, self._dentropy, strict=True)
        ]
        return g, [d.to(self.dtype) for d in self._dkl]


class BetaTerms(_ClosedForm):
    """:class:`~beta_rl.distributions.ScaledBeta`'s terms for φ = (α, β), in float64 as the
    distribution computes them. With u = (a − low)/(high − low) and s = α + β:

    * ∂/∂α log π = log u − ψ(α) + ψ(s), ∂/∂β log π = log(1 − u) − ψ(β) + ψ(s);
    * ∂H/∂α = (s − 2)·ψ′(s) − (α − 1)·ψ′(α), likewise for β;
    * ∂/∂α_q KL(p‖q) = ψ(α_q) − ψ(s_q) − ψ(α_p) + ψ(s_p), likewise for β.
    """

    def __init__(self, stats: Stats, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        a, b = stats
        self.dtype = a.dtype
        self.stats = (a, b)
        self.low, self.high = low, high
        self.low64 = low.double()
        self.scale64 = (high - low).double()
        self.log_scale64 = torch.log(self.scale64)
        a64, b64 = a.double(), b.double()
        stacked = torch.stack([a64, b64, a64 + b64])  # α, β, α + β: one call per function
        self.stacked = stacked
        self.x = (a64, b64, stacked[2])
        self.lgamma = torch.lgamma(stacked).unbind(0)
        self.digamma = torch.digamma(stacked).unbind(0)

    def sample(self, shape=()):
        # X/(X + Y) ~ Beta(α, β) for X ~ Gamma(α), Y ~ Gamma(β), mapped to [low, high] as
        # ScaledBeta.sample maps its draw. (D.Beta's own sampler is an autograd.Function, which
        # torch.func transforms cannot trace, and inductor mislays a stacked [α, β].)
        a, b = (s.expand(*shape, *s.shape) for s in self.stats)
        x = D.Gamma(a, 1.0, validate_args=False).sample()
        x = x / (x + D.Gamma(b, 1.0, validate_args=False).sample())
        return (self.low + (self.high - self.low) * x).clamp(self.low, self.high)

    def _log_density(self, value, x, lgamma):
        (a, b, _), (lg_a, lg_b, lg_s) = x, lgamma
        eps = torch.finfo(value.dtype).eps
        u = ((value.double() - self.low64) / self.scale64).clamp(eps, 1.0 - eps)
        log_u, log_1mu = torch.log(u), torch.log(1.0 - u)
        log_f = (a - 1) * log_u + (b - 1) * log_1mu + lg_s - (lg_a + lg_b)
        return (log_f - self.log_scale64).sum(-1).to(value.dtype), log_u, log_1mu

    def log_prob(self, value):
        out, log_u, log_1mu = self._log_density(value, self.x, self.lgamma)
        psi_a, psi_b, psi_s = self.digamma
        self._dlog_prob = (log_u - psi_a + psi_s, log_1mu - psi_b + psi_s)
        return out

    def behaviour_log_prob(self, behaviour, value):
        a, b = (x.double() for x in behaviour)
        lgamma = torch.lgamma(torch.stack([a, b, a + b])).unbind(0)
        return self._log_density(value, (a, b, None), lgamma)[0]

    def entropy(self):
        (a, b, s), (lg_a, lg_b, lg_s) = self.x, self.lgamma
        psi_a, psi_b, psi_s = self.digamma
        tri_a, tri_b, tri_s = torch.polygamma(1, self.stacked).unbind(0)
        h = lg_a + lg_b - lg_s - (2.0 - s) * psi_s - ((a - 1) * psi_a + (b - 1) * psi_b)
        t0 = (s - 2.0) * tri_s
        self._dentropy = (t0 - (a - 1) * tri_a, t0 - (b - 1) * tri_b)
        return (h + self.log_scale64).sum(-1).to(self.dtype)

    def kl(self, average):
        ap, bp = (x.double() for x in average)
        sp = ap + bp
        stacked = torch.stack([ap, bp, sp])
        lg_ap, lg_bp, lg_sp = torch.lgamma(stacked).unbind(0)
        psi_ap, psi_bp, psi_sp = torch.digamma(stacked).unbind(0)
        (aq, bq, sq), (lg_aq, lg_bq, lg_sq), (psi_aq, psi_bq, psi_sq) = (
            self.x,
            self.lgamma,
            self.digamma,
        )
        kl = (
            (lg_aq + lg_bq + lg_sp)
            - (lg_ap + lg_bp + lg_sq)
            + (ap - aq) * psi_ap
            + (bp - bq) * psi_bp
            + (sq - sp) * psi_sp
        )
        common = psi_sp - psi_sq
        self._dkl = (psi_aq - psi_ap + common, psi_bq - psi_bp + common)
        return kl.sum(-1).to(self.dtype)


class NormalTerms(_ClosedForm):
    """:class:`~beta_rl.distributions.BoundedNormal`'s terms (both clipping modes: the terms are
    the underlying Gaussian's) for φ = (μ, σ):

    * ∂/∂μ log π = (a − μ)/σ², ∂/∂σ log π = (a − μ)²/σ³ − 1/σ;
    * ∂H/∂μ = 0, ∂H/∂σ = 1/σ;
    * ∂/∂μ_q KL(p‖q) = (μ_q − μ_p)/σ_q², ∂/∂σ_q KL(p‖q) = 1/σ_q − (σ_p² + (μ_p − μ_q)²)/σ_q³.
    """

    _LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)

    def __init__(self, stats: Stats, low: torch.Tensor, high: torch.Tensor, clip: str) -> None:
        super().__init__()
        self.loc, self.scale = stats
        self.dtype = self.loc.dtype
        self.low, self.high, self.clip = low, high, clip

    def sample(self, shape=()):
        # BoundedNormal.sample's draw: its base D.Normal, clipped in mode "action"
        x = D.Normal(self.loc, self.scale, validate_args=False).sample(shape)
        return x.clamp(self.low, self.high) if self.clip == "action" else x

    def _log_density(self, value, loc, scale):
        diff = value - loc
        return (-(diff**2) / (2 * scale**2) - scale.log() - self._LOG_SQRT_2PI).sum(-1), diff

    def log_prob(self, value):
        out, diff = self._log_density(value, self.loc, self.scale)
        var = self.scale**2
        self._dlog_prob = (diff / var, diff**2 / (var * self.scale) - 1.0 / self.scale)
        return out

    def behaviour_log_prob(self, behaviour, value):
        return self._log_density(value, *behaviour)[0]

    def entropy(self):
        self._dentropy = (torch.zeros_like(self.loc), 1.0 / self.scale)
        return (0.5 + self._LOG_SQRT_2PI + torch.log(self.scale)).sum(-1)

    def kl(self, average):
        (mp, sp), (mq, sq) = average, (self.loc, self.scale)
        var_ratio = (sp / sq) ** 2
        gap = ((mp - mq) / sq) ** 2
        vq = sq * sq
        self._dkl = ((mq - mp) / vq, 1.0 / sq - (sp * sp + (mp - mq) ** 2) / (vq * sq))
        return (0.5 * (var_ratio + gap - 1 - var_ratio.log())).sum(-1)


def policy_terms(
    dist_class: type, dist_args: Sequence[str], dist_kwargs: dict, closed_form: bool = True
):
    """A factory ``stats -> PolicyTerms`` for the distribution
    ``dist_class(**dict(zip(dist_args, stats)), **dist_kwargs)``: the closed form where there is
    one (and ``closed_form``), else :class:`AutogradTerms`. Returns ``(factory, closed)``."""

    def make_dist(stats: Stats) -> D.Distribution:
        return dist_class(**dict(zip(dist_args, stats, strict=True)), **dist_kwargs)

    def bounds(like: torch.Tensor, low: float, high: float):
        return tuple(
            torch.as_tensor(dist_kwargs.get(k, d), dtype=like.dtype, device=like.device)
            for k, d in (("low", low), ("high", high))
        )

    args = tuple(dist_args)  # the closed forms take φ in their own order
    if closed_form and dist_class is ScaledBeta and args == ("concentration1", "concentration0"):
        return (lambda stats: BetaTerms(stats, *bounds(stats[0], 0.0, 1.0))), True
    if closed_form and dist_class is BoundedNormal and args == ("loc", "scale"):
        clip = dist_kwargs.get("clip", "env")
        return (lambda stats: NormalTerms(stats, *bounds(stats[0], -1.0, 1.0), clip)), True
    return (lambda stats: AutogradTerms(make_dist, stats)), False
