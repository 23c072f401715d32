"""ACER's per-segment update as one function over plain tensors (issue 19, item 1).

:class:`~beta_rl.objectives.acer.ACERLoss` is the reference: a TorchRL ``LossModule`` whose
``forward`` reads and writes TensorDicts and calls its networks through ``TensorDictModule``s.
On a one-segment batch (50 steps, 64-unit layers) almost all of an update's time is that
per-call overhead, not arithmetic. :class:`ACERFastUpdate` computes the same losses and
gradients (Wang et al. 2016, Algorithm 3; the docstrings of ``ACERLoss`` give the maths) from
the same networks' parameters, and applies the optimizer step, gradient clipping and the average
network's soft update, with fewer and larger calls:

* the networks are called as the plain ``nn.Module``s inside the loss's ``TensorDictModule``s
  (the same ``Parameter`` objects), on tensors;
* V(s_t) and V(s_{t+1}) are one call on the concatenated observations (vector observations;
  with an image V(s_{t+1}) is a call without a graph); the advantage network A(s, ·) is one
  call on the stacked actions [u₁..uₙ, a, a′] (its encoder runs once per state);
* the average policy network is a copy of the policy's module whose tensors *are* the loss's
  ``target_actor_network_params`` (no parameter swapping per call);
* Q^ret and Q^opc are one Retrace evaluation over stacked traces;
* g = ∇φ objective and k = ∇φ KL(π_avg‖π_φ) come from one ``autograd.grad`` call, each with its
  own copy of the statistics φ as leaves (the two graphs share nothing, so the gradients are
  those of two separate calls);
* clipping, the soft update and the buffer sync are multi-tensor (``torch._foreach_*``) ops,
  and the optimizer runs its multi-tensor implementation; the diagnostics come back in one
  ``tolist``.

The maths, including the order of the random draws (a′ ~ π, then the SDN's uᵢ ~ π, then the
entropy's and the KL's sample estimates where a distribution has no closed form), are the
reference's, so that with the same seed both give the same losses and gradients
(``tests/test_acer_fast.py``). It serves every distribution ACER accepts (``beta``,
``gaussian``, ``tanh_normal``, ``truncated_normal``): the distributions are built with the
actor's own class and keyword arguments. A policy whose networks do not have the layout this
module knows (one ``TensorDictModule`` producing the statistics, an advantage network reading
the action last) falls back to the reference ``loss(batch)`` path (:attr:`ACERFastUpdate.fused`
says which one runs).

In a trainer, the whole ``update`` becomes::

    fast = ACERFastUpdate(
        loss, optim, average_decay=algo.average_decay, max_grad_norm=algo.max_grad_norm,
        check=lambda values: ensure_finite(values, iteration=iteration, checkpoint=ckpt_path),
    )
    metrics = fast(batch)  # the same keys as before: loss_critic, ..., grad_norm_critic

The observation statistics stay the trainer's (``update_observation_statistics`` after each
batch, as now); the optimizer's state stays Adam's (checkpoints unchanged).
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictModule, TensorDictModule
from torch import distributions as D
from torch import nn
from torch.func import functional_call, grad

from beta_rl.distributions import BoundedNormal, ScaledBeta, policy_entropy, policy_kl
from beta_rl.objectives.acer import (
    ACERLoss,
    retrace_targets,
    truncated_importance_weights,
    trust_region_projection,
)

__all__ = ["ACERFastUpdate", "trained_parameters"]


def trained_parameters(loss: ACERLoss) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """The trained tensors of ``loss``: the actor's, and the critic's (V and A), in the order the
    optimizer and the fast update's flat buffers hold them."""
    actor = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic = [
        p
        for params in (loss.value_network_params, loss.advantage_network_params)
        for p in params.values(True, True)
        if p.requires_grad
    ]
    return actor, critic


#: The diagnostics an update returns, in the order of today's trainer (``ACERLoss.out_keys``
#: without ``loss_objective``, then the two gradient norms).
METRICS = (
    "loss_critic",
    "policy_objective",
    "kl_average",
    "entropy",
    "rho",
    "rho_truncated",
    "trust_region_active",
    "q_retrace",
    "grad_norm_actor",
    "grad_norm_critic",
)


def _rebind(module: nn.Module, name: str, tensor: torch.Tensor) -> None:
    """Make ``module.<name>`` the tensor ``tensor`` itself (a buffer: it is not trained)."""
    prefix, _, leaf = name.rpartition(".")
    owner = module.get_submodule(prefix) if prefix else module
    owner._parameters.pop(leaf, None)
    owner._buffers.pop(leaf, None)
    owner.register_buffer(leaf, tensor)


