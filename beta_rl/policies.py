"""Distribution heads and the actor factory.

A network ends in a linear layer with ``2·d`` outputs (d = action dimension; ``K·(1 + 2·d)`` for a
mixture of K Betas, see :func:`head_size`); a head turns those into the distribution's parameters
(§4: "the last two layers output two |A|-dimensional real vectors"), and :func:`make_actor` wraps
network + head in a TorchRL ``ProbabilisticActor`` whose output TensorDict holds the parameters,
the action and its log-prob, so that a loss can rebuild the behaviour distribution from stored
data.

Parameter keys in the TensorDict:

=================  ===============================  =============================================
``dist``           keys                             distribution
=================  ===============================  =============================================
beta               ``alpha``, ``beta``              :class:`~beta_rl.distributions.ScaledBeta`
beta_mixture       ``logits``, ``alpha``, ``beta``  :class:`~beta_rl.distributions.BetaMixture`
gaussian           ``loc``, ``scale``               :class:`~beta_rl.distributions.BoundedNormal`
tanh_normal        ``loc``, ``scale``               ``torchrl.modules.TanhNormal``
truncated_normal   ``loc``, ``scale``               ``torchrl.modules.TruncatedNormal``
=================  ===============================  =============================================

``alpha`` and ``beta`` are ``[..., d]`` for ``beta`` and ``[..., K, d]`` for ``beta_mixture``, whose
``logits`` are ``[..., K]``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded, TensorSpec
from torchrl.modules import ProbabilisticActor, TanhNormal, TruncatedNormal

from beta_rl.distributions import CLIP_MODES, BetaMixture, BoundedNormal, ScaledBeta
from beta_rl.errors import ConfigError
from beta_rl.models import Chain

__all__ = [
    "ALL_DISTS",
    "DISTS",
    "MIXTURE_DISTS",
    "SIGMA_MODES",
    "BetaHead",
    "BetaMixtureHead",
    "GaussianHead",
    "head_size",
    "make_actor",
    "param_keys",
]

#: The distributions with two ``d``-dimensional parameter vectors (a ``2·d``-output network).
DISTS = ("beta", "gaussian", "tanh_normal", "truncated_normal")
#: Mixtures (Chapter 5's future work): more parameters per action dimension, see :func:`head_size`.
MIXTURE_DISTS = ("beta_mixture",)
#: Every ``dist`` option.
ALL_DISTS = (*DISTS, *MIXTURE_DISTS)
#: K of ``dist=beta_mixture`` when a config does not say (``conf/dist/beta_mixture.yaml``).
DEFAULT_COMPONENTS = 2
SIGMA_MODES = ("softplus", "tanh")
#: Lower bound of σ for ``sigma=tanh`` (§4.2: "σ ranging from 1e-4 to h").
SIGMA_MIN = 1e-4
#: Added to the softplus variance so that σ never underflows to 0.
VAR_MIN = 1e-8


class BetaHead(nn.Module):
    """α, β = softplus(x) + 1 (§4), so that α, β ≥ 1 and the density is unimodal and bounded."""

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a, b = x.chunk(2, dim=-1)
        return F.softplus(a) + 1.0, F.softplus(b) + 1.0


class BetaMixtureHead(nn.Module):
    """Mixture logits and α, β = softplus(x) + 1 (§4) for each of K joint Beta components.

    The ``K·(1 + 2·d)`` inputs are read as ``[logits (K) | α pre-activations (K·d) | β (K·d)]``.
    Component k's pre-activations are shifted by ``+oₖ`` (α) and ``−oₖ`` (β), with
    oₖ = ``spread``·(2k/(K − 1) − 1), a fixed offset from −spread to +spread: without it a
    network whose last layer starts at 0 (as :func:`~beta_rl.models.linear_readout` does) would
    start with K identical components, whose gradients are identical too, so they could never
    part. With it, component 0 starts skewed towards ``low`` and component K − 1 towards ``high``
    (means ≈ 0.36 and 0.64 of the range for K = 2 and ``spread`` = 1), the mixture symmetric about
    the centre; the network's own bias can undo the offset. K = 1: no offset, :class:`BetaHead`.

    Args:
        components: K ≥ 1.
        action_dim: d.
        spread: the largest offset (1.0).
    """

    def __init__(self, components: int, action_dim: int, spread: float = 1.0) -> None:
        super().__init__()
        self.components, self.action_dim = components, action_dim
        offset = (
            spread * torch.linspace(-1.0, 1.0, components) if components > 1 else torch.zeros(1)
        )
        self.register_buffer("offset", offset[:, None])  # [K, 1]: the same for every dimension

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        k, d = self.components, self.action_dim
        if x.shape[-1] != k * (1 + 2 * d):
            raise ValueError(
                f"BetaMixtureHead got {x.shape[-1]} inputs; K={k} components in d={d} dimensions "
                f"need K·(1 + 2·d) = {k * (1 + 2 * d)} (see head_size)"
            )
        logits, a, b = x.split([k, k * d, k * d], dim=-1)
        a = a.unflatten(-1, (k, d)) + self.offset
        b = b.unflatten(-1, (k, d)) - self.offset
        return logits, F.softplus(a) + 1.0, F.softplus(b) + 1.0


class GaussianHead(nn.Module):
    """μ and σ of a Gaussian, in units of the half-range h around the interval's centre c.

    μ = c + h·x₁ (a linear output, §4). With ``sigma="softplus"`` the network models the
    *variance*, as §4 says: σ² = h²·(softplus(x₂ + s₀) + 1e-8). With ``sigma="tanh"`` σ is squashed
    into [1e-4, h] (the ACER setting of §4.2): σ = 1e-4 + (h − 1e-4)·(tanh(x₂ + s₀) + 1)/2. Working
    in units of h gives the same network and learning rate the same meaning on every task.

    The fixed offset s₀ sets the initial σ of a network whose output starts at 0 (as
    :func:`~beta_rl.models.linear_readout` does): ``sigma_init`` = σ/h at x₂ = 0. ``None`` keeps
    s₀ = 0, i.e. σ/h = √softplus(0) ≈ 0.83 (softplus) or ≈ 0.5 (tanh).

    Args:
        center: c, shape ``[d]``.
        half_range: h, shape ``[d]``.
        sigma: ``"softplus"`` or ``"tanh"``.
        sigma_init: σ/h at x₂ = 0, in (0, ∞) for softplus and in (1e-4/h, 1) for tanh; or None.
    """

    def __init__(
        self,
        center: torch.Tensor,
        half_range: torch.Tensor,
        sigma: str = "softplus",
        sigma_init: float | None = None,
    ):
        super().__init__()
        if sigma not in SIGMA_MODES:
            raise ValueError(f"sigma={sigma!r}; allowed: {', '.join(SIGMA_MODES)}")
        self.sigma = sigma
        self.register_buffer("center", center.clone())
        self.register_buffer("half_range", half_range.clone())
        self.register_buffer("offset", sigma_offset(sigma, sigma_init, half_range))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m, s = x.chunk(2, dim=-1)
        s = s + self.offset
        loc = self.center + self.half_range * m
        if self.sigma == "softplus":
            scale = self.half_range * (F.softplus(s) + VAR_MIN).sqrt()
        else:
            scale = SIGMA_MIN + (self.half_range - SIGMA_MIN) * (torch.tanh(s) + 1.0) / 2.0
        return loc, scale


def sigma_offset(sigma: str, sigma_init: float | None, half_range: torch.Tensor) -> torch.Tensor:
    """The pre-activation offset s₀ of :class:`GaussianHead` that gives σ = ``sigma_init``·h at
    a zero network output (0 for ``sigma_init=None``), shape of ``half_range``.

    Raises:
        ConfigError: for a ``sigma_init`` the σ parametrisation cannot reach.
    """
    zero = torch.zeros_like(half_range, dtype=torch.float32)
    if sigma_init is None:
        return zero
    r = float(sigma_init)
    if sigma == "softplus":
        if not r > 0:
            raise ConfigError(
                f"dist.sigma_init={sigma_init}: must be > 0 (σ/h) with sigma=softplus"
            )
        v = torch.tensor(r * r - VAR_MIN, dtype=torch.float64).clamp_min(1e-12)
        return zero + (v + torch.log(-torch.expm1(-v))).float()  # softplus⁻¹(r² − 1e-8)
    lowest = float((SIGMA_MIN / half_range).max())
    if not lowest < r < 1:
        raise ConfigError(
            f"dist.sigma_init={sigma_init}: must be in ({lowest:.3g}, 1) (σ/h) with sigma=tanh"
        )
    h = half_range.double()
    u = 2 * (r * h - SIGMA_MIN) / (h - SIGMA_MIN) - 1  # tanh(s₀)
    return torch.atanh(u).float()


def param_keys(dist: str) -> tuple[str, ...]:
    """The TensorDict keys of a distribution's parameter tensors (see the module docstring)."""
    if dist == "beta_mixture":
        return ("logits", "alpha", "beta")
    return ("alpha", "beta") if dist == "beta" else ("loc", "scale")


