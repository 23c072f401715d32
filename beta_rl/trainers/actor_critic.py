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

import torch
from omegaconf import DictConfig
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import ValueOperator

from beta_rl.envs import make_env, observation_samples
from beta_rl.envs.offroad import GYM_ID as OFFROAD_ID
from beta_rl.errors import ConfigError
from beta_rl.models import RBFFeatures, linear_readout
from beta_rl.objectives import ActorCriticLoss
from beta_rl.policies import head_size
from beta_rl.trainers import checks
from beta_rl.trainers.common import actor_from_config
from beta_rl.trainers.loop import Algorithm, Metrics

__all__ = ["ActorCritic", "build"]


def build(cfg: DictConfig, action_spec, obs_samples: torch.Tensor):
    """The RBF-linear actor and critic of §4.1 (features → one linear layer each)."""
    algo = cfg.algo
    features = RBFFeatures.from_samples(
        obs_samples,
        bandwidths=list(algo.rbf.bandwidths),
        components=int(algo.rbf.components),
        seed=int(cfg.seed),
    )
    action_dim = action_spec.shape[-1]
    actor = actor_from_config(
        cfg.dist,
        nn.Sequential(
            features, linear_readout(features.out_features, head_size(cfg.dist, action_dim))
        ),
        action_spec,
    )
    critic = ValueOperator(
        nn.Sequential(copy.deepcopy(features), linear_readout(features.out_features, 1)),
        in_keys=["observation"],
    )
    return actor, critic


class ActorCritic(Algorithm):
    """§4.1's actor-critic: one SGD step of actor and critic per step of the ``num_envs`` copies."""

    @staticmethod
    def check_env(cfg: DictConfig, env) -> None:
        """None: the RBF features take any state vector; ``model`` is not used."""

    @staticmethod
    def validate(cfg: DictConfig) -> None:
        if checks.get(cfg, "env.id") == OFFROAD_ID:
            raise ConfigError(
                "algo=ac with env=atv: the §4.1 actor-critic uses RBF features of a state vector "
                "and cannot read the local map; allowed with env=atv: algo=trpo, algo=acer"
            )
        checks.integer(cfg, "algo.num_envs", 1)
        checks.number(cfg, "algo.gamma", 0.0, 1.0)
        checks.number(cfg, "algo.entropy_coeff", 0.0, open_low=False)
        checks.number(cfg, "algo.lr_actor", 0.0)
        checks.number(cfg, "algo.lr_critic", 0.0)
        checks.number(cfg, "algo.max_grad_norm", 0.0)
        checks.boolean(cfg, "algo.normalize_advantage")
        checks.integer(cfg, "algo.rbf.components", 1)
        checks.integer(cfg, "algo.rbf.samples", 2)
        bandwidths = checks.get(cfg, "algo.rbf.bandwidths")
        if not bandwidths or any(
            isinstance(b, bool) or not isinstance(b, (int, float)) or b <= 0 for b in bandwidths
        ):
            raise ConfigError(f"algo.rbf.bandwidths={list(bandwidths)}: must be positive numbers")

    def __init__(self, cfg: DictConfig, device: torch.device) -> None:
        super().__init__(cfg, device)
        algo = cfg.algo
        self.frames_per_batch = int(algo.num_envs)
        self.env = make_env(cfg.env, num_envs=self.frames_per_batch, seed=int(cfg.seed))
        self.action_spec = self.env.action_spec_unbatched
        obs = observation_samples(self.env, int(algo.rbf.samples), int(cfg.seed))
        actor, critic = build(cfg, self.action_spec, obs)
        self.actor, critic = actor.to(device), critic.to(device)
        self.loss = ActorCriticLoss(
            self.actor,
            critic,
            gamma=float(algo.gamma),
            entropy_coeff=float(algo.entropy_coeff),
            normalize_advantage=bool(algo.normalize_advantage),
        )
        # Plain SGD, as in the classical linear actor-critic: a step on V(s) is proportional to
        # the TD error, so the semi-gradient TD(0) critic settles on values of any scale, and the
        # actor's step shrinks with the critic's error. Adam's per-weight normalised steps kept
        # the TD errors about 10x larger on Pendulum and drove the policy into a bound.
        self.params = {"actor": list(self.actor.parameters()), "critic": list(critic.parameters())}
        self.max_grad_norm = float(algo.max_grad_norm)
        self.optim = torch.optim.SGD(
            [
                {"params": self.params["actor"], "lr": float(algo.lr_actor)},
                {"params": self.params["critic"], "lr": float(algo.lr_critic)},
            ]
        )
        self.optimizers = {"optim": self.optim}

    def make_collector(self, total_frames: int, seed: int) -> Collector:
        """A collector in this process over the copies built (and seeded) in ``__init__``."""
        return Collector(
            self.env,
            self.actor,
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
        self.env.close()
