"""Distribution heads, the registry of policy families, and the actor factory.

A network ends in a linear layer with ``2·d`` outputs (d = action dimension; ``K·(1 + 2·d)`` for a
mixture of K Betas, see :func:`head_size`); a head turns those into the distribution's parameters
(§4: "the last two layers output two |A|-dimensional real vectors"), and :func:`make_actor` wraps
network + head in a TorchRL ``ProbabilisticActor`` whose output TensorDict holds the parameters,
the action and its log-prob, so that a loss can rebuild the behaviour distribution from stored
data.

Each ``dist`` option is one :class:`PolicyFamily` in :data:`FAMILIES`, keyed by ``dist.name``: its
head, its distribution class, the TensorDict keys of its parameters, the statistics it logs, the
options it reads and their checks. :func:`make_actor`, :func:`param_keys`, :func:`head_size`,
:func:`check_dist` and :func:`~beta_rl.trainers.common.policy_metrics` read the family and do
not branch on its name, so a new distribution is one entry here (or :func:`register_family` from
user code) and one ``conf/dist/<name>.yaml``.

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

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
    interaction_type,
)
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded, TensorSpec
from torchrl.modules import ProbabilisticActor, TanhNormal, TruncatedNormal

from beta_rl import checks
from beta_rl.arguments import (
    DEFAULT_COMPONENTS,
    DIST_OPTIONS,
    OPTIONS,
    SIGMA_MODES,
    check_dist_options,
)
from beta_rl.distributions import BetaMixture, BoundedNormal, ScaledBeta
from beta_rl.errors import ConfigError
from beta_rl.models import Chain

__all__ = [
    "ALL_DISTS",
    "DISTS",
    "FAMILIES",
    "MIXTURE_DISTS",
    "OPTIONS",
    "SIGMA_MODES",
    "BetaHead",
    "BetaMixtureHead",
    "GaussianHead",
    "PolicyFamily",
    "SamplingPolicy",
    "action_bounds",
    "head_size",
    "make_actor",
    "mean_of",
    "param_keys",
    "policy_family",
    "register_family",
    "two_vectors",
    "check_dist",
]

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


# --- Policy families: one per ``dist`` option --------------------------------------------------


def two_vectors(options: Mapping[str, Any], action_dim: int) -> int:
    """``2·d`` network outputs: two ``d``-dimensional parameter vectors (§4)."""
    return 2 * action_dim


def mean_of(key: str) -> Callable[[TensorDictBase], torch.Tensor]:
    """A statistic for :attr:`PolicyFamily.statistics`: the batch mean of a parameter."""

    def mean(batch: TensorDictBase) -> torch.Tensor:
        return batch[key].mean()

    return mean


@dataclass(frozen=True, eq=False)
class PolicyFamily:
    """Everything the library knows about one ``dist`` option.

    Attributes:
        name: ``dist.name``; its config group is ``conf/dist/<name>.yaml``.
        distribution: the ``torch.distributions.Distribution`` class of the actor, called with the
            parameters (by :attr:`arguments`), ``low``, ``high`` and the :attr:`passed` options.
        head: ``(low, high, options) -> nn.Module``, the module that turns the network's outputs
            into the parameter tensors, in :attr:`arguments` order; ``options`` maps each of
            :attr:`options` to its checked value.
        arguments: the distribution's constructor argument → the TensorDict key of its parameter,
            in the head's output order.
        statistics: ``policy/<name>`` → its value on a collected batch
            (:func:`~beta_rl.trainers.common.policy_metrics`), in logging order.
        options: the :data:`OPTIONS` this family reads; a config setting any other is an error.
        passed: those of :attr:`options` the distribution takes as keywords too.
        outputs: ``(options, d) -> int``, the number of network outputs the head reads.
    """

    name: str
    distribution: type
    head: Callable[[torch.Tensor, torch.Tensor, Mapping[str, Any]], nn.Module]
    arguments: Mapping[str, str]
    statistics: Mapping[str, Callable[[TensorDictBase], torch.Tensor]]
    options: tuple[str, ...] = ()
    passed: tuple[str, ...] = ()
    outputs: Callable[[Mapping[str, Any], int], int] = two_vectors

    @property
    def keys(self) -> tuple[str, ...]:
        """The TensorDict keys of the parameter tensors, in the head's output order."""
        return tuple(self.arguments.values())

    def check_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        """The options given for this family (``None``: the default), checked.

        Raises:
            ConfigError: for an option this family does not read, or a bad value of one it does.
        """
        return check_dist_options(self.name, self.options, options)


