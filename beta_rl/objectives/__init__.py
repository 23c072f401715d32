"""The algorithms as TorchRL ``LossModule``s."""

from beta_rl.objectives.acer import ACERLoss
from beta_rl.objectives.actor_critic import ActorCriticLoss
from beta_rl.objectives.trpo import TRPOLoss

__all__ = ["ACERLoss", "ActorCriticLoss", "TRPOLoss"]