class _BetaKernel:
    """:class:`~beta_rl.distributions.ScaledBeta`'s log-prob, entropy, KL and sampling over
    plain tensors φ = (α, β), with their gradients with respect to φ in closed form (float64,
    as the distribution computes them). ∂/∂α log f = log u − ψ(α) + ψ(α + β), the same with
    log(1 − u) and ψ(β) for β; ∂H/∂α = (α + β − 2)·ψ′(α + β) − (α − 1)·ψ′(α); ∂/∂α_q
    KL(p‖q) = ψ(α_q) − ψ(α_q + β_q) − ψ(α_p) + ψ(α_p + β_p) (and likewise for β)."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        self.low, self.high = low, high
        self.scale = high - low
        self.low64, self.scale64 = low.double(), self.scale.double()
        self.log_scale64 = torch.log(self.scale64)

    def prepare(self, stats, order: int = 2):
        """α, β, α + β in float64, stacked, with their lgamma and, up to ``order``, digamma and
        trigamma: every term below reads them, so each special function runs once per φ."""
        a, b = (x.double() for x in stats)
        x = torch.stack([a, b, a + b])
        prepared = {"x": x, "lgamma": torch.lgamma(x), "dtype": stats[0].dtype}
        if order >= 1:
            prepared["digamma"] = torch.digamma(x)
        if order >= 2:
            prepared["trigamma"] = torch.polygamma(1, x)
        return prepared

    def log_prob(self, prep, value, grad: bool = False):
        """log π(value) (``ScaledBeta.log_prob``; ``value`` may have leading sample dims)."""
        (a, b, _), (lg_a, lg_b, lg_s) = prep["x"], prep["lgamma"]
        eps = torch.finfo(value.dtype).eps
        u = ((value.double() - self.low64) / self.scale64).clamp(eps, 1.0 - eps)
        log_u, log_1mu = torch.log(u), torch.log(1.0 - u)
        log_f = (a - 1) * log_u + (b - 1) * log_1mu + lg_s - (lg_a + lg_b)
        out = (log_f - self.log_scale64).sum(-1).to(value.dtype)
        if not grad:
            return out
        psi_a, psi_b, psi_s = prep["digamma"]
        return out, (log_u - psi_a + psi_s, log_1mu - psi_b + psi_s)

    def entropy(self, prep):
        (a, b, s), (lg_a, lg_b, lg_s) = prep["x"], prep["lgamma"]
        (psi_a, psi_b, psi_s), (tri_a, tri_b, tri_s) = prep["digamma"], prep["trigamma"]
        h = lg_a + lg_b - lg_s - (2.0 - s) * psi_s - ((a - 1) * psi_a + (b - 1) * psi_b)
        out = (h + self.log_scale64).sum(-1).to(prep["dtype"])
        t0 = (s - 2.0) * tri_s
        return out, (t0 - (a - 1) * tri_a, t0 - (b - 1) * tri_b)

    def kl(self, p, q):
        """KL(p‖q) and its gradient with respect to q's (α, β); p needs digamma, q all."""
        (ap, bp, sp), (lg_ap, lg_bp, lg_sp) = p["x"], p["lgamma"]
        (aq, bq, sq), (lg_aq, lg_bq, lg_sq) = q["x"], q["lgamma"]
        psi_ap, psi_bp, psi_sp = p["digamma"]
        psi_aq, psi_bq, psi_sq = q["digamma"]
        t1 = lg_aq + lg_bq + lg_sp
        t2 = lg_ap + lg_bp + lg_sq
        kl = t1 - t2 + (ap - aq) * psi_ap + (bp - bq) * psi_bp + (sq - sp) * psi_sp
        out = kl.sum(-1).to(q["dtype"])
        common = psi_sp - psi_sq
        return out, (psi_aq - psi_ap + common, psi_bq - psi_bp + common)

    def sample(self, stats, shape=()):
        a, b = stats
        concentration = torch.stack([a, b], -1)
        concentration = concentration.expand(*shape, *concentration.shape)
        x = torch._sample_dirichlet(concentration).select(-1, 0)  # D.Beta.sample
        return (self.low + self.scale * x).clamp(self.low, self.high)


