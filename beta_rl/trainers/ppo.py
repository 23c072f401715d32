"""PPO (Schulman et al. 2017, "Proximal Policy Optimization Algorithms", Algorithm 1, the
clipped surrogate L^CLIP of Eq. 7) with TorchRL's own parts: ``ClipPPOLoss`` and ``GAE``.

Per collected batch: GAE advantages and value targets with the critic as it was at collection
(Schulman et al. 2016) → ``epochs`` passes of Adam over shuffled minibatches of
``loss_objective + loss_critic + loss_entropy`` (the advantage standardized per minibatch, the
gradient norm clipped) → observation statistics → weights to the collector workers. This is
the update of CleanRL's ``ppo_continuous_action.py`` and SB3's ``PPO.train``; the defaults and
their sources are in ``conf/algo/ppo.yaml``.

Every distribution of the project works unchanged: ``ClipPPOLoss`` rebuilds π_θ with the actor
and scores the *stored* action (``action_log_prob`` was written by the same actor at
collection), so the Gaussian's §3.2 approaches keep their meaning (``clip=env``: the unclipped
action; ``clip=action``: the clipped one). Its entropy term is ``dist.entropy()`` where the class
has one (ScaledBeta, BoundedNormal, TruncatedNormal, BetaMixture's lower bound) and otherwise a
reparameterized one-sample estimate (``rsample_and_log_prob``, TanhNormal): the same as
:func:`~beta_rl.distributions.policy_entropy`, which ``tests/test_ppo.py`` checks. The logged
KL is :func:`~beta_rl.distributions.policy_kl` between the behaviour policy (rebuilt from the
stored parameters) and the updated one, analytic where one is registered.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from beta_rl.distributions import policy_kl
from beta_rl.errors import ConfigError
from beta_rl.trainers import checks
from beta_rl.trainers.common import mlp_actor_critic, on_policy_batch, task_specs
from beta_rl.trainers.loop import Algorithm, Metrics

__all__ = ["PPO", "explained_variance"]


def explained_variance(prediction: torch.Tensor, target: torch.Tensor) -> float:
    """1 − Var[target − prediction] / Var[target] (1: perfect, 0: no better than a constant;
    NaN when the targets do not vary)."""
    var = target.var(unbiased=False)
    if var == 0:
        return float("nan")
    return (1.0 - (target - prediction).var(unbiased=False) / var).item()


class PPO(Algorithm):
    """Clipped PPO: several epochs of minibatch Adam on each collected batch."""

    # Minibatches of 64 samples: extra intra-op threads only add overhead and compete with the
    # collector (as for ACER, benchmarks/RESULTS.md).
    threads: ClassVar[int | None] = 1

    @staticmethod
    def validate(cfg: DictConfig) -> None:
        checks.workers(cfg)
        checks.number(cfg, "algo.gamma", 0.0, 1.0)
        checks.number(cfg, "algo.lmbda", 0.0, 1.0, open_low=False)
        for key in ("frames_per_batch", "epochs", "minibatch_size"):
            checks.integer(cfg, f"algo.{key}", 1)
        for key in ("lr", "clip_epsilon", "critic_coeff", "max_grad_norm"):
            checks.number(cfg, f"algo.{key}", 0.0)
        checks.number(cfg, "algo.entropy_coeff", 0.0, open_low=False)
        checks.boolean(cfg, "algo.anneal_lr")
        checks.boolean(cfg, "algo.normalize_advantage")
        if checks.get(cfg, "algo.clip_value") is not None:
            checks.number(cfg, "algo.clip_value", 0.0)
        if checks.get(cfg, "algo.loss_critic_type") not in ("l2", "smooth_l1", "l1"):
            raise ConfigError(
                f"algo.loss_critic_type={cfg.algo.loss_critic_type}; allowed: l2, smooth_l1, l1"
            )

    def __init__(self, cfg: DictConfig, device: torch.device) -> None:
        super().__init__(cfg, device)
        algo = cfg.algo
        self.frames_per_batch = on_policy_batch(algo)
        observation_spec, self.action_spec = task_specs(cfg)
        nets, self.actor, critic = mlp_actor_critic(cfg, observation_spec, self.action_spec)
        self.norm = nets.norm
        self.gae = GAE(
            gamma=float(algo.gamma),
            lmbda=float(algo.lmbda),
            value_network=critic,
            average_gae=False,  # ClipPPOLoss standardizes per minibatch (normalize_advantage)
        )
        self.loss = ClipPPOLoss(
            self.actor,
            critic,
            clip_epsilon=float(algo.clip_epsilon),
            entropy_bonus=True,  # always computed, for the log; weighted by entropy_coeff
            entropy_coeff=float(algo.entropy_coeff),
            critic_coeff=float(algo.critic_coeff),
            loss_critic_type=str(algo.loss_critic_type),
            normalize_advantage=bool(algo.normalize_advantage),
            clip_value=None if algo.clip_value is None else float(algo.clip_value),
            log_explained_variance=False,  # measured once per batch, below
        ).to(device)
        self.lr = float(algo.lr)
        # One Adam over the policy and the value network (CleanRL, SB3), like ACER's `lr`.
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=self.lr, eps=1e-5)
        self.optimizers = {"optim": self.optim}
        # What a minibatch needs: a TensorDict indexes every key it holds.
        keys = self.loss.tensor_keys
        self._keys = sorted(
            {*self.actor.in_keys, *critic.in_keys, keys.action, keys.sample_log_prob}
            | {keys.advantage, keys.value_target, keys.value},
            key=str,
        )

    def _learning_rate(self) -> float:
        """``lr``, or with ``anneal_lr`` its linear decay to 0 over the run (CleanRL)."""
        if not self.cfg.algo.anneal_lr:
            return self.lr
        iterations = max(1, math.ceil(int(self.cfg.total_frames) / self.frames_per_batch))
        return self.lr * max(0.0, 1.0 - (self.iteration - 1) / iterations)

    def update(self, batch: TensorDictBase) -> Metrics:
        algo = self.cfg.algo
        batch = batch.reshape(-1, batch.shape[-1]).to(self.device)  # [envs, time]
        with torch.no_grad():
            self.gae(batch)  # advantage, value_target and state_value, with the critic as it was
        flat = batch.reshape(-1)
        keys = self.loss.tensor_keys
        ev = explained_variance(flat[keys.value], flat[keys.value_target])
        lr = self._learning_rate()
        for group in self.optim.param_groups:
            group["lr"] = lr
        data = flat.select(*self._keys)
        n, size = data.numel(), int(algo.minibatch_size)
        sums: dict[str, float] = {}
        steps = 0
        for _ in range(int(algo.epochs)):
            perm = torch.randperm(n, device=data.device)
            for start in range(0, n, size):
                out = self.loss(data[perm[start : start + size]])
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                self.optim.zero_grad(set_to_none=True)
                total.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(
                    self.loss.parameters(), float(algo.max_grad_norm)
                )
                self.check_finite({"loss": total, "grad_norm": grad_norm})
                self.optim.step()
                logged = {
                    "loss/objective": out["loss_objective"],
                    "loss/critic": out["loss_critic"],
                    "loss/entropy": out["loss_entropy"],
                    "policy/entropy": out["entropy"],
                    "ppo/kl_approx": out["kl_approx"],
                    "ppo/clip_fraction": out["clip_fraction"],
                    "ppo/grad_norm": grad_norm,
                }
                for k, v in logged.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                steps += 1
        self.check_finite({}, parameters=self.loss.parameters())
        kl = self._kl(flat)
        self.norm.update(flat["observation"])
        self.collector.update_policy_weights_()
        return {
            **{k: v / steps for k, v in sums.items()},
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
        new = self.actor.get_dist(flat.select(*self.actor.in_keys))
        return policy_kl(old, new, samples=flat[self.loss.tensor_keys.action]).mean().item()