def _beta_head(low: torch.Tensor, high: torch.Tensor, options: Mapping[str, Any]) -> nn.Module:
    return BetaHead()


def _mixture_head(low: torch.Tensor, high: torch.Tensor, options: Mapping[str, Any]) -> nn.Module:
    return BetaMixtureHead(options["components"], low.shape[-1])


def _bounded_gaussian_head(
    low: torch.Tensor, high: torch.Tensor, options: Mapping[str, Any]
) -> nn.Module:
    """μ and σ in units of the half-range around the interval's centre."""
    return GaussianHead((high + low) / 2, (high - low) / 2, options["sigma"], options["sigma_init"])


def _pre_tanh_gaussian_head(
    low: torch.Tensor, high: torch.Tensor, options: Mapping[str, Any]
) -> nn.Module:
    """TanhNormal squashes a Gaussian on the pre-tanh scale: centre 0, unit half-range."""
    return GaussianHead(
        torch.zeros_like(low), torch.ones_like(low), options["sigma"], options["sigma_init"]
    )


def _mixture_outputs(options: Mapping[str, Any], action_dim: int) -> int:
    """``K·(1 + 2·d)``: K logits, then K·d α and K·d β pre-activations."""
    components = checks.integer(1)("dist.components", options.get("components", DEFAULT_COMPONENTS))
    return components * (1 + 2 * action_dim)


def _max_weight(batch: TensorDictBase) -> torch.Tensor:
    """The mean weight of a mixture's heaviest component: 1/K (even) to 1 (one has it all)."""
    return batch["logits"].softmax(-1).amax(-1).mean()


_BETA_STATS = {"alpha": mean_of("alpha"), "beta": mean_of("beta")}
_NORMAL_STATS = {"mu": mean_of("loc"), "sigma": mean_of("scale")}
_NORMAL_ARGS = {"loc": "loc", "scale": "scale"}

#: Every policy family, by ``dist.name`` (the order of ``beta-rl --help`` and :data:`ALL_DISTS`).
FAMILIES: dict[str, PolicyFamily] = {
    family.name: family
    for family in (
        # The Beta policy (§3.3): α, β = softplus(x) + 1 (§4), rescaled to the bounds.
        PolicyFamily(
            name="beta",
            distribution=ScaledBeta,
            head=_beta_head,
            arguments={"concentration1": "alpha", "concentration0": "beta"},
            statistics=_BETA_STATS,
        ),
        # The Gaussian (§3.1), clipped by the env (§3.2 approach 1) or in the action (approach 2).
        PolicyFamily(
            name="gaussian",
            distribution=BoundedNormal,
            head=_bounded_gaussian_head,
            arguments=_NORMAL_ARGS,
            statistics=_NORMAL_STATS,
            options=DIST_OPTIONS["gaussian"],
            passed=("clip",),
        ),
        # Extra baselines: TorchRL's Gaussian squashed by tanh, and renormalized on the bounds.
        PolicyFamily(
            name="tanh_normal",
            distribution=TanhNormal,
            head=_pre_tanh_gaussian_head,
            arguments=_NORMAL_ARGS,
            statistics=_NORMAL_STATS,
            options=DIST_OPTIONS["tanh_normal"],
        ),
        PolicyFamily(
            name="truncated_normal",
            distribution=TruncatedNormal,
            head=_bounded_gaussian_head,
            arguments=_NORMAL_ARGS,
            statistics=_NORMAL_STATS,
            options=DIST_OPTIONS["truncated_normal"],
        ),
        # A mixture of K Betas (Chapter 5's future work).
        PolicyFamily(
            name="beta_mixture",
            distribution=BetaMixture,
            head=_mixture_head,
            arguments={"logits": "logits", "concentration1": "alpha", "concentration0": "beta"},
            statistics={**_BETA_STATS, "max_weight": _max_weight},
            options=DIST_OPTIONS["beta_mixture"],
            outputs=_mixture_outputs,
        ),
    )
}

