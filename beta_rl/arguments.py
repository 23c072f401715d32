"""The arguments of the library's classes and their checks, in a module that imports nothing
heavy (the standard library and :mod:`beta_rl.checks`): each class reads its checks from here,
and the CLI checks a config against the same ones before it imports torch, so that a bad value
is one line at once.

* :data:`ALGORITHMS`: each algorithm's own keyword arguments (``ActorCritic.ARGS``, ...), and
  the distributions or tasks it refuses;
* :data:`OPTIONS` and :data:`DIST_OPTIONS`: the options of the built-in policy families
  (``make_actor``'s keywords) and their checks;
* :data:`MODEL_OPTIONS`, :data:`LOGGERS`, :data:`WANDB_MODES`: the networks' and the loggers'
  choices.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from beta_rl import checks
from beta_rl.errors import ConfigError

__all__ = [
    "ALGORITHMS",
    "CLIP_MODES",
    "DEFAULT_COMPONENTS",
    "DIST_OPTIONS",
    "LOGGERS",
    "MODELS",
    "MODEL_OPTIONS",
    "OFFROAD_ID",
    "OPTIONS",
    "SIGMA_MODES",
    "WANDB_MODES",
    "AlgorithmArguments",
    "check_dist_options",
    "device_name",
]

OFFROAD_ID = "beta_rl/OffRoad-v0"  # the ATV task's gymnasium id

# -- the policies -------------------------------------------------------------------------------
CLIP_MODES = ("env", "action")  # §3.2's approaches 1 and 2 for a clipped Gaussian
SIGMA_MODES = ("softplus", "tanh")  # σ² = h²·softplus (§4), or σ by tanh in [1e-4, h] (§4.2)
DEFAULT_COMPONENTS = 2  # K of dist=beta_mixture when a config does not say


def _components(value: Any, options: Mapping[str, Any]) -> int:
    return checks.integer(1)("dist.components", value)


def _sigma_init(value: Any, options: Mapping[str, Any]) -> Any:
    """σ/h at a zero network output: > 0, and < 1 with ``sigma=tanh`` (its σ is at most h). The
    bound that depends on the action range (tanh's σ ≥ 1e-4) is the head's."""
    if value is None:
        return None
    high = 1.0 if options.get("sigma") == "tanh" else float("inf")
    checks.number(0.0, high)("dist.sigma_init", value)
    if value == high:
        raise ConfigError(f"dist.sigma_init={value}: must be < 1 (σ/h) with sigma=tanh")
    return value


def _choice(key: str, allowed: tuple[str, ...]) -> Callable[[Any, Mapping[str, Any]], Any]:
    check = checks.choice(*allowed)
    return lambda value, options: check(f"dist.{key}", value)


#: The options a policy family may read, by name: each one's check, ``(value, all options) ->
#: value`` or a one-line ``ConfigError`` naming ``dist.<option>``.
OPTIONS: dict[str, Callable[[Any, Mapping[str, Any]], Any]] = {
    "clip": _choice("clip", CLIP_MODES),
    "sigma": _choice("sigma", SIGMA_MODES),
    "sigma_init": _sigma_init,
    "components": _components,
}
_SIGMA_OPTIONS = ("sigma", "sigma_init")
#: The options each built-in family reads (``beta_rl.policies.FAMILIES``' ``options``).
DIST_OPTIONS: dict[str, tuple[str, ...]] = {
    "beta": (),
    "gaussian": ("clip", *_SIGMA_OPTIONS),
    "tanh_normal": _SIGMA_OPTIONS,
    "truncated_normal": _SIGMA_OPTIONS,
    "beta_mixture": ("components",),
}


def check_dist_options(
    name: str, reads: tuple[str, ...], options: Mapping[str, Any]
) -> dict[str, Any]:
    """The options given for the family ``name`` that reads ``reads`` (``None``: the default),
    checked.

    Raises:
        ConfigError: for an option the family does not read, or a bad value of one it does.
    """
    for key, value in options.items():
        if key not in reads:
            allowed = ", ".join(f"dist.{o}" for o in reads) or "none"
            raise ConfigError(
                f"dist.{key}={value}: dist={name} has no option {key}; allowed options: {allowed}"
            )
    given = {k: v for k, v in options.items() if v is not None}
    return {key: OPTIONS[key](value, given) for key, value in given.items()}


# -- the device ---------------------------------------------------------------------------------
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?|mps)$")


def device_name(value: Any) -> str:
    """A device's name as the algorithms take it: ``auto``, ``cpu``, ``cuda``, ``cuda:N`` or
    ``mps`` (whether it exists here is torch's answer, ``resolve_device``'s)."""
    if not isinstance(value, str) or not _DEVICE.match(value):
        raise ConfigError(f"device={value}; allowed: auto, cpu, cuda, cuda:N, mps")
    return value


# -- the networks and the loggers ---------------------------------------------------------------
#: The observation networks and each one's options (``ConvEncoder``'s arguments).
MODEL_OPTIONS = {"mlp": (), "conv": ("channels", "kernels", "strides", "features")}
MODELS = tuple(MODEL_OPTIONS)
LOGGERS = ("wandb", "csv", "tensorboard", "none")
WANDB_MODES = ("offline", "online", "disabled")


# -- the algorithms -----------------------------------------------------------------------------
def _refuse_nothing(dist: str, env_id: str) -> None:
    return None


def _refuse_the_atv(dist: str, env_id: str) -> None:
    if env_id == OFFROAD_ID:
        raise ConfigError(
            "algo=ac with env=atv: the §4.1 actor-critic uses RBF features of a state vector "
            "and cannot read the local map; allowed with env=atv: algo=trpo, algo=acer"
        )


def _refuse_the_mixture(dist: str, env_id: str) -> None:
    if dist == "beta_mixture":
        raise ConfigError(
            "algo=acer with dist=beta_mixture: ACER's trust region works on the gradients of "
            "the exact KL with respect to the distribution statistics, and a Beta mixture has "
            "only a bound on its KL; allowed with dist=beta_mixture: algo=ac, algo=trpo"
        )


@dataclass(frozen=True)
class AlgorithmArguments:
    """What is known of an algorithm before its class is imported.

    Attributes:
        name: ``algo.name``.
        target: the class, as ``algo._target_`` names it.
        checks: its own keyword arguments' checks, by name (the class's ``ARGS``).
        refuse: ``(dist, env_id) -> None``, a one-line ``ConfigError`` for a distribution or a
            task it cannot serve (the class's ``check_setting``).
    """

    name: str
    target: str
    checks: dict[str, checks.Check] = field(default_factory=dict)
    refuse: Callable[[str, str], None] = _refuse_nothing


#: The built-in algorithms, by ``algo.name``.
ALGORITHMS: dict[str, AlgorithmArguments] = {
    a.name: a
    for a in (
        AlgorithmArguments(
            "ac",
            "beta_rl.trainers.actor_critic.ActorCritic",
            {
                "gamma": checks.number(0.0, 1.0),
                "entropy_coeff": checks.number(0.0, open_low=False),
                "lr_actor": checks.number(0.0),
                "lr_critic": checks.number(0.0),
                "max_grad_norm": checks.number(0.0),
                "normalize_advantage": checks.boolean,
                "rbf_components": checks.integer(1),
                "rbf_bandwidths": checks.positive_numbers,
                "rbf_samples": checks.integer(2),
            },
            _refuse_the_atv,
        ),
        AlgorithmArguments(
            "trpo",
            "beta_rl.trainers.trpo.TRPO",
            {
                "num_workers": checks.workers,
                "frames_per_batch": checks.integer(1),
                "max_kl": checks.number(0.0),
                "cg_iters": checks.integer(1),
                "cg_damping": checks.number(0.0),
                "max_backtracks": checks.integer(1),
                "accept_ratio": checks.number(0.0, open_low=False),
                "gamma": checks.number(0.0, 1.0),
                "lmbda": checks.number(0.0, 1.0, open_low=False),
                "entropy_coeff": checks.number(0.0, open_low=False),
                "hidden": checks.sizes,
                "lr_critic": checks.number(0.0),
                "critic_epochs": checks.integer(1),
                "critic_minibatch": checks.integer(1),
            },
        ),
        AlgorithmArguments(
            "acer",
            "beta_rl.trainers.acer.ACER",
            {
                "num_workers": checks.workers,
                "segment_length": checks.integer(1),
                "segments_per_update": checks.integer(1),
                "buffer_frames": checks.integer(1),
                "replay_start_frames": checks.integer(0),
                "replay_ratio": checks.number(0.0, open_low=False),
                "lr": checks.number(0.0),
                "gamma": checks.number(0.0, 1.0),
                "lmbda": checks.number(0.0, 1.0, open_low=False),
                "truncation": checks.number(0.0),
                "delta": checks.number(0.0),
                "sdn_samples": checks.integer(1),
                "average_decay": checks.number(0.0, 1.0, open_low=False),
                "entropy_coeff": checks.number(0.0, open_low=False),
                "use_opc": checks.boolean,
                "max_grad_norm": checks.number(0.0),
                "hidden": checks.sizes,
                "compile": checks.boolean,
                "learners": checks.integer(1),
                "checkpoint_replay_mb": checks.number(0.0, open_low=False),
            },
            _refuse_the_mixture,
        ),
        AlgorithmArguments(
            "ppo",
            "beta_rl.trainers.ppo.PPO",
            {
                "num_workers": checks.workers,
                "frames_per_batch": checks.integer(1),
                "epochs": checks.integer(1),
                "minibatch_size": checks.integer(1),
                "lr": checks.number(0.0),
                "anneal_lr": checks.boolean,
                "gamma": checks.number(0.0, 1.0),
                "lmbda": checks.number(0.0, 1.0, open_low=False),
                "clip_epsilon": checks.number(0.0),
                "normalize_advantage": checks.boolean,
                "entropy_coeff": checks.number(0.0, open_low=False),
                "critic_coeff": checks.number(0.0),
                "loss_critic_type": checks.choice("l2", "smooth_l1", "l1"),
                "clip_value": checks.optional(checks.number(0.0)),
                "max_grad_norm": checks.number(0.0),
                "hidden": checks.sizes,
                "compile": checks.boolean,
            },
        ),
    )
}
