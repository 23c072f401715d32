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

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictParams,
)
from tensordict.utils import NestedKey
from torch import distributions as D
from torchrl.objectives import LossModule

from beta_rl.distributions import policy_entropy, policy_kl

__all__ = [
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
      (mean ρ), ``rho_truncated`` (fraction with ρ > c), ``trust_region_active`` (fraction
      of samples projected), ``q_retrace`` (mean Q^ret).

    The policy gradient per step (Algorithm 3):
    g = min(c, ρ)·∇_φ log π(a|φ)·(Q^opc − V) + [1 − c/ρ′]₊·(Q̃(s, a′) − V)·∇_φ log π(a′|φ)
    + c_H·∇_φ H[π], with a′ ~ π, ρ′ = π(a′)/μ(a′). Importance ratios use the behaviour
    distribution μ rebuilt from the statistics stored at collection time and its stored
    log-prob, never the current policy.

    The average policy network is the loss's target actor (``target_actor_network_params``);
    update it with ``torchrl.objectives.SoftUpdate(loss, eps=0.995)`` after each step
    (φ_avg ← α·φ_avg + (1 − α)·φ), then :meth:`sync_average_buffers`.

    Args:
        actor_network: a ``ProbabilisticActor`` whose output keeps its distribution statistics.
        value_network: V(s), writing ``state_value``.
        advantage_network: A(s, a), reading the observation and ``action``, writing
            ``advantage``; it must accept any leading batch shape.
        gamma: discount (0.995, thesis §4).
        lmbda: λ of the Retrace traces (1).
        truncation: c, the importance-weight truncation (10; the thesis author used 5).
        delta: δ, the trust-region bound on kᵀz.
        num_samples: n, the actions uᵢ ~ π of the SDN baseline.
        entropy_coeff: entropy bonus (0.001, thesis §4).
        use_opc: use Q^opc (ratio 1) instead of Q^ret in the policy gradient (the paper does).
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
        dist_module = [
            m for m in actor_network.modules() if isinstance(m, ProbabilisticTensorDictModule)
        ][-1]
        self._stat_keys = list(dist_module.in_keys)
        self._buffer_keys = [tuple(n.split(".")) for n, _ in actor_network.named_buffers()]
        missing = [
            k for k in self._buffer_keys if k not in self.actor_network_params.keys(True, True)
        ]
        if missing:  # the functional copy must mirror the module's names
            raise RuntimeError(f"ACERLoss: buffers {missing} not found in the actor's parameters")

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
        return [
            "loss_objective",
            "loss_critic",
            "policy_objective",
            "kl_average",
            "entropy",
            "rho",
            "rho_truncated",
            "trust_region_active",
            "q_retrace",
        ]

    @torch.no_grad()
    def sync_average_buffers(self) -> None:
        """Give the average policy the current buffers (the running observation statistics).

        ``SoftUpdate`` averages every tensor of the target, buffers included; the average policy
        network is an average of the policy's *parameters* (Wang et al. 2016, §3.3) and must
        read observations as the current policy does, so call this after each soft update."""
        # The target's entries are plain tensors, parameters and buffers alike: pick the
        # buffers by their names in the actor module.
        source, target = self.actor_network_params, self.target_actor_network_params
        for key in self._buffer_keys:
            target[key].copy_(source[key])

    # -- network calls ---------------------------------------------------------------------------
    # The networks hold the very Parameter objects of ``*_network_params`` (convert_to_functional
    # does not copy them), so they are called directly; only the average policy swaps its
    # parameters in. Swapping costs about 0.5 ms a call, a quarter of a one-segment update.
    def _stats(self, obs: TensorDictBase, average: bool = False) -> TensorDictBase:
        if average:
            with self.target_actor_network_params.to_module(self.actor_network):
                out = self.actor_network.get_dist_params(obs.copy())
        else:
            out = self.actor_network.get_dist_params(obs.copy())
        return out.select(*self._stat_keys)

    def _value(self, obs: TensorDictBase) -> torch.Tensor:
        return self.value_network(obs.copy())[self.tensor_keys.value].squeeze(-1)

    def _advantage(self, obs: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        td = obs.expand(*action.shape[:-1]).copy()
        td.set(self.tensor_keys.action, action)
        return self.advantage_network(td)[self.tensor_keys.advantage].squeeze(-1)

    def dueling_q(
        self, obs: TensorDictBase, actions: torch.Tensor, dist: D.Distribution
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The stochastic dueling network: Q̃(s, a) = V(s) + A(s, a) − (1/n)·Σᵢ A(s, uᵢ) with n
        fresh samples uᵢ ~ ``dist`` (Wang et al. 2016, §3.3).

        Args:
            obs: the observations, batch shape ``S``.
            actions: actions of shape ``[*K, *S, d]`` (K: any leading sample dimensions).
            dist: π(·|s) with batch shape ``S``.

        Returns:
            ``(Q̃(s, a) [*K, *S], V(s) [*S], (1/n)·Σᵢ A(s, uᵢ) [*S])``.
        """
        with torch.no_grad():
            samples = dist.sample((self.num_samples,))
        value = self._value(obs)
        adv_mean = self._advantage(obs, samples).mean(0)
        return value + self._advantage(obs, actions) - adv_mean, value, adv_mean

    # -- the loss --------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        shape = tensordict.batch_size  # [..., T]
        obs = tensordict.select(*self.actor_network.in_keys)
        next_obs = tensordict["next"].select(*self.actor_network.in_keys)
        action = tensordict[keys.action]
        dim = action.shape[-1]

        # π_φ with the statistics φ as leaves, so that g and k are gradients with respect to φ.
        stats = self._stats(obs)
        leaves = stats.detach().clone().requires_grad_(True)
        phi_leaves = [leaves[key] for key in self._stat_keys]  # the order of g, k and φ below
        dist = self.actor_network.build_dist_from_params(leaves)
        # μ, from the statistics stored at collection time (detached: they are data).
        behaviour = self.actor_network.build_dist_from_params(
            tensordict.select(*self._stat_keys).detach()
        )

        log_pi = dist.log_prob(action)
        with torch.no_grad():
            a_prime = dist.sample()
        log_pi_prime = dist.log_prob(a_prime)
        with torch.no_grad():
            rho = (log_pi - tensordict[keys.sample_log_prob].detach()).exp()
            rho_prime = (log_pi_prime - behaviour.log_prob(a_prime)).exp()

        q_tilde, value, adv_mean = self.dueling_q(obs, action, dist)
        with torch.no_grad():
            next_value = self._value(next_obs)
            q_prime = value + self._advantage(obs, a_prime) - adv_mean
            v = value.detach()
            q_det = q_tilde.detach()
            reward = tensordict["next", keys.reward].reshape(shape)
            terminated = tensordict["next", keys.terminated].reshape(shape)
            done = tensordict["next", keys.done].reshape(shape)
            traces = self.lmbda * rho.pow(1.0 / dim).clamp(max=1.0)
            args = (reward, q_det, v, next_value)
            q_ret = retrace_targets(*args, traces, terminated, done, gamma=self.gamma)
            if self.use_opc:
                ones = torch.ones_like(traces)
                q_opc = retrace_targets(*args, ones, terminated, done, gamma=self.gamma)
            else:
                q_opc = q_ret
            weight, correction = truncated_importance_weights(rho, rho_prime, self.truncation)

        # g: the gradient of the policy objective with respect to φ, per sample.
        entropy = policy_entropy(dist)
        objective = (
            weight * log_pi * (q_opc - v)
            + correction * (q_prime - v) * log_pi_prime
            + self.entropy_coeff * entropy
        )
        # retain_graph: a distribution may share tensors built from φ between both graphs.
        g = torch.autograd.grad(objective.sum(), phi_leaves, retain_graph=True)
        # k: the gradient of KL(π_avg‖π_φ) with respect to φ.
        with torch.no_grad():
            avg = self.actor_network.build_dist_from_params(self._stats(obs, average=True))
        kl = policy_kl(avg, dist)
        k = torch.autograd.grad(kl.sum(), phi_leaves)
        g_flat, k_flat = torch.cat(g, -1), torch.cat(k, -1)
        z = trust_region_projection(g_flat, k_flat, self.delta)
        phi = torch.cat([stats[key] for key in self._stat_keys], -1)
        loss_objective = -(phi * z).sum(-1).mean()

        value_target = rho.clamp(max=1.0) * (q_ret - q_det) + v
        loss_critic = (
            0.5 * (q_ret - q_tilde).pow(2).mean() + 0.5 * (value_target - value).pow(2).mean()
        )
        with torch.no_grad():
            active = ((k_flat * g_flat).sum(-1) > self.delta).float().mean()
        return TensorDict(
            {
                "loss_objective": loss_objective,
                "loss_critic": loss_critic,
                "policy_objective": objective.detach().mean(),
                "kl_average": kl.detach().mean(),
                "entropy": entropy.detach().mean(),
                "rho": rho.mean(),
                "rho_truncated": (rho > self.truncation).float().mean(),
                "trust_region_active": active,
                "q_retrace": q_ret.mean(),
            },
            batch_size=[],
        )