#: The built-in families with two ``d``-dimensional parameter vectors (a ``2·d``-output network).
DISTS = tuple(name for name, family in FAMILIES.items() if family.outputs is two_vectors)
#: The built-in families with another layout (mixtures, Chapter 5), see :func:`head_size`.
MIXTURE_DISTS = tuple(name for name in FAMILIES if name not in DISTS)
#: Every built-in ``dist`` option (families added by :func:`register_family` are in FAMILIES).
ALL_DISTS = (*DISTS, *MIXTURE_DISTS)


def register_family(family: PolicyFamily, *, replace: bool = False) -> PolicyFamily:
    """Add a policy family, so that :func:`make_actor` and a config's ``dist.name`` know it (the
    CLI also needs its ``conf/dist/<name>.yaml``).

    Raises:
        ValueError: if the name is taken and ``replace`` is False.
    """
    if family.name in FAMILIES and not replace:
        raise ValueError(f"a policy family named {family.name!r} is already registered")
    FAMILIES[family.name] = family
    return family


def policy_family(dist: str, key: str = "dist") -> PolicyFamily:
    """The family of ``dist``, or a one-line ``ConfigError`` that names ``key``."""
    family = FAMILIES.get(dist) if isinstance(dist, str) else None
    if family is None:
        raise ConfigError(f"{key}={dist}; allowed: {', '.join(FAMILIES)}")
    return family


