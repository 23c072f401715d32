"""PPO (Schulman et al. 2017, "Proximal Policy Optimization Algorithms", Algorithm 1, the
clipped surrogate L^CLIP of Eq. 7) with TorchRL's own parts: ``ClipPPOLoss`` and ``GAE``.

Per collected batch: GAE advantages and value targets with the critic as it was at collection
(Schulman et al. 2016) → ``epochs`` passes of Adam over shuffled minibatches of
``loss_objective + loss_critic + loss_entropy`` (the advantage standardized per minibatch, the
gradient norm clipped) → observation statistics → weights to the collector workers. This is
the update of CleanRL's ``ppo_continuous_action.py`` and SB3's ``PPO.train``; the defaults and
their sources are in ``conf/algo/ppo.yaml``.

``ClipPPOLoss`` defines the loss (and holds the networks, the checkpointed state). A minibatch
of 64 samples costs almost nothing in arithmetic; called through TensorDicts, ``ClipPPOLoss``
spends milliseconds per call on their bookkeeping, and an update has 320 such calls. So the
inner loop runs :class:`MinibatchStep`: the same loss over plain tensors, with the actor's and
the critic's own modules and distribution class and TorchRL's helpers (``_standardize``,
``distance_loss``, ``_clip_value_loss``), its gradient and the gradient-norm clipping as one
function, compiled (``algo.compile``) or eager. ``tests/test_ppo.py`` checks that its losses,
diagnostics and gradients equal ``ClipPPOLoss``'s on collected batches, with every option that
changes the computation (advantage standardization, clipped ratios on both sides, value
clipping, each critic loss, the entropy's sample estimate).

Every distribution of the project works unchanged: the loss rebuilds π_θ with the actor and
scores the *stored* action (``action_log_prob`` was written by the same actor at collection), so
the Gaussian's §3.2 approaches keep their meaning (``clip=env``: the unclipped action;
``clip=action``: the clipped one). Its entropy term is ``dist.entropy()`` where the class has one
(ScaledBeta, BoundedNormal, TruncatedNormal, BetaMixture's lower bound) and otherwise a
reparameterized one-sample estimate (``rsample_and_log_prob``, TanhNormal):
:func:`~beta_rl.distributions.policy_entropy`, as ``ClipPPOLoss`` computes it (where an analytic
entropy is not finite ``ClipPPOLoss`` takes a sample estimate instead; here the run stops as
diverged). The logged KL is
:func:`~beta_rl.distributions.policy_kl` between the behaviour policy (rebuilt from the stored
parameters) and the updated one, analytic where one is registered.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn
from torch.func import functional_call, grad
from torchrl._utils import _standardize
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.utils import _clip_value_loss, distance_loss
from torchrl.objectives.value import GAE

from beta_rl import checks
from beta_rl.arguments import ALGORITHMS
from beta_rl.distributions import policy_entropy, policy_kl
from beta_rl.policies import SamplingPolicy
from beta_rl.trainers.loop import Algorithm, Metrics, own_args

__all__ = ["PPO", "MinibatchStep", "explained_variance"]

#: The diagnostics of one minibatch step, in the order :meth:`MinibatchStep.__call__` returns
#: them (``ppo/grad_norm``: the norm before clipping).
METRICS = (
    "loss/objective",
    "loss/critic",
    "loss/entropy",
    "policy/entropy",
    "ppo/kl_approx",
    "ppo/clip_fraction",
    "ppo/grad_norm",
)


def explained_variance(prediction: torch.Tensor, target: torch.Tensor) -> float:
    """1 − Var[target − prediction] / Var[target] (1: perfect, 0: no better than a constant;
    NaN when the targets do not vary)."""
    var = target.var(unbiased=False)
    if var == 0:
        return float("nan")
    return (1.0 - (target - prediction).var(unbiased=False) / var).item()


class _Networks(nn.Module):
    """The policy's statistics network and the value network as one module, so that
    ``functional_call`` can swap all trained tensors at once (its parameters are the actor's and
    the critic's own ``Parameter`` objects)."""

    def __init__(self, step: MinibatchStep) -> None:
        super().__init__()
        self.policy, self.value = step.policy, step.value
        self._step = [step]  # a list: not a submodule

    def forward(self, tensors: tuple) -> dict[str, torch.Tensor]:
        return self._step[0].losses(*tensors)


class MinibatchStep:
    """``ClipPPOLoss.forward`` over plain tensors, with its gradient and the clipping.

    Args:
        loss: the ``ClipPPOLoss`` (its actor, critic and hyper-parameters are used; the actor's
            statistics module and distribution are found in it).
        max_grad_norm: the bound on the global gradient norm (``clip_grad_norm_``).
        compile: ``torch.compile`` the losses, their gradient (``torch.func.grad`` over
            ``functional_call``: the backward pass is part of the graph) and the clipping as one
            graph. Random draws keep eager's generator (inductor's ``fallback_random``). The first
            call compiles (10–40 s on 2 loaded CPU cores), a new minibatch shape compiles again;
            if the first compile fails (no C++ compiler; a distribution that branches on data,
            as TorchRL's ``TruncatedNormal`` does, so that the graph would break), a warning
            says so and the eager step runs.

    Raises:
        ValueError: for an actor or critic whose layout this class does not know (one
            ``TensorDictModule`` writing the distribution's inputs, then the distribution; a
            value network reading the actor's inputs).
    """

    def __init__(self, loss: ClipPPOLoss, *, max_grad_norm: float, compile: bool) -> None:
        self.loss = loss
        self.max_grad_norm = float(max_grad_norm)
        critic = loss.critic_network
        try:
            self.sampler = SamplingPolicy(loss.actor_network)  # its network and distribution
        except ValueError:
            self.sampler = None
        if (
            self.sampler is None
            or list(critic.in_keys) != self.sampler.in_keys
            or list(critic.out_keys) != [loss.tensor_keys.value]
        ):
            raise ValueError("PPO: an actor or critic layout MinibatchStep does not know")
        self.obs_keys = self.sampler.in_keys
        self.policy, self.value = self.sampler.network, critic.module
        self.networks = _Networks(self)
        # The trained tensors in the loss's order (the optimizer's, as checkpoints hold its
        # state), each with its name in `networks` for functional_call.
        names = {id(p): n for n, p in self.networks.named_parameters()}
        self.params = [p for p in loss.parameters() if p.requires_grad]
        if {id(p) for p in self.params} != set(names):
            raise ValueError("PPO: the loss trains tensors outside the actor and the critic")
        self.names = [names[id(p)] for p in self.params]
        self._clip_value = loss.clip_value is not None
        self.compiled = bool(compile)
        self._compiled_ran = False
        if self.compiled:
            self._graph = torch.compile(
                self._gradient,
                dynamic=False,
                fullgraph=True,  # one graph, or the eager step (a graph break raises)
                options={"fallback_random": True},
            )

    def tensors(self, td: TensorDictBase) -> tuple:
        """The arguments of :meth:`losses`, read from a batch with GAE's entries (flat)."""
        keys = self.loss.tensor_keys
        names = (keys.action, keys.sample_log_prob, keys.advantage, keys.value_target, keys.value)
        return ([td.get(k) for k in self.obs_keys], *(td.get(k) for k in names))

    @staticmethod
    def rows(tensors: tuple, index: torch.Tensor | slice) -> tuple:
        """The rows ``index`` of every tensor of :meth:`tensors`' tuple."""
        obs, *rest = tensors
        return ([x[index] for x in obs], *(x[index] for x in rest))

    def dist(self, obs: Sequence[torch.Tensor]) -> torch.distributions.Distribution:
        """π_θ(·|s) for the observations ``obs`` (one tensor per ``obs_keys`` entry)."""
        return self.sampler.distribution(self.policy(*obs))

    def losses(
        self,
        obs: Sequence[torch.Tensor],
        action: torch.Tensor,
        log_prob: torch.Tensor,
        advantage: torch.Tensor,
        value_target: torch.Tensor,
        value: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """``ClipPPOLoss.forward``'s entries (``loss_*`` with their graphs; ``entropy``,
        ``kl_approx`` and ``clip_fraction`` without) for a minibatch given as its tensors: the
        stored action, its log-prob at collection, the advantage, the value target and the value
        at collection (``[B, 1]``; read only with ``clip_value``)."""
        loss = self.loss
        if loss.normalize_advantage and advantage.numel() > 1:
            advantage = _standardize(advantage, loss.normalize_advantage_exclude_dims)
        dist = self.dist(obs)
        new_log_prob = dist.log_prob(action)
        log_weight = (new_log_prob - log_prob).unsqueeze(-1)
        gain1 = log_weight.exp() * advantage
        log_weight_clip = log_weight.clamp(*loss._clip_bounds)
        gain2 = log_weight_clip.exp() * advantage
        entropy = policy_entropy(dist).unsqueeze(-1)
        state_value = self.value(*obs)
        critic = distance_loss(value_target, state_value, loss_function=loss.loss_critic_type)
        if self._clip_value:
            critic, _ = _clip_value_loss(
                value, state_value, loss.clip_value, value_target, critic, loss.loss_critic_type
            )
        with torch.no_grad():
            clip_fraction = (log_weight_clip != log_weight).to(log_weight.dtype).mean()
            kl_approx = -log_weight.mean()
        return {
            "loss_objective": -torch.minimum(gain1, gain2).mean(),
            "loss_critic": (loss.critic_coeff * critic).mean(),
            "loss_entropy": (-loss.entropy_coeff * entropy).mean(),
            "entropy": entropy.detach().mean(),
            "kl_approx": kl_approx,
            "clip_fraction": clip_fraction,
        }

    def _clip(self, grads: Sequence[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor]:
        """``clip_grad_norm_``'s scaling: the gradients times min(1, c / (‖g‖ + 1e-6))."""
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        scale = (self.max_grad_norm / (norm + 1e-6)).clamp(max=1.0)
        return [g * scale for g in grads], norm

    def _gradient(self, params: list[torch.Tensor], tensors: tuple) -> tuple:
        """The compiled step: the losses, the gradient of their sum with respect to ``params``
        (``torch.func.grad``) and the clipping. Returns (clipped gradients, the diagnostics of
        :data:`METRICS` stacked)."""

        def total(values: list[torch.Tensor]):
            out = functional_call(
                self.networks, dict(zip(self.names, values, strict=True)), (tensors,)
            )
            return out["loss_objective"] + out["loss_critic"] + out["loss_entropy"], out

        grads, out = grad(total, has_aux=True)(params)
        grads, norm = self._clip(grads)
        return grads, self._metrics(out, norm)

    @staticmethod
    def _metrics(out: dict[str, torch.Tensor], norm: torch.Tensor) -> torch.Tensor:
        keys = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx")
        return torch.stack([*(out[k].detach() for k in keys), out["clip_fraction"], norm.detach()])

    def __call__(self, tensors: tuple) -> tuple[list[torch.Tensor], torch.Tensor]:
        """One minibatch (the arguments of :meth:`losses`, as a tuple): the clipped gradients of
        ``loss_objective + loss_critic + loss_entropy`` for :attr:`params`, and the diagnostics
        (:data:`METRICS`) as one tensor."""
        if self.compiled:
            try:
                result = self._graph([p.detach() for p in self.params], tensors)
            except Exception as err:  # noqa: BLE001  (the compiler, not the maths)
                if self._compiled_ran:
                    raise
                # The first call compiles; where that cannot work (no C++ compiler for
                # inductor's CPU code, ...), the eager step computes the same update.
                warnings.warn(
                    f"PPO: algo.compile=true failed ({type(err).__name__}: "
                    f"{str(err).splitlines()[0] if str(err) else ''}); using the eager step",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self.compiled = False
                return self(tensors)
            self._compiled_ran = True
            return result
        out = self.losses(*tensors)
        total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
        grads = torch.autograd.grad(total, self.params)
        grads, norm = self._clip(grads)
        return grads, self._metrics(out, norm)


class PPO(Algorithm):
    """Clipped PPO: several epochs of minibatch Adam on each collected batch.

    Args:
        env: the task; ``**common``: ``dist``, ``dist_options``, ``model``, ``model_options``,
            ``seed`` and ``device``, as every algorithm's (:class:`~beta_rl.trainers.loop.Algorithm`).
        num_workers: collector processes (``auto``: one per available core); 1: the collector
            runs in this process.
        frames_per_batch: frames of one collected batch (rounded up to whole steps of every
            copy; CleanRL's ``num_steps``, SB3's ``n_steps``).
        epochs: passes over each batch.
        minibatch_size: samples of one Adam step.
        lr: Adam's learning rate, over policy and value.
        anneal_lr: decay ``lr`` linearly to 0 over the frame budget.
        gamma: the discount.
        lmbda: GAE's λ.
        clip_epsilon: ε of the clipped probability ratio.
        normalize_advantage: standardize the advantage per minibatch.
        entropy_coeff: the entropy bonus's weight.
        critic_coeff: the value loss's weight.
        loss_critic_type: ``l2``, ``smooth_l1`` or ``l1``.
        clip_value: clip V to ± this around its value at collection; ``None``: no clipping.
        max_grad_norm: the bound on the global gradient norm.
        hidden: the tanh MLPs' hidden layer sizes (policy and value).
        compile: ``torch.compile`` the minibatch step (:class:`MinibatchStep`).
    """

    # Minibatches of 64 samples: extra intra-op threads only add overhead and compete with the
    # collector (as for ACER, benchmarks/RESULTS.md).
    threads: ClassVar[int | None] = 1
    name: ClassVar[str] = "ppo"
    ARGS: ClassVar[dict[str, checks.Check]] = ALGORITHMS["ppo"].checks

    def __init__(
        self,
        env,
        *,
        num_workers: int | str = 2,
        frames_per_batch: int = 2048,
        epochs: int = 10,
        minibatch_size: int = 64,
        lr: float = 3e-4,
        anneal_lr: bool = True,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        clip_epsilon: float = 0.2,
        normalize_advantage: bool = True,
        entropy_coeff: float = 0.0,
        critic_coeff: float = 0.5,
        loss_critic_type: str = "l2",
        clip_value: float | None = None,
        max_grad_norm: float = 0.5,
        hidden: Sequence[int] = (64, 64),
        compile: bool = True,
        **common: Any,
    ) -> None:
        args = self.check_args(**own_args(locals()))
        super().__init__(env, args, **common)
        device = self.device
        critic = self._on_policy_networks(env)
        self.gae = GAE(
            gamma=args["gamma"],
            lmbda=args["lmbda"],
            value_network=critic,
            average_gae=False,  # ClipPPOLoss standardizes per minibatch (normalize_advantage)
        )
        self.loss = ClipPPOLoss(
            self.actor,
            critic,
            clip_epsilon=args["clip_epsilon"],
            entropy_bonus=True,  # always computed, for the log; weighted by entropy_coeff
            entropy_coeff=args["entropy_coeff"],
            critic_coeff=args["critic_coeff"],
            loss_critic_type=args["loss_critic_type"],
            normalize_advantage=args["normalize_advantage"],
            clip_value=args["clip_value"],
            log_explained_variance=False,  # measured once per batch, below
        ).to(device)
        self.step = MinibatchStep(
            self.loss, max_grad_norm=args["max_grad_norm"], compile=args["compile"]
        )
        self.lr = args["lr"]
        # One Adam over the policy and the value network (CleanRL, SB3), like ACER's `lr`: the
        # same tensors as the loss's parameters, in the step's order (it sets their .grad).
        self.optim = torch.optim.Adam(self.step.params, lr=self.lr, eps=1e-5, fused=True)
        self.optimizers = {"optim": self.optim}

    def _learning_rate(self) -> float:
        """``lr``, or with ``anneal_lr`` its linear decay to 0 over the run (CleanRL)."""
        if not self.args["anneal_lr"]:
            return self.lr
        iterations = max(1, math.ceil(int(self.total_frames) / self.frames_per_batch))
        return self.lr * max(0.0, 1.0 - (self.iteration - 1) / iterations)

    def update(self, batch: TensorDictBase) -> Metrics:
        batch = batch.reshape(-1, batch.shape[-1]).to(self.device)  # [envs, time]
        with torch.no_grad():
            self.gae(batch)  # advantage, value_target and state_value, with the critic as it was
        flat = batch.reshape(-1)
        keys = self.loss.tensor_keys
        ev = explained_variance(flat[keys.value], flat[keys.value_target])
        lr = self._learning_rate()
        for group in self.optim.param_groups:
            group["lr"] = lr
        data = self.step.tensors(flat)  # plain tensors: one gather per epoch, then views
        n, size = flat.numel(), self.args["minibatch_size"]
        sums = torch.zeros(len(METRICS), device=self.device)
        steps = 0
        for _ in range(self.args["epochs"]):
            shuffled = MinibatchStep.rows(data, torch.randperm(n, device=self.device))
            for start in range(0, n, size):
                grads, metrics = self.step(MinibatchStep.rows(shuffled, slice(start, start + size)))
                if not bool(torch.isfinite(metrics).all()):  # before the step is applied
                    self.check_finite(dict(zip(METRICS, metrics, strict=True)))
                for p, g in zip(self.step.params, grads, strict=True):
                    p.grad = g
                self.optim.step()
                sums += metrics
                steps += 1
        self.check_finite({}, parameters=self.step.params)
        kl = self._kl(flat)
        self.norm.update(flat["observation"])
        self.collector.update_policy_weights_()
        means = (sums / steps).tolist()
        return {
            **dict(zip(METRICS, means, strict=True)),
            "ppo/kl": kl,
            "ppo/explained_variance": ev,
            "ppo/lr": lr,
        }

    @torch.no_grad()
    def _kl(self, flat: TensorDictBase) -> float:
        """Mean KL(π_old‖π_new) over the batch: π_old rebuilt from the stored parameters, π_new
        the updated actor (:func:`~beta_rl.distributions.policy_kl`; a sample estimate on the
        stored actions where no closed form is registered)."""
        old = self.actor.build_dist_from_params(flat)
        new = self.step.dist([flat.get(k) for k in self.step.obs_keys])
        return policy_kl(old, new, samples=flat[self.loss.tensor_keys.action]).mean().item()