class _NormalKernel:
    """:class:`~beta_rl.distributions.BoundedNormal` (both clipping modes) over plain tensors
    φ = (μ, σ), with closed-form gradients: ∂/∂μ log π = (a − μ)/σ², ∂/∂σ log π =
    (a − μ)²/σ³ − 1/σ; ∂H/∂σ = 1/σ; ∂/∂μ_q KL(p‖q) = (μ_q − μ_p)/σ_q², ∂/∂σ_q KL(p‖q) =
    1/σ_q − (σ_p² + (μ_p − μ_q)²)/σ_q³ (torch's formulas, in float32 as the distribution)."""

    _LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))

    def __init__(self, low: torch.Tensor, high: torch.Tensor, clip: str) -> None:
        self.low, self.high, self.clip = low, high, clip

    def prepare(self, stats, order: int = 2):
        return stats

    def log_prob(self, stats, value, grad: bool = False):
        loc, scale = stats
        var = scale**2
        diff = value - loc
        out = (-(diff**2) / (2 * var) - scale.log() - self._LOG_SQRT_2PI).sum(-1)
        if not grad:
            return out
        return out, (diff / var, diff**2 / (var * scale) - 1.0 / scale)

    def entropy(self, stats):
        loc, scale = stats
        out = (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(scale)).sum(-1)
        return out, (torch.zeros_like(loc), 1.0 / scale)

    def kl(self, p_stats, q_stats):
        (mp, sp), (mq, sq) = p_stats, q_stats
        var_ratio = (sp / sq).pow(2)
        t1 = ((mp - mq) / sq).pow(2)
        out = (0.5 * (var_ratio + t1 - 1 - var_ratio.log())).sum(-1)
        vq = sq * sq
        return out, ((mq - mp) / vq, 1.0 / sq - (sp * sp + (mp - mq) ** 2) / (vq * sq))

    def sample(self, stats, shape=()):
        loc, scale = stats
        full = (*shape, *loc.shape)
        x = torch.normal(loc.expand(full), scale.expand(full))  # D.Normal.sample
        return x.clamp(self.low, self.high) if self.clip == "action" else x


class _Networks(nn.Module):
    """The policy, V and A of an :class:`ACERFastUpdate` as one module whose ``forward`` is its
    ``_core``: ``functional_call`` on it swaps the trained tensors of all three at once."""

    def __init__(self, fast: ACERFastUpdate) -> None:
        super().__init__()
        self.policy, self.value, self.advantage = fast._policy, fast._value, fast._advantage
        self._fast = [fast]  # not a submodule

    def forward(self, *tensors):
        return self._fast[0]._core(*tensors)


def _kernel(dist_class: type, kwargs: dict, like: torch.Tensor):
    """The closed-form kernel of a distribution, or None (the generic autograd path); its
    bounds in the dtype and on the device of ``like`` (as the distributions cast them)."""

    def bounds(low: float, high: float) -> tuple[torch.Tensor, torch.Tensor]:
        return tuple(
            torch.as_tensor(kwargs.get(k, d), dtype=like.dtype, device=like.device)
            for k, d in (("low", low), ("high", high))
        )

    if dist_class is ScaledBeta:
        return _BetaKernel(*bounds(0.0, 1.0))
    if dist_class is BoundedNormal:
        return _NormalKernel(*bounds(-1.0, 1.0), kwargs.get("clip", "env"))
    return None


