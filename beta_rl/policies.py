"""Distribution heads and the actor factory.

A network ends in a linear layer with ``2·d`` outputs (d = action dimension); a head turns those
into the distribution's parameters (§4: "the last two layers output two |A|-dimensional real
vectors"), and :func:`make_actor` wraps network + head in a TorchRL ``ProbabilisticActor`` whose
output TensorDict holds the parameters, the action and its log-prob, so that a loss can rebuild the
behaviour distribution from stored data.

Parameter keys in the TensorDict:

=================  ===================  ==================================================
``dist``           keys                 distribution
=================  ===================  ==================================================
beta               ``alpha``, ``beta``  :class:`~beta_rl.distributions.ScaledBeta`
gaussian           ``loc``, ``scale``   :class:`~beta_rl.distributions.BoundedNormal`
tanh_normal        ``loc``, ``scale``   ``torchrl.modules.TanhNormal``
truncated_normal   ``loc``, ``scale``   ``torchrl.modules.TruncatedNormal``
=================  ===================  ==================================================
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

from beta_rl.distributions import CLIP_MODES, BoundedNormal, ScaledBeta
from beta_rl.errors import ConfigError
from beta_rl.models import Chain

__all__ = ["DISTS", "SIGMA_MODES", "BetaHead", "GaussianHead", "make_actor", "param_keys"]

DISTS = ("beta", "gaussian", "tanh_normal", "truncated_normal")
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


class GaussianHead(nn.Module):
    """μ and σ of a Gaussian, in units of the half-range h around the interval's centre c.

    μ = c + h·x₁ (a linear output, §4). With ``sigma="softplus"`` the network models the
    *variance*, as §4 says: σ² = h²·(softplus(x₂) + 1e-8). With ``sigma="tanh"`` σ is squashed into
    [1e-4, h] (the ACER setting of §4.2): σ = 1e-4 + (h − 1e-4)·(tanh(x₂) + 1)/2. Working in units of
    h gives the same network and learning rate the same meaning on every task.

    Args:
        center: c, shape ``[d]``.
        half_range: h, shape ``[d]``.
        sigma: ``"softplus"`` or ``"tanh"``.
    """

    def __init__(self, center: torch.Tensor, half_range: torch.Tensor, sigma: str = "softplus"):
        super().__init__()
        if sigma not in SIGMA_MODES:
            raise ValueError(f"sigma={sigma!r}; allowed: {', '.join(SIGMA_MODES)}")
        self.sigma = sigma
        self.register_buffer("center", center.clone())
        self.register_buffer("half_range", half_range.clone())

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m, s = x.chunk(2, dim=-1)
        loc = self.center + self.half_range * m
        if self.sigma == "softplus":
            scale = self.half_range * (F.softplus(s) + VAR_MIN).sqrt()
        else:
            scale = SIGMA_MIN + (self.half_range - SIGMA_MIN) * (torch.tanh(s) + 1.0) / 2.0
        return loc, scale


def param_keys(dist: str) -> tuple[str, str]:
    """The TensorDict keys of a distribution's two parameter vectors."""
    return ("alpha", "beta") if dist == "beta" else ("loc", "scale")


def action_bounds(action_spec: TensorSpec, dist: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension ``low``/``high`` of a bounded continuous action spec, or a ``ConfigError``."""
    if not isinstance(action_spec, Bounded) or not action_spec.domain == "continuous":
        raise ConfigError(
            f"dist={dist} needs a bounded continuous action space; this environment's action spec "
            f"is {type(action_spec).__name__}"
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
) -> ProbabilisticActor:
    """Build a ``ProbabilisticActor`` for one of :data:`DISTS`.

    Args:
        network: maps the observation(s) to ``2·d`` real outputs (d = action dimension).
        action_spec: the environment's (bounded, continuous) action spec; gives the bounds.
        dist: one of :data:`DISTS`.
        clip: for ``dist="gaussian"``, the §3.2 approach: ``"env"`` (1) or ``"action"`` (2).
        sigma: for Gaussian-like dists, ``"softplus"`` (σ² = softplus, §4) or ``"tanh"`` (§4.2).
        in_keys: the TensorDict keys the network reads; default ``["observation"]``.

    Returns:
        An actor writing the parameter keys (:func:`param_keys`), ``action`` and
        ``action_log_prob``; it samples by default and uses ``deterministic_sample`` (the mean)
        under ``ExplorationType.DETERMINISTIC``.

    Raises:
        ConfigError: for an unknown option, or an action space the distribution cannot serve.
    """
    if dist not in DISTS:
        raise ConfigError(f"dist={dist}; allowed: {', '.join(DISTS)}")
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
    else:
        dist_in_keys = {"loc": keys[0], "scale": keys[1]}
        if dist == "tanh_normal":
            # TanhNormal squashes a Gaussian on the pre-tanh scale: centre 0, unit half-range.
            head = GaussianHead(torch.zeros_like(low), torch.ones_like(low), sigma)
            dist_class = TanhNormal
        else:
            head = GaussianHead((high + low) / 2, (high - low) / 2, sigma)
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
