"""Trust Region Policy Optimization (Schulman et al. 2015) as a TorchRL ``LossModule``.

TorchRL has no TRPO, so this one is written here, after modular_rl's ``TrpoUpdater`` (the
implementation the thesis used, §4.2). It works for every policy distribution of the project: the
KL divergence is :func:`~beta_rl.distributions.policy_kl`'s: analytic where registered (ScaledBeta,
BoundedNormal, TorchRL's TruncatedNormal and TanhNormal; for BetaMixture a deterministic upper
bound), else a sample estimate on the stored actions, never a Gaussian-only formula. The
entropy bonus is :func:`~beta_rl.distributions.policy_entropy`'s (analytic, else a reparameterized
estimate). π_old is rebuilt from however many parameter tensors the actor stores (two; three,
logits, α and β, for the mixture).

The natural-gradient step is a set of small functions: :func:`conjugate_gradient`,
:func:`fisher_vector_product` (the Hessian-vector product of the mean KL, plus damping) and
:func:`line_search`; :meth:`TRPOLoss.policy_step` strings them together.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, TensorDictParams
from tensordict.utils import NestedKey
from torch import distributions as D
from torch.nn.utils import parameters_to_vector, vector_to_parameters
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, distance_loss
from torchrl.objectives.value import GAE, TD0Estimator

from beta_rl.distributions import analytic_entropy, policy_entropy, policy_kl

__all__ = ["TRPOLoss", "conjugate_gradient", "fisher_vector_product", "line_search"]


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    *,
    iters: int = 10,
    residual_tol: float = 1e-10,
) -> tuple[torch.Tensor, float]:
    """Solve A x = b for a symmetric positive-definite A given only x ↦ A x.

    The textbook conjugate-gradient iteration (as in modular_rl's ``cg``), started from x = 0.

    Returns:
        ``(x, residual)``, the residual being ‖b − A x‖ after the last iteration.
    """
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = r.dot(r)
    for _ in range(iters):
        if rr <= residual_tol:
            break
        ap = matvec(p)
        alpha = rr / p.dot(ap)
        x += alpha * p
        r -= alpha * ap
        rr_new = r.dot(r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x, rr.sqrt().item()


def fisher_vector_product(
    mean_kl: Callable[[], torch.Tensor], params: list[torch.nn.Parameter], *, damping: float
) -> Callable[[torch.Tensor], torch.Tensor]:
    """x ↦ (∇²KL + damping·I) x, the Hessian of the mean KL(π_old‖π_θ) at θ = θ_old.

    At θ_old the KL's Hessian is the Fisher information matrix of the policy, so this is the
    Fisher-vector product of the natural gradient, computed by double back-propagation.
    """
    kl = mean_kl()
    grads = torch.autograd.grad(kl, params, create_graph=True)
    flat = torch.cat([g.reshape(-1) for g in grads])

    def matvec(v: torch.Tensor) -> torch.Tensor:
        hv = torch.autograd.grad(flat.dot(v), params, retain_graph=True)
        return torch.cat([h.reshape(-1) for h in hv]) + damping * v

    return matvec


def line_search(
    evaluate: Callable[[torch.Tensor], tuple[float, float]],
    theta: torch.Tensor,
    fullstep: torch.Tensor,
    expected_improve: float,
    *,
    max_kl: float,
    max_backtracks: int = 10,
    accept_ratio: float = 0.1,
    kl_tolerance: float = 1.5,
) -> tuple[torch.Tensor, int, bool, float]:
    """Backtracking line search along ``fullstep`` (modular_rl's ``linesearch`` plus a KL check).

    ``evaluate(θ)`` returns ``(surrogate improvement over θ_old, mean KL(π_old‖π_θ))``. The step
    fraction halves up to ``max_backtracks`` times; a step is accepted when the surrogate improves,
    the improvement is at least ``accept_ratio`` of the linear prediction, and the KL is at most
    ``kl_tolerance · max_kl``.

    Returns:
        ``(θ, steps, accepted, improvement)``: the accepted parameters (``theta`` itself when none
        was accepted), the number of step sizes tried, whether one was accepted, and its surrogate
        improvement (0 when none was).
    """
    for k in range(max_backtracks):
        frac = 0.5**k
        candidate = theta + frac * fullstep
        improve, kl = evaluate(candidate)
        expected = expected_improve * frac
        if (
            improve > 0
            and expected > 0
            and improve / expected > accept_ratio
            and kl <= kl_tolerance * max_kl
        ):
            return candidate, k + 1, True, improve
    return theta, max_backtracks, False, 0.0


@dataclass
class PolicyStepInfo:
    """Diagnostics of one natural-gradient step (all detached floats)."""

    kl: float
    improvement: float
    expected_improvement: float
    line_search_steps: int
    accepted: bool
    cg_residual: float
    entropy: float


class TRPOLoss(LossModule):
    """TRPO's surrogate, critic and KL, and its natural-gradient policy step.

    ``forward`` returns ``loss_objective`` = −E[π_θ(a|s)/π_old(a|s)·Â] (Â standardized) minus the
    entropy bonus, ``loss_critic`` = E[(V(s) − V^target)²], and the detached ``kl`` (mean
    KL(π_old‖π_θ) with π_old rebuilt from the distribution parameters stored in the batch) and
    ``entropy``. Only the critic is trained by back-propagating a loss; the policy is moved by
    :meth:`policy_step`.

    Args:
        actor_network: a ``ProbabilisticActor`` whose output keeps its distribution parameters.
        critic_network: a state-value network writing ``state_value``.
        max_kl: the trust region δ on the mean KL (0.01, modular_rl's TRPO battery).
        cg_iters: conjugate-gradient iterations (10, modular_rl).
        cg_damping: damping added to the Fisher matrix (0.1, modular_rl).
        max_backtracks: line-search halvings (10, modular_rl).
        accept_ratio: minimal actual/expected improvement (0.1, modular_rl).
        entropy_coeff: entropy bonus in the surrogate (0.001, thesis §4).
        gamma, lmbda: GAE parameters (0.995, 0.97, modular_rl / thesis §4).
        normalize_advantage: standardize Â in each batch (modular_rl does).
    """

    @dataclass
    class _AcceptedKeys:
        """The keys the loss reads; rename them with :meth:`set_keys`."""

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "state_value"
        sample_log_prob: NestedKey = "action_log_prob"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    actor_network: ProbabilisticTensorDictSequential
    critic_network: TensorDictModule
    actor_network_params: TensorDictParams
    critic_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams

    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.GAE
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        *,
        max_kl: float = 0.01,
        cg_iters: int = 10,
        cg_damping: float = 0.1,
        max_backtracks: int = 10,
        accept_ratio: float = 0.1,
        entropy_coeff: float = 0.001,
        gamma: float = 0.995,
        lmbda: float = 0.97,
        normalize_advantage: bool = True,
    ) -> None:
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(critic_network, "critic_network")
        self.max_kl = max_kl
        self.cg_iters = cg_iters
        self.cg_damping = cg_damping
        self.max_backtracks = max_backtracks
        self.accept_ratio = accept_ratio
        self.entropy_coeff = entropy_coeff
        self.normalize_advantage = normalize_advantage
        self.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)

    # -- TorchRL plumbing ------------------------------------------------------------------------
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                advantage=self.tensor_keys.advantage,
                value_target=self.tensor_keys.value_target,
                value=self.tensor_keys.value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [
            self.tensor_keys.action,
            self.tensor_keys.sample_log_prob,
            ("next", self.tensor_keys.reward),
            ("next", self.tensor_keys.done),
            ("next", self.tensor_keys.terminated),
            *self.actor_network.in_keys,
            *[("next", k) for k in self.actor_network.in_keys],
        ]
        return list(dict.fromkeys(keys))

    @property
    def out_keys(self) -> list[str]:
        return ["loss_objective", "loss_critic", "kl", "entropy"]

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """GAE (default) or TD(0) advantages computed with the critic."""
        value_type = value_type or self.default_value_estimator
        if value_type is ValueEstimators.GAE:
            estimator = GAE
        elif value_type is ValueEstimators.TD0:
            estimator = TD0Estimator
            hyperparams.pop("lmbda", None)
        else:
            raise ValueError(f"value estimator {value_type}: TRPOLoss supports GAE and TD0")
        self._value_estimator = estimator(value_network=self.critic_network, **hyperparams)
        self._forward_value_estimator_keys()
        return self

    def _actor(self):
        return self.actor_network_params.to_module(self.actor_network)

    def _dist(self, tensordict: TensorDictBase) -> D.Distribution:
        """π_θ at the current parameters. The actor runs on a shallow selection, so that the
        distribution parameters stored in ``tensordict`` (π_old) are not overwritten."""
        with self._actor():
            return self.actor_network.get_dist(tensordict.select(*self.actor_network.in_keys))

    # -- advantages ------------------------------------------------------------------------------
    @torch.no_grad()
    def compute_advantage(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write GAE advantages and value targets into ``tensordict`` (critic before its update).

        ``tensordict`` has the collector's ``[..., time]`` shape."""
        with self.critic_network_params.to_module(self.critic_network):
            self.value_estimator(tensordict)
        if self.normalize_advantage:
            adv = tensordict[self.tensor_keys.advantage]
            tensordict.set(
                self.tensor_keys.advantage, (adv - adv.mean()) / adv.std().clamp_min(1e-8)
            )
        return tensordict

    # -- losses ----------------------------------------------------------------------------------
    def _surrogate(
        self, tensordict: TensorDictBase, seed: int | None = None
    ) -> tuple[torch.Tensor, D.Distribution]:
        """E[π_θ/π_old · Â] + c_H·H[π_θ], to be maximized; ``seed`` fixes the noise of the entropy
        estimate where the entropy is not analytic (see :func:`policy_entropy`)."""
        dist = self._dist(tensordict)
        log_ratio = (
            dist.log_prob(tensordict[self.tensor_keys.action])
            - tensordict[self.tensor_keys.sample_log_prob]
        )
        adv = tensordict[self.tensor_keys.advantage].squeeze(-1)
        surrogate = (log_ratio.exp() * adv).mean()
        if self.entropy_coeff:
            surrogate = surrogate + self.entropy_coeff * policy_entropy(dist, seed=seed).mean()
        return surrogate, dist

    def _old_dist(self, tensordict: TensorDictBase) -> D.Distribution:
        """π_old rebuilt from the distribution parameters stored at collection time."""
        return self.actor_network.build_dist_from_params(tensordict)

    def loss_critic(self, tensordict: TensorDictBase) -> torch.Tensor:
        with self.critic_network_params.to_module(self.critic_network):
            value = self.critic_network(tensordict.select(*self.critic_network.in_keys).copy())
        value = value[self.tensor_keys.value]
        target = tensordict[self.tensor_keys.value_target]
        return distance_loss(value, target, loss_function="l2").mean()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.get(self.tensor_keys.advantage, None) is None:
            tensordict = self.compute_advantage(tensordict.copy())
        surrogate, dist = self._surrogate(tensordict)
        with torch.no_grad():
            kl = policy_kl(
                self._old_dist(tensordict), dist, tensordict[self.tensor_keys.action]
            ).mean()
            entropy = policy_entropy(dist).mean()
        return TensorDict(
            {
                "loss_objective": -surrogate,
                "loss_critic": self.loss_critic(tensordict),
                "kl": kl.detach(),
                "entropy": entropy.detach(),
            },
            batch_size=[],
        )

    # -- the natural-gradient step ---------------------------------------------------------------
    def policy_step(self, tensordict: TensorDictBase) -> PolicyStepInfo:
        """One TRPO update of the actor on a batch holding advantages (see
        :meth:`compute_advantage`): natural gradient by conjugate gradient on the Fisher-vector
        product, scaled to the trust region, then a backtracking line search. A rejected step
        leaves the parameters as they were."""
        params = [p for p in self.actor_network_params.values(True, True) if p.requires_grad]
        actions = tensordict[self.tensor_keys.action]
        with torch.no_grad():
            fixed = self._dist(tensordict)  # π at θ_old, detached
        old_stored = self._old_dist(tensordict)
        # Without an analytic entropy the bonus is a sampled estimate: its noise is drawn once
        # for the step (common random numbers), so that the gradient and every line-search
        # candidate see one and the same smooth surrogate.
        seed = None
        if analytic_entropy(fixed) is None:
            seed = int(torch.randint(2**31 - 1, ()).item())
        entropy = policy_entropy(fixed, seed=seed).mean().item()

        surrogate, _ = self._surrogate(tensordict, seed)
        grads = torch.autograd.grad(surrogate, params)
        g = torch.cat([gr.reshape(-1) for gr in grads])
        if not torch.isfinite(g).all():
            raise FloatingPointError("TRPO: the surrogate's gradient is not finite")

        def kl_at_current() -> torch.Tensor:
            return policy_kl(fixed, self._dist(tensordict), actions).mean()

        fvp = fisher_vector_product(kl_at_current, params, damping=self.cg_damping)
        stepdir, residual = conjugate_gradient(fvp, g, iters=self.cg_iters)
        shs = 0.5 * stepdir.dot(fvp(stepdir))
        theta = parameters_to_vector(params).detach()
        if not (shs > 0 and torch.isfinite(shs)):
            return PolicyStepInfo(0.0, 0.0, 0.0, 0, False, residual, entropy)
        fullstep = stepdir * torch.sqrt(self.max_kl / shs)
        expected_improve = g.dot(fullstep).item()
        base = surrogate.item()

        @torch.no_grad()
        def evaluate(candidate: torch.Tensor) -> tuple[float, float]:
            vector_to_parameters(candidate, params)
            new_surrogate, new_dist = self._surrogate(tensordict, seed)
            return new_surrogate.item() - base, policy_kl(fixed, new_dist, actions).mean().item()

        new_theta, steps, accepted, improvement = line_search(
            evaluate,
            theta,
            fullstep,
            expected_improve,
            max_kl=self.max_kl,
            max_backtracks=self.max_backtracks,
            accept_ratio=self.accept_ratio,
        )
        with torch.no_grad():
            vector_to_parameters(new_theta, params)
            kl = policy_kl(old_stored, self._dist(tensordict), actions).mean().item()
        return PolicyStepInfo(kl, improvement, expected_improve, steps, accepted, residual, entropy)