class ACERFastUpdate:
    """One ACER update of a batch of segments ``[B, T]``: the losses of ``loss`` (an
    :class:`~beta_rl.objectives.acer.ACERLoss`), their gradients, clipping, ``optimizer.step()``
    and the average policy network's soft update, as the ACER trainer's ``update`` does them.

    Build it after the loss is on its device (the trainer's ``make_loss(...).to(device)``): the
    average network is bound to the loss's target tensors and the kernels' bounds are put on
    that device once. Restoring a checkpoint afterwards is fine (``load_state_dict`` copies into
    the same tensors; a replaced optimizer state is adopted at the next update).

    Args:
        loss: the reference loss; its networks, parameters (the same tensors, not copies),
            average network and hyper-parameters are used.
        optimizer: the optimizer over the actor's and the critics' parameters (the trainer's).
        average_decay: α of φ_avg ← α·φ_avg + (1 − α)·φ (``algo.average_decay``, the ``eps``
            of the trainer's ``SoftUpdate``).
        max_grad_norm: the gradient-norm bound, applied to the actor's and to the critics'
            gradients apart (``algo.max_grad_norm``).
        check: called with the losses and gradient norms (tensors) when one of them is not
            finite, before the step; it should raise (the trainer's ``ensure_finite``). None:
            raise ``FloatingPointError``.
        fast_adam: for a plain ``torch.optim.Adam`` over the actor's then the critics'
            parameters (the trainer's), run its update over one flat gradient, its state
            tensors made views of flat buffers (:meth:`_adopt`, :meth:`_adam_step`); any other
            optimizer (or False) runs ``optimizer.step()`` on ``.grad``.
        use_kernels: compute log π, H, KL and their φ-gradients in closed form for
            ``ScaledBeta`` and ``BoundedNormal`` (:attr:`kernel`); False, or any other
            distribution: the distribution objects and ``autograd.grad``.
        compile: where a closed-form kernel serves the distribution and Adam takes the flat
            path (elsewhere ignored, see :attr:`compiled`), ``torch.compile`` one graph of the
            loss, its gradient (``torch.func.grad`` over ``functional_call``: the backward pass
            is traced into the graph, no autograd graph at run time) and the clipping
            (:meth:`_gradient`); the finiteness check, Adam and the soft update follow in eager
            mode as on the other path. Random draws keep eager's generator (inductor's
            ``fallback_random``), so the compiled update agrees with the reference as the eager
            one does. The first update compiles (3–70 s on 2 shared CPU cores, depending on
            inductor's cache), and each new batch shape compiles again; if that first compile
            fails (e.g. no C++ compiler), a warning says so and the eager path runs. Off by
            default; the long ACER presets turn it on.
    """

    def __init__(
        self,
        loss: ACERLoss,
        optimizer: torch.optim.Optimizer,
        *,
        average_decay: float = 0.995,
        max_grad_norm: float = 40.0,
        check: Callable[[dict[str, torch.Tensor]], None] | None = None,
        use_kernels: bool = True,
        fast_adam: bool = True,
        compile: bool = False,
    ) -> None:
        self.loss = loss
        self.optimizer = optimizer
        self.average_decay = float(average_decay)
        self.max_grad_norm = float(max_grad_norm)
        self.check = check
        self.use_kernels = use_kernels
        self.fast_adam = fast_adam
        self._adam_params = None
        self._flat = None
        self._shared = False  # the Adam state is shared by Hogwild learners (share_adam_state)
        self.actor_params, self.critic_params = trained_parameters(loss)
        self._actor_numel = sum(p.numel() for p in self.actor_params)
        # The soft update's pairs: as SoftUpdate, every trained tensor of the actor; the
        # buffers (the running observation statistics) are copied (sync_average_buffers).
        source, target = loss.actor_network_params, loss.target_actor_network_params
        self._avg_targets, self._avg_sources = [], []
        for key, value in source.items(True, True):
            if value.requires_grad:
                self._avg_targets.append(target[key])
                self._avg_sources.append(value)
        self._buffer_targets = [target[k] for k in loss._buffer_keys]
        self._buffer_sources = [source[k] for k in loss._buffer_keys]
        self.kernel = None
        self.fused = self._build()
        self.compiled = bool(
            compile and self.fused and self.kernel is not None and self._adam_group() is not None
        )
        self._step_ran = False  # the compiled step has run once (it compiled)
        if self.compiled:
            self._networks = _Networks(self)
            named = {id(p): n for n, p in self._networks.named_parameters()}
            self._names = [named[id(p)] for p in self.actor_params + self.critic_params]
            self._step = torch.compile(
                self._gradient, dynamic=False, options={"fallback_random": True}
            )

    # -- the networks as plain modules -----------------------------------------------------------
    def _build(self) -> bool:
        """Find the plain modules; False (the reference path) for a layout not known here."""
        loss = self.loss
        actor = loss.actor_network
        dist_modules = [m for m in actor.modules() if isinstance(m, ProbabilisticTensorDictModule)]
        stat_modules = [
            m
            for m in actor.modules()
            if isinstance(m, TensorDictModule)
            and not isinstance(m, ProbabilisticTensorDictModule)
            and type(m.module) is not nn.ModuleList
            and set(loss._stat_keys) <= set(m.out_keys)
        ]
        value, advantage = loss.value_network, loss.advantage_network
        if (
            len(dist_modules) != 1
            or len(stat_modules) != 1
            or list(stat_modules[0].in_keys) != list(actor.in_keys)
            or not isinstance(value, TensorDictModule)
            or not isinstance(advantage, TensorDictModule)
            or list(value.out_keys) != [loss.tensor_keys.value]
            or list(advantage.out_keys) != [loss.tensor_keys.advantage]
            or advantage.in_keys[-1] != loss.tensor_keys.action
            or list(advantage.in_keys[:-1]) != list(actor.in_keys)
            or list(value.in_keys) != list(actor.in_keys)
        ):
            return False
        dist_module, stat_module = dist_modules[0], stat_modules[0]
        self._obs_keys = list(actor.in_keys)
        self._split_value = len(self._obs_keys) > 1  # an image entry beside the vector
        self._policy = stat_module.module
        out = list(stat_module.out_keys)
        self._stat_index = [out.index(k) for k in loss._stat_keys]
        self._dist_class = dist_module.distribution_class
        self._dist_kwargs = dict(dist_module.distribution_kwargs or {})
        self._dist_args = [k[-1] if isinstance(k, tuple) else k for k in dist_module.dist_keys]
        if self.use_kernels:  # the loss on its device first: the bounds go where φ will be
            self.kernel = _kernel(self._dist_class, self._dist_kwargs, self.actor_params[0])
        self._value = value.module
        self._advantage = advantage.module
        # The average policy: a copy of the policy's module holding the target tensors.
        prefix = next(n for n, m in actor.named_modules() if m is self._policy) + "."
        average = copy.deepcopy(self._policy)
        target = loss.target_actor_network_params
        for name, _ in [*self._policy.named_parameters(), *self._policy.named_buffers()]:
            _rebind(average, name, target[tuple((prefix + name).split("."))])
        self._average = average.requires_grad_(False)
        return True

    def _stats(self, module: nn.Module, obs: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        out = module(*obs)
        return [out[i] for i in self._stat_index]

    def _dist(self, stats: Sequence[torch.Tensor]) -> D.Distribution:
        return self._dist_class(
            **dict(zip(self._dist_args, stats, strict=True)), **self._dist_kwargs
        )

    # -- the loss --------------------------------------------------------------------------------
    def losses(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """``ACERLoss.forward``'s outputs (``loss_objective`` and ``loss_critic`` with their
        graphs, the diagnostics detached), computed over plain tensors."""
        if not self.fused:
            out = self.loss(batch)
            return {k: out[k] for k in self.loss.out_keys}
        return self._core(*self._tensors(batch))

    def _tensors(self, batch: TensorDictBase) -> tuple:
        """The arguments of :meth:`_core`: the batch's tensors."""
        keys = self.loss.tensor_keys
        nxt = batch.get("next")
        shape = batch.batch_size
        return (
            [batch.get(k) for k in self._obs_keys],
            [nxt.get(k) for k in self._obs_keys],
            batch.get(keys.action),
            batch.get(keys.sample_log_prob),
            [batch.get(k) for k in self.loss._stat_keys],
            nxt.get(keys.reward).reshape(shape),
            nxt.get(keys.terminated).reshape(shape),
            nxt.get(keys.done).reshape(shape),
        )

    def _gradient(self, tensors: tuple) -> tuple:
        """``compile=True``: :meth:`_core`, the gradient of ``loss_objective + loss_critic``
        with respect to the trained tensors (``torch.func.grad`` over ``functional_call``, so
        that the backward pass is part of the one compiled graph, with no autograd graph at run
        time), the flat gradient clipped (actor and critics apart) and the two norms before
        clipping. Returns (clipped flat gradient, actor norm, critic norm, :meth:`_core`'s
        outputs detached)."""
        trained = self.actor_params + self.critic_params
        params = {n: p.detach() for n, p in zip(self._names, trained, strict=True)}

        def total(values: dict[str, torch.Tensor]):
            out = functional_call(self._networks, values, tensors)
            return out["loss_objective"] + out["loss_critic"], out

        grads, out = grad(total, has_aux=True)(params)
        flat = torch.cat([grads[n].reshape(-1) for n in self._names])
        na = self._actor_numel
        actor, critic = flat[:na], flat[na:]
        actor_norm = torch.linalg.vector_norm(actor)
        critic_norm = torch.linalg.vector_norm(critic)
        flat = torch.cat(
            [
                actor * (self.max_grad_norm / (actor_norm + 1e-6)).clamp(max=1.0),
                critic * (self.max_grad_norm / (critic_norm + 1e-6)).clamp(max=1.0),
            ]
        )
        return flat, actor_norm, critic_norm, {k: v.detach() for k, v in out.items()}

    def _core(
        self,
        obs: list[torch.Tensor],
        next_obs: list[torch.Tensor],
        action: torch.Tensor,
        stored_log_prob: torch.Tensor,
        behaviour: list[torch.Tensor],
        reward: torch.Tensor,
        terminated: torch.Tensor,
        done: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """:meth:`losses` over the batch's tensors (a function of tensors only)."""
        loss = self.loss
        shape = reward.shape
        n = loss.num_samples
        dim = action.shape[-1]

        stats = self._stats(self._policy, obs)
        kern = self.kernel
        if kern is not None:
            phi_now = [x.detach() for x in stats]
            with torch.no_grad():
                now = kern.prepare(phi_now)
                a_prime = kern.sample(phi_now)
                # log π of a and a′ in one evaluation
                both_logp, both_grads = kern.log_prob(now, torch.stack([action, a_prime]), True)
                log_pi, log_pi_prime = both_logp[0], both_logp[1]
                dlog_pi = [d[0] for d in both_grads]
                dlog_pi_prime = [d[1] for d in both_grads]
                mu = kern.prepare(behaviour, order=0)
                rho = (log_pi - stored_log_prob).exp()
                rho_prime = (log_pi_prime - kern.log_prob(mu, a_prime)).exp()
                samples = kern.sample(phi_now, (n,))
        else:
            leaves = [s.detach().requires_grad_(True) for s in stats]  # φ for g
            dist = self._dist(leaves)
            behaviour_dist = self._dist([x.detach() for x in behaviour])
            log_pi = dist.log_prob(action)
            with torch.no_grad():
                a_prime = dist.sample()
            log_pi_prime = dist.log_prob(a_prime)
            with torch.no_grad():
                rho = (log_pi - stored_log_prob.detach()).exp()
                rho_prime = (log_pi_prime - behaviour_dist.log_prob(a_prime)).exp()
                samples = dist.sample((n,))
        # V(s_t) and V(s_{t+1}) in one call (for vector observations, where the call's cost
        # is its overhead; with an image the encoder's arithmetic dominates, and V(s_{t+1})
        # runs without a graph, so that the backward pass skips it); A(s, ·) of
        # [u₁..uₙ, a, a′] in one call, its encoder run once per state.
        if self._split_value:
            value = self._value(*obs).squeeze(-1)
            with torch.no_grad():
                next_value = self._value(*next_obs).squeeze(-1)
        else:
            lead = shape[0]
            both = [torch.cat([o, o2], 0) for o, o2 in zip(obs, next_obs, strict=True)]
            values = self._value(*both).squeeze(-1)
            value, next_value = values[:lead], values[lead:].detach()
        actions = torch.cat([samples, action.unsqueeze(0), a_prime.unsqueeze(0)], 0)
        adv = self._advantage(*obs, actions).squeeze(-1)
        adv_mean = adv[:n].mean(0)
        q_tilde = value + adv[n] - adv_mean
        with torch.no_grad():
            q_prime = value + adv[n + 1] - adv_mean
            v = value.detach()
            q_det = q_tilde.detach()
            traces = loss.lmbda * rho.pow(1.0 / dim).clamp(max=1.0)
            if loss.use_opc:  # Q^ret and Q^opc (unit traces) in one evaluation
                two = (2, *shape)
                targets = retrace_targets(
                    reward.expand(two),
                    q_det.expand(two),
                    v.expand(two),
                    next_value.expand(two),
                    torch.stack([traces, torch.ones_like(traces)]),
                    terminated.expand(two),
                    done.expand(two),
                    gamma=loss.gamma,
                )
                q_ret, q_opc = targets[0], targets[1]
            else:
                args = (reward, q_det, v, next_value, traces, terminated, done)
                q_ret = q_opc = retrace_targets(*args, gamma=loss.gamma)
            weight, correction = truncated_importance_weights(rho, rho_prime, loss.truncation)

        with torch.no_grad():
            average_stats = self._stats(self._average, obs)
        if kern is not None:
            with torch.no_grad():
                entropy, dentropy = kern.entropy(now)
                objective = (
                    weight * log_pi * (q_opc - v)
                    + correction * (q_prime - v) * log_pi_prime
                    + loss.entropy_coeff * entropy
                )
                kl, dkl = kern.kl(kern.prepare(average_stats, order=1), now)
                # g = Σ coefficient·∇φ(term), the coefficients those of the objective above.
                c1 = (weight * (q_opc - v)).unsqueeze(-1).double()
                c2 = (correction * (q_prime - v)).unsqueeze(-1).double()
                dtype = phi_now[0].dtype
                g_flat = torch.cat(
                    [
                        (c1 * d1 + c2 * d2 + loss.entropy_coeff * dh).to(dtype)
                        for d1, d2, dh in zip(dlog_pi, dlog_pi_prime, dentropy, strict=True)
                    ],
                    -1,
                )
                k_flat = torch.cat([d.to(dtype) for d in dkl], -1)
        else:
            entropy = policy_entropy(dist)
            objective = (
                weight * log_pi * (q_opc - v)
                + correction * (q_prime - v) * log_pi_prime
                + loss.entropy_coeff * entropy
            )
            average = self._dist(average_stats)
            k_leaves = [s.detach().requires_grad_(True) for s in stats]  # φ for k
            kl = policy_kl(average, self._dist(k_leaves))
            grads = torch.autograd.grad(objective.sum() + kl.sum(), [*leaves, *k_leaves])
            m = len(leaves)
            g_flat, k_flat = torch.cat(grads[:m], -1), torch.cat(grads[m:], -1)
        z = trust_region_projection(g_flat, k_flat, loss.delta)
        phi = torch.cat(stats, -1)
        loss_objective = -(phi * z).sum(-1).mean()
        value_target = rho.clamp(max=1.0) * (q_ret - q_det) + v
        loss_critic = (
            0.5 * (q_ret - q_tilde).pow(2).mean() + 0.5 * (value_target - value).pow(2).mean()
        )
        with torch.no_grad():
            active = ((k_flat * g_flat).sum(-1) > loss.delta).float().mean()
        return {
            "loss_objective": loss_objective,
            "loss_critic": loss_critic,
            "policy_objective": objective.detach().mean(),
            "kl_average": kl.detach().mean(),
            "entropy": entropy.detach().mean(),
            "rho": rho.mean(),
            "rho_truncated": (rho > loss.truncation).float().mean(),
            "trust_region_active": active,
            "q_retrace": q_ret.mean(),
        }

    # -- the update ------------------------------------------------------------------------------
    def __call__(self, batch: TensorDictBase) -> dict[str, float]:
        """One update: losses, gradients, clipping (actor and critics apart), the finiteness
        check, the optimizer step, the soft update and the buffer sync. Returns the trainer's
        diagnostics (:data:`METRICS`) as floats."""
        if self.compiled:
            adam = self._adam_group()
            if adam is not None:
                try:
                    flat, actor_norm, critic_norm, out = self._step(self._tensors(batch))
                except Exception as err:  # noqa: BLE001  (the compiler, not the maths)
                    if self._step_ran:
                        raise
                    # The first call compiles; where that cannot work (no C++ compiler for
                    # inductor's CPU code, ...), the eager path computes the same update.
                    warnings.warn(
                        f"ACER: algo.compile=true failed ({type(err).__name__}: "
                        f"{str(err).splitlines()[0] if str(err) else ''}); using the eager "
                        "fast update",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                    self.compiled = False
                    return self(batch)
                self._step_ran = True
                return self._apply(adam, flat, out, actor_norm, critic_norm)
        out = self.losses(batch)
        total = out["loss_objective"] + out["loss_critic"]
        params = self.actor_params + self.critic_params
        adam = self._adam_group()
        if adam is not None:
            grads = torch.autograd.grad(total, params, allow_unused=True)
            if any(g is None for g in grads):
                adam = None  # a parameter without a gradient: Adam skips it; let Adam do it
                for p, g in zip(params, grads, strict=True):
                    p.grad = g
        else:
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
        flat = None
        if adam is not None:  # one flat gradient: clipping and Adam are a few ops on it
            flat = torch.cat([g.reshape(-1) for g in grads])
            na = self._actor_numel
            actor_norm, critic_norm = self._clip_flat(flat[:na]), self._clip_flat(flat[na:])
        else:
            na = len(self.actor_params)
            grads = [p.grad for p in params]
            actor_norm, critic_norm = self._clip(grads[:na], grads[na:])
        return self._apply(adam, flat, out, actor_norm, critic_norm)

    def _apply(self, adam, flat, out, actor_norm, critic_norm) -> dict[str, float]:
        """The finiteness check, then the step (Adam over the flat gradient, or
        ``optimizer.step()`` on ``.grad``), the soft update and the diagnostics as floats."""
        values = torch.stack(
            [out["loss_objective"].detach(), out["loss_critic"].detach(), actor_norm, critic_norm]
        )
        if not bool(torch.isfinite(values).all()):
            names = ("loss_objective", "loss_critic", "grad_norm_actor", "grad_norm_critic")
            named = dict(zip(names, values, strict=True))
            if self.check is not None:
                self.check(named)
            raise FloatingPointError(f"ACER update: a non-finite value in {named}")
        if adam is None:
            self.optimizer.step()
        else:
            self._adam_step(adam, self.actor_params + self.critic_params, flat)
        self.soft_update()
        metrics = torch.stack([out[k].detach() for k in METRICS[:-2]] + [actor_norm, critic_norm])
        return dict(zip(METRICS, metrics.tolist(), strict=True))

    # -- Adam over flat buffers that are the optimizer's own state ------------------------------
    def _adam_group(self) -> dict | None:
        """The optimizer's one parameter group if it is a plain ``torch.optim.Adam`` over exactly
        the actor's then the critics' parameters (the trainer's: no weight decay, amsgrad,
        maximize, capturable, differentiable or fused; float lr and betas), else None:
        ``optimizer.step()`` then runs as is."""
        opt = self.optimizer
        if not self.fast_adam or type(opt) is not torch.optim.Adam or len(opt.param_groups) != 1:
            return None
        group = opt.param_groups[0]
        if (
            group["weight_decay"] != 0
            or group["amsgrad"]
            or group["maximize"]
            or group["capturable"]
            or group["differentiable"]
            or group["fused"]
            or group.get("decoupled_weight_decay", False)
            or not isinstance(group["lr"], float)
            or any(isinstance(b, torch.Tensor) for b in group["betas"])
        ):
            return None
        if self._adam_params is not group["params"]:
            ours = self.actor_params + self.critic_params
            if len(group["params"]) != len(ours) or any(
                a is not b for a, b in zip(group["params"], ours, strict=True)
            ):
                return None
            self._adam_params = group["params"]
        return group

    def _adopt(self, params: list) -> None:
        """Make the optimizer's state tensors of ``params`` views into flat buffers (``step``,
        ``exp_avg``, ``exp_avg_sq``), keeping their values (zeros where Adam has no state yet,
        as Adam starts): the optimizer and its ``state_dict`` still hold them, and an update is
        a few ops over the flat buffers. Re-run whenever the optimizer's state tensors were
        replaced (``load_state_dict``)."""
        state = self.optimizer.state
        sizes = [p.numel() for p in params]
        total, dtype = sum(sizes), params[0].dtype
        steps = torch.zeros(len(params), dtype=torch.get_default_dtype())
        device = params[0].device
        m = torch.zeros(total, dtype=dtype, device=device)
        v = torch.zeros(total, dtype=dtype, device=device)
        update = torch.empty(total, dtype=dtype, device=device)
        self._m_views, self._v_views, self._u_views = [], [], []
        offset = 0
        for i, (p, size) in enumerate(zip(params, sizes, strict=True)):
            st = state[p]
            views = [buf[offset : offset + size].view_as(p) for buf in (m, v, update)]
            if len(st):
                views[0].copy_(st["exp_avg"])
                views[1].copy_(st["exp_avg_sq"])
                steps[i] = st["step"]
            st["step"], st["exp_avg"], st["exp_avg_sq"] = steps[i], views[0], views[1]
            self._m_views.append(views[0])
            self._v_views.append(views[1])
            self._u_views.append(views[2])
            offset += size
        self._flat = (steps, m, v, update)

    def share_adam_state(self) -> bool:
        """Move the optimizer's state (the flat buffers of :meth:`_adopt`) to shared memory, in
        place, for Hogwild learners forked from this process (``algo.learners``): they all
        update the same moments and step counts, and this process's optimizer (and its
        ``state_dict``, which checkpoints save) holds them. False where the optimizer does not
        take the flat path (each process then keeps its own state)."""
        group = self._adam_group()
        if group is None:
            return False
        params = self.actor_params + self.critic_params
        self._ensure_adopted(params)
        for buf in self._flat[:3]:
            buf.share_memory_()
        self._shared = True
        return True

    def _ensure_adopted(self, params: list) -> None:
        """Make the optimizer's Adam state views of the flat buffers (again, if a
        ``load_state_dict`` replaced it)."""
        state = self.optimizer.state
        if (
            self._flat is None
            or state[params[0]].get("exp_avg") is not self._m_views[0]
            or state[params[-1]].get("exp_avg_sq") is not self._v_views[-1]
        ):
            self._adopt(params)

    @torch.no_grad()
    def _adam_step(self, group: dict, params: list, flat_grad: torch.Tensor) -> None:
        """``torch.optim.Adam``'s update (the formulas of its single-tensor implementation) over
        the flat buffers of :meth:`_adopt`: m ← lerp(m, g, 1 − β₁), v ← β₂·v + (1 − β₂)·g²,
        θ ← θ − lr/(1 − β₁ᵗ) · m / (√v/√(1 − β₂ᵗ) + ε)."""
        self._ensure_adopted(params)
        steps, m, v, update = self._flat
        beta1, beta2 = group["betas"]
        lr, eps = group["lr"], group["eps"]
        steps.add_(1.0)
        lo, hi = steps.aminmax()
        step = float(hi)
        if float(lo) != step and not self._shared:  # Hogwild learners' increments may race
            raise RuntimeError("ACERFastUpdate: the Adam states have different step counts")
        m.lerp_(flat_grad, 1 - beta1)
        v.mul_(beta2).addcmul_(flat_grad, flat_grad, value=1 - beta2)
        bias_correction1 = 1 - beta1**step
        bias_correction2 = 1 - beta2**step
        denom = (v.sqrt() / bias_correction2**0.5).add_(eps)
        torch.div(m, denom, out=update)
        update.mul_(-lr / bias_correction1)
        torch._foreach_add_(params, self._u_views)

    @torch.no_grad()
    def _clip_flat(self, grad: torch.Tensor) -> torch.Tensor:
        """``clip_grad_norm_`` of one flat gradient, in place; its norm before clipping."""
        if grad.numel() == 0:
            return grad.new_zeros(())
        norm = torch.linalg.vector_norm(grad)
        grad.mul_((self.max_grad_norm / (norm + 1e-6)).clamp(max=1.0))
        return norm

    @torch.no_grad()
    def _clip(self, actor: list, critic: list) -> tuple[torch.Tensor, torch.Tensor]:
        """``nn.utils.clip_grad_norm_`` of the actor's and of the critics' gradients, apart, in
        place; returns the two norms before clipping."""
        actor = [g for g in actor if g is not None]
        critic = [g for g in critic if g is not None]
        norms = torch._foreach_norm(actor + critic)
        result = []
        for grads, part in ((actor, norms[: len(actor)]), (critic, norms[len(actor) :])):
            if not grads:
                result.append(torch.zeros((), device=self.actor_params[0].device))
                continue
            total = torch.linalg.vector_norm(torch.stack(part))
            coef = (self.max_grad_norm / (total + 1e-6)).clamp(max=1.0)
            torch._foreach_mul_(grads, coef)
            result.append(total)
        return result[0], result[1]

    @torch.no_grad()
    def soft_update(self) -> None:
        """φ_avg ← α·φ_avg + (1 − α)·φ (``SoftUpdate``'s ``lerp_``), then the average network
        gets the current buffers (``ACERLoss.sync_average_buffers``)."""
        torch._foreach_lerp_(self._avg_targets, self._avg_sources, 1 - self.average_decay)
        if self._buffer_targets:
            torch._foreach_copy_(self._buffer_targets, self._buffer_sources)
