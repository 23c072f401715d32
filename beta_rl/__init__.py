"""beta-rl: the Beta policy for bounded continuous control, as a first-class TorchRL policy.

Chou, Maturana & Scherer, "Improving Stochastic Policy Gradients in Continuous Control with Deep
Reinforcement Learning using the Beta Distribution" (ICML 2017); Chou, "The Beta Policy for
Continuous Control Reinforcement Learning" (CMU thesis, 2017).
"""

from __future__ import annotations

from beta_rl.distributions import BoundedNormal, ScaledBeta
from beta_rl.envs.offroad import register as _register_offroad
from beta_rl.errors import ConfigError

_register_offroad()  # gymnasium.make("beta_rl/OffRoad-v0")

__all__ = ["BoundedNormal", "ConfigError", "ScaledBeta", "__version__"]
__version__ = "0.1.0"