def check_dist(dist: str, options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A known family and the options it reads, checked (``None`` values dropped: defaults).

    Raises:
        ConfigError: one line naming the bad value (``dist=...`` or ``dist.<option>=...``) and
            what is allowed.
    """
    return policy_family(dist).check_options(dict(options or {}))


def param_keys(dist: str) -> tuple[str, ...]:
    """The TensorDict keys of a distribution's parameter tensors (see the module docstring)."""
    return policy_family(dist).keys


def head_size(dist: str, action_dim: int, options: Mapping[str, Any] | None = None) -> int:
    """The number of network outputs the head of ``dist`` reads: ``2·d``, or ``K·(1 + 2·d)`` for
    ``beta_mixture`` (K logits, then K·d α and K·d β pre-activations; K = ``components``).

    Raises:
        ConfigError: for an unknown family, or a mixture whose ``components`` is not a positive
            integer.
    """
    return policy_family(dist).outputs(dict(options or {}), action_dim)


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
    """Build a ``ProbabilisticActor`` for one of the :data:`FAMILIES` (:data:`ALL_DISTS` and any
    added by :func:`register_family`). Each option is checked and used only by the families that
    read it (:attr:`PolicyFamily.options`); the others ignore it.

    Args:
        network: maps the observation(s) to :func:`head_size` real outputs (``2·d``, d = action
            dimension; ``K·(1 + 2·d)`` for ``beta_mixture``).
        action_spec: the environment's (bounded, continuous) action spec; gives the bounds.
        dist: a key of :data:`FAMILIES`.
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
    family = policy_family(dist)
    given = {"clip": clip, "sigma": sigma, "sigma_init": sigma_init, "components": components}
    options = {key: OPTIONS[key](given[key], given) for key in family.options}
    low, high = action_bounds(action_spec, dist)
    module = TensorDictModule(
        Chain(network, family.head(low, high, options)),
        in_keys=in_keys or ["observation"],
        out_keys=list(family.keys),
    )
    return ProbabilisticActor(
        module,
        in_keys=dict(family.arguments),
        out_keys=["action"],
        spec=action_spec,
        distribution_class=family.distribution,
        distribution_kwargs={"low": low, "high": high, **{k: options[k] for k in family.passed}},
        return_log_prob=True,
        log_prob_key="action_log_prob",
        default_interaction_type=InteractionType.RANDOM,
        cache_dist=False,
    )


class SamplingPolicy(TensorDictModuleBase):
    """What ``actor`` (from :func:`make_actor`) writes when it samples, computed with one call of
    its network and none of TorchRL's per-call TensorDict machinery: the collectors' policy. A
    collector steps the policy once per batched env step, where that machinery cost more than
    the network (0.3-1 ms a call, benchmarks/RESULTS.md). It writes the same entries (the
    parameter keys, ``action`` and its log-prob), drawn the same way: the distribution's
    ``rsample_and_log_prob`` (``sample_and_log_prob``) where it has one, else ``rsample()``
    (``sample()``) and ``log_prob``, as ``ProbabilisticTensorDictModule`` does, so that a seed
    gives the actor's draws. Under any exploration type other than ``RANDOM`` it calls
    ``actor``. The actor is its only submodule: the parameters, their state dict and the
    collectors' weight updates are the actor's.
    """

    def __init__(self, actor: ProbabilisticActor) -> None:
        super().__init__()
        nets = [
            m
            for m in actor.modules()
            if isinstance(m, TensorDictModule)
            and not isinstance(m, (ProbabilisticTensorDictModule, TensorDictSequential))
        ]
        dists = [m for m in actor.modules() if isinstance(m, ProbabilisticTensorDictModule)]
        if len(nets) != 1 or len(dists) != 1:
            raise ValueError("SamplingPolicy: an actor of make_actor's layout is needed")
        net, dist = nets[0], dists[0]
        self.actor = actor
        #: The actor's network (observations to the parameters' tensors); held inside ``actor``,
        #: not registered a second time.
        object.__setattr__(self, "network", net.module)
        self.in_keys = list(net.in_keys)
        self._param_keys = list(net.out_keys)
        self._arguments = [
            (name, self._param_keys.index(key))
            for name, key in zip(dist.dist_keys, dist.in_keys, strict=True)
        ]
        self._dist_class = dist.distribution_class
        self._dist_kwargs = dict(dist.distribution_kwargs or {})
        (self._action_key,) = dist.dist_sample_keys
        self._log_prob_key = dist.log_prob_key
        self.out_keys = [*self._param_keys, self._action_key, self._log_prob_key]

    def distribution(self, outputs) -> torch.distributions.Distribution:  # noqa: ANN001
        """The actor's distribution for :attr:`network`'s ``outputs`` (a tensor or a tuple, in
        the order of the parameter keys)."""
        out = outputs if isinstance(outputs, tuple) else (outputs,)
        return self._dist_class(
            **{name: out[i] for name, i in self._arguments}, **self._dist_kwargs
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if (interaction_type() or InteractionType.RANDOM) is not InteractionType.RANDOM:
            return self.actor(tensordict)
        out = self.network(*(tensordict.get(key) for key in self.in_keys))
        out = out if isinstance(out, tuple) else (out,)
        dist = self.distribution(out)
        joint = "rsample_and_log_prob" if dist.has_rsample else "sample_and_log_prob"
        if callable(getattr(type(dist), joint, None)):
            action, log_prob = getattr(dist, joint)(torch.Size(()))
        else:
            action = dist.rsample() if dist.has_rsample else dist.sample()
            log_prob = dist.log_prob(action)
        for key, value in zip(self._param_keys, out, strict=True):
            tensordict.set(key, value)
        tensordict.set(self._action_key, action)
        tensordict.set(self._log_prob_key, log_prob)
        return tensordict
