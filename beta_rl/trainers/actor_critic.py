"""The simple actor-critic of thesis §4.1: 400 random RBF features, a linear actor and a linear
critic on them, advantage = the 1-step TD error (Eq. 2.7, k = 1), plain SGD.

How updates are batched: the task runs as ``algo.num_envs`` copies in one process. Every
collector step gathers one transition from each copy, and each such batch of ``num_envs``
transitions gives one update: the mean of the per-transition 1-step TD actor-critic gradients
(one SGD step for the actor and one for the critic, each with its own learning rate). With
``num_envs=1`` this is the fully online actor-critic of §4.1; more copies average the same
estimator over more states, which lowers its variance and amortizes the per-call overhead.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import ValueOperator

from beta_rl import checks
from beta_rl.arguments import ALGORITHMS
from beta_rl.envs import observation_samples
from beta_rl.models import RBFFeatures, linear_readout
from beta_rl.objectives import ActorCriticLoss
from beta_rl.policies import SamplingPolicy, head_size, make_actor
from beta_rl.trainers.loop import Algorithm, Metrics, own_args

__all__ = ["ActorCritic", "build"]


def build(
    action_spec,
    obs_samples: torch.Tensor,
    *,
    dist: str = "beta",
    dist_options: Mapping[str, Any] | None = None,
    bandwidths: Sequence[float] = (5.0, 2.0, 1.0, 0.5),
    components: int = 100,
    seed: int = 0,
):
    """The RBF-linear actor and critic of §4.1 (features → one linear layer each), the features
    standardized on ``obs_samples``."""
    dist_options = dict(dist_options or {})
    features = RBFFeatures.from_samples(
        obs_samples, bandwidths=list(bandwidths), components=int(components), seed=int(seed)
    )
    outputs = head_size(dist, action_spec.shape[-1], dist_options)
    actor = make_actor(
        nn.Sequential(features, linear_readout(features.out_features, outputs)),
        action_spec,
        dist,
        **dist_options,
    )
    critic = ValueOperator(
        nn.Sequential(copy.deepcopy(features), linear_readout(features.out_features, 1)),
        in_keys=["observation"],
    )
    return actor, critic


class ActorCritic(Algorithm):
    """§4.1's actor-critic: one SGD step of actor and critic per step of the task's copies
    (the ``envs`` of ``env``; 1: the fully online actor-critic).

    Args:
        env: the task; ``**common``: ``dist``, ``dist_options``, ``seed`` and ``device``, as
            every algorithm's (:class:`~beta_rl.trainers.loop.Algorithm`); ``model`` is not
            used: the RBF features take any state vector.
        gamma: the discount.
        entropy_coeff: the entropy bonus's weight.
        lr_actor: SGD's learning rate for the actor.
        lr_critic: SGD's learning rate for the critic (semi-gradient TD(0)).
        max_grad_norm: the gradient-norm clip, actor and critic apart.
        normalize_advantage: divide the actor's TD error by its running RMS (not in §4.1).
        rbf_components: RBF features per bandwidth.
        rbf_bandwidths: the RBF γ values.
        rbf_samples: observations that standardize the state.
    """

    uses_model: ClassVar[bool] = False
    name: ClassVar[str] = "ac"
    ARGS: ClassVar[dict[str, checks.Check]] = ALGORITHMS["ac"].checks

    def __init__(
        self,
        env,
        *,
        gamma: float = 0.995,
        entropy_coeff: float = 0.001,
        lr_actor: float = 0.1,
        lr_critic: float = 1.0,
        max_grad_norm: float = 10.0,
        normalize_advantage: bool = False,
        rbf_components: int = 100,
        rbf_bandwidths: Sequence[float] = (5.0, 2.0, 1.0, 0.5),
        rbf_samples: int = 10000,
        **common: Any,
    ) -> None:
        args = self.check_args(**own_args(locals()))
        super().__init__(env, args, **common)
        self.frames_per_batch = self.env.envs
        self.collect_env = self.env(self.frames_per_batch, self.seed)
        self.action_spec = self.collect_env.action_spec_unbatched
        obs = observation_samples(self.collect_env, args["rbf_samples"], self.seed)
        actor, critic = build(
            self.action_spec,
            obs,
            dist=self.dist,
            dist_options=self.dist_options,
            bandwidths=args["rbf_bandwidths"],
            components=args["rbf_components"],
            seed=self.seed,
        )
        self.actor, critic = actor.to(self.device), critic.to(self.device)
        self.loss = ActorCriticLoss(
            self.actor,
            critic,
            gamma=args["gamma"],
            entropy_coeff=args["entropy_coeff"],
            normalize_advantage=args["normalize_advantage"],
        )
        # Plain SGD, as in the classical linear actor-critic: a step on V(s) is proportional to
        # the TD error, so the semi-gradient TD(0) critic settles on values of any scale, and the
        # actor's step shrinks with the critic's error. Adam's per-weight normalised steps kept
        # the TD errors about 10x larger on Pendulum and drove the policy into a bound.
        self.params = {"actor": list(self.actor.parameters()), "critic": list(critic.parameters())}
        self.max_grad_norm = args["max_grad_norm"]
        self.optim = torch.optim.SGD(
            [
                {"params": self.params["actor"], "lr": args["lr_actor"]},
                {"params": self.params["critic"], "lr": args["lr_critic"]},
            ]
        )
        self.optimizers = {"optim": self.optim}

    def make_collector(self, total_frames: int, seed: int) -> Collector:
        """A collector in this process over the copies built (and seeded) in ``__init__``."""
        return Collector(
            self.collect_env,
            SamplingPolicy(self.actor),
            frames_per_batch=self.frames_per_batch,
            total_frames=total_frames,
            env_device="cpu",
            policy_device=self.device,
            storing_device=self.device,
            auto_register_policy_transforms=False,
        )

    def update(self, batch) -> Metrics:
        out = self.loss(batch)
        loss = out["loss_objective"] + out["loss_entropy"] + out["loss_critic"]
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        norms = {
            name: nn.utils.clip_grad_norm_(params, self.max_grad_norm)
            for name, params in self.params.items()
        }
        self.check_finite({"loss": loss.detach(), **norms})
        self.optim.step()
        return {
            "loss/objective": out["loss_objective"].item(),
            "loss/critic": out["loss_critic"].item(),
            "loss/entropy": out["loss_entropy"].item(),
            "policy/entropy": out["entropy"].item(),
            "policy/advantage_abs": out["advantage_abs"].item(),
            "grad/actor_norm": norms["actor"].item(),
            "grad/critic_norm": norms["critic"].item(),
        }

    def close(self) -> None:
        self.collect_env.close()
