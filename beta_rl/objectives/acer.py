"""Actor-Critic with Experience Replay for continuous actions (Wang et al. 2016, Algorithm 3) as a
TorchRL ``LossModule`` (thesis §4.2, off-policy).

No maintained library has a continuous ACER that works with any policy distribution; this one
only asks the policy for ``log_prob``, ``sample`` and a KL divergence, so it serves ScaledBeta and
every Gaussian variant alike. The pieces, as small named functions:

* :func:`retrace_targets`: the Retrace target Q^ret over stored trajectory segments, with
  truncated ratios cᵢ = λ·min(1, ρᵢ^(1/d)); with cᵢ = 1 the same recursion gives Q^opc.
* :func:`trust_region_projection`: z* = g − max(0, (kᵀg − δ)/‖k‖²)·k, ACER's efficient trust
  region, applied per sample in the space of the distribution statistics φ (α, β or μ, σ).

:class:`ACERLoss` strings them together with a stochastic dueling network (SDN) critic
Q̃(s, a) = V(s) + A(s, a) − (1/n)·Σᵢ A(s, uᵢ), uᵢ ~ π(·|s).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictParams,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from beta_rl.objectives.acer_kernels import policy_terms

__all__ = [
    "OUT_KEYS",
    "ACERLoss",
    "retrace_targets",
    "truncated_importance_weights",
    "trust_region_projection",
]


def retrace_targets(
    rewards: torch.Tensor,
    q_values: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    traces: torch.Tensor,
    terminated: torch.Tensor,
    done: torch.Tensor,
    *,
    gamma: float,
) -> torch.Tensor:
    """The Retrace target Q^ret of every step of trajectory segments (Wang et al. 2016, eq. 5 and
    Algorithm 3), all inputs of shape ``[..., T]`` with time last.

    Backwards from the segment's end:
    Q^ret_t = r_t + γ·(c_{t+1}·(Q^ret_{t+1} − Q̃_{t+1}) + V_{t+1}), where the bracket is replaced
    by the bootstrap ``next_values[t]`` = V(s_{t+1}) at the segment's last step and where an
    episode ends at t: V(s_{t+1}) of the final observation after a truncation (a time limit), 0
    after a termination.

    Args:
        rewards: r_t.
        q_values: Q̃(s_t, a_t).
        values: V(s_t).
        next_values: V(s_{t+1}) (the episode's final observation where it ended at t).
        traces: c_t (λ·min(1, ρ_t^(1/d)) for Retrace; 1 for Q^opc).
        terminated: the episode terminated at t (no bootstrap).
        done: the episode ended at t (terminated or truncated).
        gamma: the discount γ.

    Returns:
        Q^ret, shape ``[..., T]``.
    """
    # Written as the linear recurrence Q_t = a_t + b_t·Q_{t+1} (b_t = 0 where the recursion is
    # cut) and solved in closed form, Q_t = Σ_{s≥t} (Π_{t≤j<s} b_j)·a_s, with T×T products
    # instead of a Python loop over time: segments are short and the loop dominated an update.
    # What the recursion does not read is masked out (torch.where) rather than multiplied by 0,
    # since 0·∞ = NaN: a terminated step's bootstrap, Q̃_{t+1} behind a zero trace, and every
    # a_s beyond a cut or a zero trace (else one non-finite value anywhere in a segment would
    # turn every earlier step into NaN, even across an episode's end).
    steps = rewards.shape[-1]
    cut = done.clone()
    cut[..., -1] = True  # the segment's end bootstraps like a truncation
    bootstrap = torch.where(terminated, torch.zeros_like(next_values), next_values)
    zero = torch.zeros_like(rewards[..., :1])
    shift = lambda x: torch.cat([x[..., 1:], zero], -1)  # noqa: E731  x_{t+1}
    next_traces = shift(traces)
    correction = torch.where(next_traces == 0, zero, next_traces * shift(q_values))
    a = rewards + gamma * torch.where(cut, bootstrap, shift(values) - correction)
    b = gamma * torch.where(cut, zero, next_traces)
    # C[t, s] = Π_{j=t..s} b_j for s ≥ t (the factors with j < t replaced by 1).
    upper = torch.ones(steps, steps, dtype=torch.bool, device=b.device).triu()
    factors = torch.where(upper, b.unsqueeze(-2), torch.ones_like(b).unsqueeze(-2))
    prods = factors.cumprod(-1)
    weights = torch.cat([torch.ones_like(prods[..., :1]), prods[..., :-1]], -1) * upper
    terms = weights * a.unsqueeze(-2)
    return torch.where(weights == 0, torch.zeros_like(terms), terms).sum(-1)


def trust_region_projection(g: torch.Tensor, k: torch.Tensor, delta: float) -> torch.Tensor:
    """ACER's efficient trust region (Wang et al. 2016, eq. 12), per sample.

    z* = g − max(0, (kᵀg − δ)/‖k‖²)·k solves min ½‖g − z‖² subject to kᵀz ≤ δ, where
    k = ∇_φ KL(π_avg‖π_φ). ``g`` and ``k`` have shape ``[..., P]`` (P the concatenated
    distribution statistics of one sample).
    """
    excess = ((k * g).sum(-1) - delta).clamp_min(0.0)
    coef = excess / (k * k).sum(-1).clamp_min(1e-12)
    return g - coef.unsqueeze(-1) * k


def truncated_importance_weights(
    rho: torch.Tensor, rho_prime: torch.Tensor, truncation: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The weights of ACER's policy gradient (Wang et al. 2016, eq. 7): ``min(c, ρ)`` for the
    sampled action a ~ μ and the bias correction ``[1 − c/ρ′]₊`` for a′ ~ π.

    Together they are unbiased: E_μ[min(c, ρ)·f(a)] + E_π[[1 − c/ρ′]₊·f(a′)] = E_π[f(a)] for any
    f; the correction vanishes where ρ′ ≤ c.
    """
    return rho.clamp(max=truncation), (1.0 - truncation / rho_prime).clamp_min(0.0)


class ACERLoss(LossModule):
    """ACER's policy and critic losses on a batch of trajectory segments ``[..., T]``.

    ``forward`` returns:

    * ``loss_objective``: −mean(φ · z*) with z* the trust-region-projected gradient of the policy
      objective with respect to the distribution statistics φ (held fixed): back-propagating it
      moves the actor's parameters along ∂φ/∂θ · z* (Algorithm 3's dθ). Its value is not the
      objective; read ``policy_objective`` for that.
    * ``loss_critic``: ½(Q^ret − Q̃(s, a))² + ½(V^target − V(s))² with
      V^target = min(1, ρ)(Q^ret − Q̃(s, a)) + V(s) (both targets detached).
    * detached diagnostics: ``policy_objective`` (truncated importance-weighted term + bias
      correction + entropy bonus), ``kl_average`` (mean KL(π_avg‖π)), ``entropy``, ``rho``
      (mean ρ), ``rho_truncated`` (fraction with ρ > c), ``bias_correction`` (mean
      [1 − c/ρ′]₊), ``trust_region_active`` (fraction of samples projected), ``q_retrace``
      (mean Q^ret).

    The policy gradient per step (Algorithm 3):
    g = min(c, ρ)·∇_φ log π(a|φ)·(Q^opc − V) + [1 − c/ρ′]₊·(Q̃(s, a′) − V)·∇_φ log π(a′|φ)
    + c_H·∇_φ H[π], with a′ ~ π, ρ′ = π(a′)/μ(a′); k = ∇_φ KL(π_avg‖π_φ). Importance ratios use
    the behaviour distribution μ rebuilt from the statistics stored at collection time and its
    stored log-prob, never the current policy.

    The work is done by :meth:`core`, a function of the batch's tensors (:meth:`tensors`) that
    calls the networks as the plain modules inside the ``TensorDictModule``\\ s (the very
    ``Parameter`` objects of ``*_network_params``), with few and large calls: V(s_t) and
    V(s_{t+1}) in one call (vector observations), A(s, ·) of [u₁..uₙ, a, a′] in one call (its
    encoder once per state), Q^ret and Q^opc in one Retrace evaluation, g and k from
    :mod:`~beta_rl.objectives.acer_kernels` (closed forms for ScaledBeta and BoundedNormal, else
    one ``autograd.grad`` through the distributions). ``torch.func.functional_call`` over
    :attr:`functional_module` runs the same core with other parameter tensors (the trainer's
    compiled update).

    The average policy network is the loss's target actor (``target_actor_network_params``);
    update it with ``torchrl.objectives.SoftUpdate(loss, eps=0.995)`` after each step
    (φ_avg ← α·φ_avg + (1 − α)·φ; the buffers are not averaged), and call
    :meth:`sync_average_buffers` when the running observation statistics change.

    Args:
        actor_network: a ``ProbabilisticActor`` of one ``TensorDictModule`` writing the
            distribution statistics from the observation keys, then the distribution module.
        value_network: V(s), a ``TensorDictModule`` reading the observation keys, writing
            ``state_value``.
        advantage_network: A(s, a), a ``TensorDictModule`` reading the observation keys then
            ``action``, writing ``advantage``; it must accept any leading batch shape.
        gamma: discount (0.995, thesis §4).
        lmbda: λ of the Retrace traces (1).
        truncation: c, the importance-weight truncation (10; the thesis author used 5).
        delta: δ, the trust-region bound on kᵀz.
        num_samples: n, the actions uᵢ ~ π of the SDN baseline.
        entropy_coeff: entropy bonus (0.001, thesis §4).
        use_opc: use Q^opc (ratio 1) instead of Q^ret in the policy gradient (the paper does).
        closed_form: compute g and k in closed form where the distribution has one (False:
            through the distribution objects and ``autograd.grad``, for every distribution).

    Raises:
        ValueError: for networks of another layout.
    """

    @dataclass
    class _AcceptedKeys:
        """The keys the loss reads; rename them with :meth:`set_keys`."""

        action: NestedKey = "action"
        sample_log_prob: NestedKey = "action_log_prob"
        value: NestedKey = "state_value"
        advantage: NestedKey = "advantage"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    actor_network: ProbabilisticTensorDictSequential
    value_network: TensorDictModule
    advantage_network: TensorDictModule
    actor_network_params: TensorDictParams
    value_network_params: TensorDictParams
    advantage_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_value_network_params: TensorDictParams
    target_advantage_network_params: TensorDictParams

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        value_network: TensorDictModule,
        advantage_network: TensorDictModule,
        *,
        gamma: float = 0.995,
        lmbda: float = 1.0,
        truncation: float = 10.0,
        delta: float = 1.0,
        num_samples: int = 5,
        entropy_coeff: float = 0.001,
        use_opc: bool = True,
        closed_form: bool = True,
    ) -> None:
        super().__init__()
        if num_samples < 1:
            raise ValueError(f"num_samples={num_samples}: must be >= 1")
        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        self.convert_to_functional(value_network, "value_network")
        self.convert_to_functional(advantage_network, "advantage_network")
        self.gamma = gamma
        self.lmbda = lmbda
        self.truncation = truncation
        self.delta = delta
        self.num_samples = num_samples
        self.entropy_coeff = entropy_coeff
        self.use_opc = use_opc
        dist_module, stat_module = self._layout(actor_network, value_network, advantage_network)
        self._stat_keys = list(dist_module.in_keys)
        self._obs_keys = list(actor_network.in_keys)
        self._split_value = len(self._obs_keys) > 1  # an image entry beside the vector
        self._stat_index = [list(stat_module.out_keys).index(k) for k in self._stat_keys]
        # the plain modules (not registered again: they are the networks' own)
        self.__dict__["_policy"] = stat_module.module
        self.__dict__["_value"] = value_network.module
        self.__dict__["_advantage"] = advantage_network.module
        self._policy_prefix = next(
            n for n, m in actor_network.named_modules() if m is stat_module.module
        )
        dist_args = [k[-1] if isinstance(k, tuple) else k for k in dist_module.dist_keys]
        self.__dict__["_terms"], self.closed_form = policy_terms(
            dist_module.distribution_class,
            dist_args,
            dict(dist_module.distribution_kwargs or {}),
            closed_form,
        )
        self._buffer_keys = [tuple(n.split(".")) for n, _ in actor_network.named_buffers()]
        missing = [
            k for k in self._buffer_keys if k not in self.actor_network_params.keys(True, True)
        ]
        if missing:  # the functional copy must mirror the module's names
            raise RuntimeError(f"ACERLoss: buffers {missing} not found in the actor's parameters")

    @staticmethod
    def _layout(actor, value, advantage):
        """The actor's distribution module and statistics module; ValueError for networks that
        do not have the layout :meth:`core` calls."""
        dist_modules = [m for m in actor.modules() if isinstance(m, ProbabilisticTensorDictModule)]
        stat_modules = [
            m
            for m in actor.modules()
            if isinstance(m, TensorDictModule)
            and not isinstance(m, (ProbabilisticTensorDictModule, TensorDictSequential))
            and dist_modules
            and set(dist_modules[-1].in_keys) <= set(m.out_keys)
        ]
        obs = list(actor.in_keys)
        ok = (
            len(dist_modules) == 1
            and len(stat_modules) == 1
            and list(stat_modules[0].in_keys) == obs
            and isinstance(value, TensorDictModule)
            and isinstance(advantage, TensorDictModule)
            and list(value.in_keys) == obs
            and len(value.out_keys) == 1
            and list(advantage.in_keys[:-1]) == obs
            and len(advantage.out_keys) == 1
        )
        if not ok:
            raise ValueError(
                "ACERLoss needs an actor of one TensorDictModule (observations → distribution "
                "statistics) and its distribution, V reading the observations and A reading "
                f"the observations then the action; got actor {actor}, value {value}, "
                f"advantage {advantage}"
            )
        return dist_modules[0], stat_modules[0]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: the Retrace targets are computed in forward

    @property
    def in_keys(self) -> list[NestedKey]:
        obs = list(self.actor_network.in_keys)
        keys = [
            *obs,
            *[("next", k) for k in obs],
            self.tensor_keys.action,
            self.tensor_keys.sample_log_prob,
            *self._stat_keys,
            ("next", self.tensor_keys.reward),
            ("next", self.tensor_keys.done),
            ("next", self.tensor_keys.terminated),
        ]
        return list(dict.fromkeys(keys))

    @property
    def out_keys(self) -> list[str]:
        return list(OUT_KEYS)

    @torch.no_grad()
    def sync_average_buffers(self) -> None:
        """Give the average policy the current buffers (the running observation statistics).

        The average policy network is an average of the policy's *parameters* (Wang et al. 2016,
        §3.3; ``SoftUpdate`` averages only the trained tensors) and must read observations as
        the current policy does: call this whenever the statistics change."""
        source, target = self.actor_network_params, self.target_actor_network_params
        for key in self._buffer_keys:
            target[key].copy_(source[key])

    def _apply(self, fn, *args, **kwargs):
        """``.to(...)``, ``.double()``, ...: allowed only where they leave the tensors where they
        are. The networks' modules hold the loss's tensors, and a conversion would give the loss
        new buffers apart from the modules' (which the trainer's observation statistics update):
        move or cast the networks before building the loss."""
        out = super()._apply(fn, *args, **kwargs)
        module_buffers = dict(self._policy.named_buffers())
        params = self.actor_network_params
        prefix = tuple(self._policy_prefix.split("."))
        for name, buffer in module_buffers.items():
            held = params.get((*prefix, *name.split(".")))
            if held.data_ptr() != buffer.data_ptr() or held.dtype != buffer.dtype:
                raise RuntimeError(
                    "ACERLoss: its tensors were converted apart from its networks' modules; "
                    "move or cast the networks (actor, value, advantage) before building the loss"
                )
        return out

    # -- the networks as plain modules -----------------------------------------------------------
    @property
    def average_policy(self) -> nn.Module:
        """A copy of the policy's statistics module whose tensors *are* the target tensors
        (``target_actor_network_params``): what ``SoftUpdate`` and :meth:`sync_average_buffers`
        write, it reads, with no parameter swap per call. Rebuilt after ``.to(...)``."""
        average = self.__dict__.get("_cache_average_policy")
        if average is None:
            average = copy.deepcopy(self._policy).requires_grad_(False)
            target = self.target_actor_network_params
            for name, _ in [*self._policy.named_parameters(), *self._policy.named_buffers()]:
                prefix, _, leaf = name.rpartition(".")
                owner = average.get_submodule(prefix)
                delattr(owner, leaf)
                key = tuple(f"{self._policy_prefix}.{name}".split("."))
                owner.register_buffer(leaf, target[key])
            self.__dict__["_cache_average_policy"] = average
        return average

    @property
    def functional_module(self) -> nn.Module:
        """The policy, V and A as one module whose ``forward`` is :meth:`core`:
        ``torch.func.functional_call`` on it runs the loss with the trained tensors given by name
        (:meth:`trained_names`)."""
        module = self.__dict__.get("_cache_functional_module")
        if module is None:
            module = _Core(self)
            self.__dict__["_cache_functional_module"] = module
        return module

    def trained_parameters(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The trained tensors: the actor's, and the critics' (V and A)."""
        actor = [p for p in self.actor_network_params.values(True, True) if p.requires_grad]
        critic = [
            p
            for params in (self.value_network_params, self.advantage_network_params)
            for p in params.values(True, True)
            if p.requires_grad
        ]
        return actor, critic

    def trained_names(self) -> list[str]:
        """The names in :attr:`functional_module` of :meth:`trained_parameters`, in order."""
        named = {id(p): n for n, p in self.functional_module.named_parameters()}
        actor, critic = self.trained_parameters()
        return [named[id(p)] for p in actor + critic]

    def _statistics(self, module: nn.Module, obs: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        out = module(*obs)
        return [out[i] for i in self._stat_index]

    def policy_statistics(
        self, observation: TensorDictBase, average: bool = False
    ) -> TensorDictBase:
        """The distribution statistics of the policy (or the average policy) at
        ``observation``, as a TensorDict of the statistics keys."""
        module = self.average_policy if average else self._policy
        stats = self._statistics(module, [observation.get(k) for k in self._obs_keys])
        return TensorDict(dict(zip(self._stat_keys, stats, strict=True)), observation.batch_size)

    def advantages(
        self, obs: Sequence[torch.Tensor], actions: torch.Tensor, num_samples: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The stochastic dueling network's advantage terms (Wang et al. 2016, §3.3), in one
        call of A: ``actions`` ``[n + K, *S, d]`` are n samples uᵢ ~ π followed by K actions.

        Returns:
            ``(A(s, aₖ) [K, *S], (1/n)·Σᵢ A(s, uᵢ) [*S])``; Q̃(s, aₖ) = V(s) + the first − the
            second.
        """
        adv = self._advantage(*obs, actions).squeeze(-1)
        return adv[num_samples:], adv[:num_samples].mean(0)

    # -- the loss --------------------------------------------------------------------------------
    def tensors(self, tensordict: TensorDictBase) -> tuple:
        """The arguments of :meth:`core`, read from a batch of segments ``[..., T]``."""
        keys = self.tensor_keys
        nxt = tensordict.get("next")
        shape = tensordict.batch_size
        return (
            [tensordict.get(k) for k in self._obs_keys],
            [nxt.get(k) for k in self._obs_keys],
            tensordict.get(keys.action),
            tensordict.get(keys.sample_log_prob),
            [tensordict.get(k) for k in self._stat_keys],
            nxt.get(keys.reward).reshape(shape),
            nxt.get(keys.terminated).reshape(shape),
            nxt.get(keys.done).reshape(shape),
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return TensorDict(self.core(*self.tensors(tensordict)), batch_size=[])

    def core(
        self,
        obs: Sequence[torch.Tensor],
        next_obs: Sequence[torch.Tensor],
        action: torch.Tensor,
        stored_log_prob: torch.Tensor,
        behaviour: Sequence[torch.Tensor],
        reward: torch.Tensor,
        terminated: torch.Tensor,
        done: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """:meth:`forward` over the batch's tensors (:meth:`tensors`): the ``loss_*`` entries
        with their graphs, the diagnostics detached."""
        shape = reward.shape
        n = self.num_samples
        dim = action.shape[-1]
        stored_log_prob = stored_log_prob.detach()

        stats = self._statistics(self._policy, obs)
        terms = self._terms([s.detach() for s in stats])  # π_φ, φ held fixed
        draws = terms.sample((n + 1,))  # a′ ~ π, then the SDN's u₁..uₙ ~ π
        a_prime, samples = draws[0], draws[1:]
        log_pi, log_pi_prime = terms.log_prob(torch.stack([action, a_prime]))
        with torch.no_grad():
            rho = (log_pi - stored_log_prob).exp()
            rho_prime = (log_pi_prime - terms.behaviour_log_prob(behaviour, a_prime)).exp()

        # V(s_t) and V(s_{t+1}) in one call for vector observations (the call's cost is its
        # overhead); with an image the encoder's arithmetic dominates and V(s_{t+1}) runs
        # without a graph, so that the backward pass skips it.
        if self._split_value:
            value = self._value(*obs).squeeze(-1)
            with torch.no_grad():
                next_value = self._value(*next_obs).squeeze(-1)
        else:
            both = [torch.cat([o, o2], 0) for o, o2 in zip(obs, next_obs, strict=True)]
            values = self._value(*both).squeeze(-1)
            value, next_value = values[: shape[0]], values[shape[0] :].detach()
        actions = torch.cat([samples, action.unsqueeze(0), a_prime.unsqueeze(0)], 0)
        adv, adv_mean = self.advantages(obs, actions, n)
        q_tilde = value + adv[0] - adv_mean
        with torch.no_grad():
            q_prime = value + adv[1] - adv_mean
            v = value.detach()
            q_det = q_tilde.detach()
            traces = self.lmbda * rho.pow(1.0 / dim).clamp(max=1.0)
            if self.use_opc:  # Q^ret and Q^opc (unit traces) in one evaluation
                two = (2, *shape)
                targets = retrace_targets(
                    reward.expand(two),
                    q_det.expand(two),
                    v.expand(two),
                    next_value.expand(two),
                    torch.stack([traces, torch.ones_like(traces)]),
                    terminated.expand(two),
                    done.expand(two),
                    gamma=self.gamma,
                )
                q_ret, q_opc = targets[0], targets[1]
            else:
                args = (reward, q_det, v, next_value, traces, terminated, done)
                q_ret = q_opc = retrace_targets(*args, gamma=self.gamma)
            weight, correction = truncated_importance_weights(rho, rho_prime, self.truncation)
            coeff = torch.stack([weight * (q_opc - v), correction * (q_prime - v)])
            average = self._statistics(self.average_policy, obs)

        entropy = terms.entropy()
        kl = terms.kl(average)
        # g: the gradient of the policy objective with respect to φ; k: of KL(π_avg‖π_φ)
        g, k = terms.gradients(coeff, self.entropy_coeff)
        g_flat, k_flat = torch.cat(g, -1), torch.cat(k, -1)
        z = trust_region_projection(g_flat, k_flat, self.delta)
        phi = torch.cat(stats, -1)
        loss_objective = -(phi * z).sum(-1).mean()
        value_target = rho.clamp(max=1.0) * (q_ret - q_det) + v
        loss_critic = (
            0.5 * (q_ret - q_tilde).pow(2).mean() + 0.5 * (value_target - value).pow(2).mean()
        )
        with torch.no_grad():
            objective = (coeff * torch.stack([log_pi, log_pi_prime])).sum(0)
            objective = objective + self.entropy_coeff * entropy
            active = ((k_flat * g_flat).sum(-1) > self.delta).float().mean()
        return {
            "loss_objective": loss_objective,
            "loss_critic": loss_critic,
            "policy_objective": objective.mean(),
            "kl_average": kl.mean(),
            "entropy": entropy.mean(),
            "rho": rho.mean(),
            "rho_truncated": (rho > self.truncation).float().mean(),
            "bias_correction": correction.mean(),
            "trust_region_active": active,
            "q_retrace": q_ret.mean(),
        }


#: What :meth:`ACERLoss.forward` returns.
OUT_KEYS = (
    "loss_objective",
    "loss_critic",
    "policy_objective",
    "kl_average",
    "entropy",
    "rho",
    "rho_truncated",
    "bias_correction",
    "trust_region_active",
    "q_retrace",
)


class _Core(nn.Module):
    """The policy, V and A of an :class:`ACERLoss` as one module whose ``forward`` is the loss's
    :meth:`~ACERLoss.core`, for ``torch.func.functional_call``."""

    def __init__(self, loss: ACERLoss) -> None:
        super().__init__()
        self.policy, self.value, self.advantage = loss._policy, loss._value, loss._advantage
        self.__dict__["_loss"] = loss  # not a submodule

    def forward(self, *tensors):
        return self._loss.core(*tensors)
