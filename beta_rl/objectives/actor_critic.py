"""The simple actor-critic of thesis §4.1 as a TorchRL ``LossModule``.

The policy gradient of Eq. 2.4 with the 1-step TD error as the advantage (Eq. 2.7 with k = 1):
δ = r + γ·V(s')·(1 − terminated) − V(s). TorchRL's ``A2CLoss`` computes exactly
−E[log π(a|s)·Â] − c_H·H[π] + (V(s) − target)² for any value estimator, so this class is that loss
with §4.1's choices made the defaults: TorchRL's ``TD0Estimator`` (the target r + γV(s'), with V(s')
from detached critic parameters: a semi-gradient TD(0) critic), squared-error critic loss,
entropy bonus 0.001 and γ = 0.995 (§4). A time-limit truncation bootstraps from V(s'); only a
termination cuts the return.
"""

from __future__ import annotations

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
    ) -> None:
        super().__init__(
            actor_network,
            critic_network,
            entropy_coeff=entropy_coeff,
            loss_critic_type="l2",
            separate_losses=True,
        )
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.clone(False)
        self.value_estimator(
            tensordict,
            params=self._cached_detach_critic_network_params,
            target_params=self.target_critic_network_params,
        )
        advantage = tensordict.get(self.tensor_keys.advantage).detach()
        out = super().forward(tensordict)
        out.set("advantage_mean", advantage.mean())
        out.set("advantage_abs", advantage.abs().mean())
        return out
