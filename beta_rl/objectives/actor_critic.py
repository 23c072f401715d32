"""The simple actor-critic of thesis §4.1 as a TorchRL ``LossModule``.

The policy gradient of Eq. 2.4 with the 1-step TD error as the advantage (Eq. 2.7 with k = 1):
δ = r + γ·V(s')·(1 − terminated) − V(s). TorchRL's ``A2CLoss`` computes exactly
−E[log π(a|s)·Â] − c_H·H[π] + (V(s) − target)² for any value estimator, so this class is that loss
with §4.1's choices made the defaults: TorchRL's ``TD0Estimator`` (the target r + γV(s'), with V(s')
from detached critic parameters: a semi-gradient TD(0) critic), squared-error critic loss,
entropy bonus 0.001 and γ = 0.995 (§4). A time-limit truncation bootstraps from V(s'); only a
termination cuts the return.

With ``normalize_advantage`` the actor's δ is divided by its running root mean square (an
exponential average of the batches' mean δ², rate 0.01 per update, checkpointed with the loss),
so that the actor's step does not depend on the reward's scale; the critic's target is unchanged.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torchrl.objectives import A2CLoss
from torchrl.objectives.utils import ValueEstimators

__all__ = ["ActorCriticLoss"]


class ActorCriticLoss(A2CLoss):
    """1-step TD actor-critic loss (thesis §4.1).

    Args:
        actor_network: a ``ProbabilisticActor`` (e.g. from :func:`beta_rl.policies.make_actor`).
        critic_network: a state-value module writing ``state_value``.
        gamma: discount factor (0.995, thesis §4).
        entropy_coeff: weight of the entropy bonus (0.001, thesis §4).
        normalize_advantage: divide δ by its running RMS in the actor's loss (off: §4.1's plain
            δ).

    Returns from ``forward``: ``loss_objective``, ``loss_entropy``, ``loss_critic`` (sum them for
    backward) and the detached diagnostics ``entropy``, ``advantage_mean``, ``advantage_abs``.
    """

    default_value_estimator = ValueEstimators.TD0

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        *,
        gamma: float = 0.995,
        entropy_coeff: float = 0.001,
        normalize_advantage: bool = False,
    ) -> None:
        super().__init__(
            actor_network,
            critic_network,
            entropy_coeff=entropy_coeff,
            loss_critic_type="l2",
            separate_losses=True,
        )
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        self.normalize_advantage = normalize_advantage
        if normalize_advantage:  # only then: a plain loss's state_dict (checkpoints) is as before
            self.register_buffer("advantage_ms", torch.zeros(()))  # running mean of δ²; 0: none

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.clone(False)
        self.value_estimator(
            tensordict,
            params=self._cached_detach_critic_network_params,
            target_params=self.target_critic_network_params,
        )
        advantage = tensordict.get(self.tensor_keys.advantage).detach()
        if self.normalize_advantage:
            ms, seen = advantage.pow(2).mean(), self.advantage_ms
            self.advantage_ms.copy_(torch.where(seen > 0, 0.99 * seen + 0.01 * ms, ms))
            scaled = advantage / (self.advantage_ms.sqrt() + 1e-8)
            tensordict.set(self.tensor_keys.advantage, scaled)
        out = super().forward(tensordict)
        out.set("advantage_mean", advantage.mean())
        out.set("advantage_abs", advantage.abs().mean())
        return out
