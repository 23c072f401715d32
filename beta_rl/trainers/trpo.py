"""TRPO (thesis §4.2, on-policy): per batch, GAE → natural-gradient policy step → critic fit →
observation statistics → weights to the collector workers.

The value function is a tanh MLP fitted to the GAE value targets with Adam minibatch epochs
after each policy step. modular_rl fits it with L-BFGS on the whole batch; Adam minibatches cost
the same per sample whatever the batch size (50,000 frames on Humanoid) and are what current TRPO
implementations (Tianshou, sb3-contrib) use.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import torch

from beta_rl import checks
from beta_rl.arguments import ALGORITHMS
from beta_rl.objectives.trpo import TRPOLoss
from beta_rl.trainers.loop import Algorithm, Metrics, own_args

__all__ = ["TRPO", "fit_critic"]


class TRPO(Algorithm):
    """One natural-gradient policy step and an Adam fit of the critic per collected batch.

    Args:
        env: the task; ``**common``: ``dist``, ``dist_options``, ``model``, ``model_options``,
            ``seed`` and ``device``, as every algorithm's (:class:`~beta_rl.trainers.loop.Algorithm`).
        num_workers: collector processes (``auto``: one per available core).
        frames_per_batch: frames per policy step (rounded up to whole steps of every copy).
        max_kl: the trust region δ on the mean KL.
        cg_iters: conjugate-gradient iterations.
        cg_damping: the Fisher matrix's damping.
        max_backtracks: line-search halvings.
        accept_ratio: the least actual / expected improvement a step must reach.
        gamma: the discount.
        lmbda: GAE's λ.
        entropy_coeff: the entropy bonus's weight.
        hidden: the tanh MLPs' hidden layer sizes (policy and value).
        lr_critic: Adam's learning rate for the value function.
        critic_epochs: Adam epochs over each batch.
        critic_minibatch: samples of one critic step.
    """

    name: ClassVar[str] = "trpo"
    ARGS: ClassVar[dict[str, checks.Check]] = ALGORITHMS["trpo"].checks

    def __init__(
        self,
        env,
        *,
        num_workers: int | str = "auto",
        frames_per_batch: int = 5000,
        max_kl: float = 0.01,
        cg_iters: int = 10,
        cg_damping: float = 0.1,
        max_backtracks: int = 10,
        accept_ratio: float = 0.1,
        gamma: float = 0.995,
        lmbda: float = 0.97,
        entropy_coeff: float = 0.001,
        hidden: Sequence[int] = (64, 64),
        lr_critic: float = 0.001,
        critic_epochs: int = 5,
        critic_minibatch: int = 256,
        **common: Any,
    ) -> None:
        args = self.check_args(**own_args(locals()))
        super().__init__(env, args, **common)
        critic = self._on_policy_networks(env)
        names = ("cg_iters", "max_backtracks", "max_kl", "cg_damping", "accept_ratio")
        self.loss = TRPOLoss(
            self.actor,
            critic,
            entropy_coeff=args["entropy_coeff"],
            gamma=args["gamma"],
            lmbda=args["lmbda"],
            **{key: args[key] for key in names},
        ).to(self.device)
        self.critic_optim = torch.optim.Adam(critic.parameters(), lr=args["lr_critic"])
        self.optimizers = {"critic_optim": self.critic_optim}

    def update(self, batch) -> Metrics:
        batch = batch.reshape(-1, batch.shape[-1]).to(self.device)  # [envs, time]
        self.loss.compute_advantage(batch)
        flat = batch.reshape(-1)
        try:
            info = self.loss.policy_step(flat)
        except FloatingPointError:  # the surrogate's gradient (TRPOLoss checks it)
            raise self.diverged("the surrogate's gradient") from None
        critic_loss = fit_critic(
            self.loss,
            self.critic_optim,
            flat,
            self.args["critic_epochs"],
            self.args["critic_minibatch"],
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
