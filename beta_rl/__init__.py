"""beta-rl: the Beta policy for bounded continuous control, as a first-class TorchRL policy.

Chou, Maturana & Scherer, "Improving Stochastic Policy Gradients in Continuous Control with Deep
Reinforcement Learning using the Beta Distribution" (ICML 2017); Chou, "The Beta Policy for
Continuous Control Reinforcement Learning" (CMU thesis, 2017).
"""

from __future__ import annotations

from omegaconf import OmegaConf as _OmegaConf

from beta_rl.distributions import BoundedNormal, ScaledBeta
from beta_rl.envs.offroad import register as _register_offroad
from beta_rl.errors import ConfigError

_register_offroad()  # gymnasium.make("beta_rl/OffRoad-v0")


def _loguniform(low: float, high: float, seed: int) -> float:
    """``${loguniform:LOW,HIGH,SEED}``: a log-uniform draw in [LOW, HIGH], the same for the same
    seed (the experiment presets draw each job's learning rate this way)."""
    import math
    import random

    if not 0 < float(low) < float(high):
        raise ValueError(f"loguniform:{low},{high}: need 0 < low < high")
    u = random.Random(f"loguniform-{int(seed)}").random()
    return math.exp(math.log(float(low)) + u * (math.log(float(high)) - math.log(float(low))))


if not _OmegaConf.has_resolver("loguniform"):
    _OmegaConf.register_new_resolver("loguniform", _loguniform)

__all__ = ["BoundedNormal", "ConfigError", "ScaledBeta", "__version__"]
__version__ = "0.1.0"
