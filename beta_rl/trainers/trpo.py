"""TRPO (thesis §4.2, on-policy): per batch, GAE → natural-gradient policy step → critic fit →
observation statistics → weights to the collector workers.

The value function is a tanh MLP fitted to the GAE value targets with Adam minibatch epochs
after each policy step. modular_rl fits it with L-BFGS on the whole batch; Adam minibatches cost
the same per sample whatever the batch size (50,000 frames on Humanoid) and are what current TRPO
implementations (Tianshou, sb3-contrib) use.
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig

from beta_rl.objectives.trpo import TRPOLoss
from beta_rl.trainers import checks
from beta_rl.trainers.common import mlp_actor_critic, on_policy_batch, task_specs
from beta_rl.trainers.loop import Algorithm, Metrics

__all__ = ["TRPO", "build", "fit_critic"]


def build(cfg: DictConfig, observation_spec, action_spec):
    """Actor and critic (:func:`~beta_rl.trainers.common.mlp_actor_critic`) and their shared
    observation norm."""
    nets, actor, critic = mlp_actor_critic(cfg, observation_spec, action_spec)
    return actor, critic, nets.norm


def make_loss(cfg: DictConfig, actor, critic) -> TRPOLoss:
    """The TRPO loss with the options of ``cfg.algo``."""
    algo = cfg.algo
    steps = {key: int(algo[key]) for key in ("cg_iters", "max_backtracks")}
    names = ("max_kl", "cg_damping", "accept_ratio", "entropy_coeff", "gamma", "lmbda")
    return TRPOLoss(actor, critic, **steps, **{key: float(algo[key]) for key in names})


class TRPO(Algorithm):
    """One natural-gradient policy step and an Adam fit of the critic per collected batch."""

    @staticmethod
    def validate(cfg: DictConfig) -> None:
        checks.workers(cfg)
        checks.number(cfg, "algo.gamma", 0.0, 1.0)
        checks.number(cfg, "algo.lmbda", 0.0, 1.0, open_low=False)
        checks.number(cfg, "algo.entropy_coeff", 0.0, open_low=False)
        for key in ("frames_per_batch", "cg_iters", "max_backtracks", "critic_epochs"):
            checks.integer(cfg, f"algo.{key}", 1)
        checks.integer(cfg, "algo.critic_minibatch", 1)
        for key in ("max_kl", "lr_critic", "cg_damping"):
            checks.number(cfg, f"algo.{key}", 0.0)
        checks.number(cfg, "algo.accept_ratio", 0.0, open_low=False)

    def __init__(self, cfg: DictConfig, device: torch.device) -> None:
        super().__init__(cfg, device)
        algo = cfg.algo
        self.frames_per_batch = on_policy_batch(algo)
        observation_spec, self.action_spec = task_specs(cfg)
        self.actor, critic, self.norm = build(cfg, observation_spec, self.action_spec)
        self.loss = make_loss(cfg, self.actor, critic).to(device)
        self.critic_optim = torch.optim.Adam(critic.parameters(), lr=float(algo.lr_critic))
        self.optimizers = {"critic_optim": self.critic_optim}

    def update(self, batch) -> Metrics:
        algo = self.cfg.algo
        batch = batch.reshape(-1, batch.shape[-1]).to(self.device)  # [envs, time]
        self.loss.compute_advantage(batch)
        flat = batch.reshape(-1)
        try:
            info = self.loss.policy_step(flat)
        except FloatingPointError:  # the surrogate's gradient (TRPOLoss checks it)
            raise self.diverged("the surrogate's gradient") from None
        critic_loss = fit_critic(
            self.loss, self.critic_optim, flat, int(algo.critic_epochs), int(algo.critic_minibatch)
        )
        self.check_finite(
            {"trpo/kl": info.kl, "loss/critic": critic_loss}, parameters=self.loss.parameters()
        )
        self.norm.update(flat["observation"])
        self.collector.update_policy_weights_()
        return {
            "loss/critic": critic_loss,
            "trpo/kl": info.kl,
            "trpo/improvement": info.improvement,
            "trpo/expected_improvement": info.expected_improvement,
            "trpo/line_search_steps": info.line_search_steps,
            "trpo/accepted": float(info.accepted),
            "trpo/cg_residual": info.cg_residual,
            "policy/entropy": info.entropy,
        }


def fit_critic(
    loss: TRPOLoss, optim: torch.optim.Optimizer, batch, epochs: int, minibatch: int
) -> float:
    """Adam minibatch epochs on (V(s) − V^target)²; returns the last epoch's mean loss."""
    # Index only what the critic loss reads: a TensorDict indexes every key it holds.
    batch = batch.select(*loss.critic_network.in_keys, loss.tensor_keys.value_target)
    n = batch.numel()
    last = 0.0
    for _ in range(epochs):
        perm = torch.randperm(n, device=batch.device)
        total, count = 0.0, 0
        for start in range(0, n, minibatch):
            value_loss = loss.loss_critic(batch[perm[start : start + minibatch]])
            optim.zero_grad(set_to_none=True)
            value_loss.backward()
            optim.step()
            total, count = total + value_loss.item(), count + 1
        last = total / max(count, 1)
    return last