def _components(value: Any) -> int:
    """``dist.components`` as a positive int, or a one-line ``ConfigError``."""
    ok = isinstance(value, int) and not isinstance(value, bool)
    if isinstance(value, float) and value.is_integer():
        ok, value = True, int(value)
    if not ok or value < 1:
        raise ConfigError(f"dist.components={value}: must be an integer >= 1")
    return value


def head_size(dist_cfg: Mapping[str, Any], action_dim: int) -> int:
    """The number of network outputs the head of a ``dist`` config reads: ``2·d``, or
    ``K·(1 + 2·d)`` for ``beta_mixture`` (K logits, then K·d α and K·d β pre-activations).

    Args:
        dist_cfg: a ``dist`` config group (``name``, and ``components`` for a mixture), or any
            mapping with those keys.
        action_dim: d.

    Raises:
        ConfigError: for a mixture whose ``components`` is not a positive integer.
    """
    if dist_cfg["name"] == "beta_mixture":
        k = _components(dist_cfg.get("components", DEFAULT_COMPONENTS))
        return k * (1 + 2 * action_dim)
    return 2 * action_dim


def action_bounds(action_spec: TensorSpec, dist: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension ``low``/``high`` of a bounded continuous action spec, or a ``ConfigError``."""
    if not isinstance(action_spec, Bounded) or not action_spec.domain == "continuous":
        raise ConfigError(
            f"dist={dist} needs a bounded continuous action space; this environment's action spec "
            f"is {type(action_spec).__name__}; allowed: environments with Box actions of finite "
            "bounds"
        )
    low = action_spec.space.low.reshape(-1, action_spec.shape[-1])[0]
    high = action_spec.space.high.reshape(-1, action_spec.shape[-1])[0]
    if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
        raise ConfigError(
            f"dist={dist} needs finite action bounds with low < high; got low={low.tolist()}, "
            f"high={high.tolist()}"
        )
    return low, high


def make_actor(
    network: nn.Module,
    action_spec: TensorSpec,
    dist: str = "beta",
    *,
    clip: str = "env",
    sigma: str = "softplus",
    in_keys: list[str] | None = None,
    components: int = DEFAULT_COMPONENTS,
    sigma_init: float | None = None,
) -> ProbabilisticActor:
    """Build a ``ProbabilisticActor`` for one of :data:`ALL_DISTS`.

    Args:
        network: maps the observation(s) to :func:`head_size` real outputs (``2·d``, d = action
            dimension; ``K·(1 + 2·d)`` for ``beta_mixture``).
        action_spec: the environment's (bounded, continuous) action spec; gives the bounds.
        dist: one of :data:`ALL_DISTS`.
        clip: for ``dist="gaussian"``, the §3.2 approach: ``"env"`` (1) or ``"action"`` (2).
        sigma: for Gaussian-like dists, ``"softplus"`` (σ² = softplus, §4) or ``"tanh"`` (§4.2).
        in_keys: the TensorDict keys the network reads; default ``["observation"]``.
        components: K, for ``dist="beta_mixture"``.
        sigma_init: for Gaussian-like dists, σ/h at a zero network output (see
            :class:`GaussianHead`); None: the parametrisation's own value at 0.

    Returns:
        An actor writing the parameter keys (:func:`param_keys`), ``action`` and
        ``action_log_prob``; it samples by default and uses ``deterministic_sample`` (the mean;
        for a mixture the heaviest component's mean) under ``ExplorationType.DETERMINISTIC``.

    Raises:
        ConfigError: for an unknown option, or an action space the distribution cannot serve.
    """
    if dist not in ALL_DISTS:
        raise ConfigError(f"dist={dist}; allowed: {', '.join(ALL_DISTS)}")
    if clip not in CLIP_MODES:
        raise ConfigError(f"dist.clip={clip}; allowed: {', '.join(CLIP_MODES)}")
    if sigma not in SIGMA_MODES:
        raise ConfigError(f"dist.sigma={sigma}; allowed: {', '.join(SIGMA_MODES)}")
    low, high = action_bounds(action_spec, dist)
    keys = param_keys(dist)
    dist_kwargs: Mapping[str, Any] = {"low": low, "high": high}
    if dist == "beta":
        head: nn.Module = BetaHead()
        dist_class: type = ScaledBeta
        dist_in_keys = {"concentration1": keys[0], "concentration0": keys[1]}
    elif dist == "beta_mixture":
        head = BetaMixtureHead(_components(components), low.shape[-1])
        dist_class = BetaMixture
        dist_in_keys = {"logits": keys[0], "concentration1": keys[1], "concentration0": keys[2]}
    else:
        dist_in_keys = {"loc": keys[0], "scale": keys[1]}
        if dist == "tanh_normal":
            # TanhNormal squashes a Gaussian on the pre-tanh scale: centre 0, unit half-range.
            head = GaussianHead(torch.zeros_like(low), torch.ones_like(low), sigma, sigma_init)
            dist_class = TanhNormal
        else:
            head = GaussianHead((high + low) / 2, (high - low) / 2, sigma, sigma_init)
            dist_class = BoundedNormal if dist == "gaussian" else TruncatedNormal
            if dist == "gaussian":
                dist_kwargs = {**dist_kwargs, "clip": clip}
    module = TensorDictModule(
        Chain(network, head),
        in_keys=in_keys or ["observation"],
        out_keys=list(keys),
    )
    return ProbabilisticActor(
        module,
        in_keys=dist_in_keys,
        out_keys=["action"],
        spec=action_spec,
        distribution_class=dist_class,
        distribution_kwargs=dict(dist_kwargs),
        return_log_prob=True,
        log_prob_key="action_log_prob",
        default_interaction_type=InteractionType.RANDOM,
        cache_dist=False,
    )
