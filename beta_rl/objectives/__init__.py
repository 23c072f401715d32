"""The algorithms as TorchRL ``LossModule``s."""

from beta_rl.objectives.actor_critic import ActorCriticLoss

__all__ = ["ActorCriticLoss"]
