"""Environment factories.

Every task is a batch of ``num_envs`` copies in one process. A gymnasium task is a
:class:`~beta_rl.envs.gym_batch.GymBatchEnv`: the copies stepped one after the other, with
TorchRL's per-copy resets, so the final observation of an episode stays in
``("next", "observation")`` and a time-limit truncation can be bootstrapped. Batching amortizes
the per-call overhead of the policy over many environments.

The off-road task (``id: beta_rl/OffRoad-v0``, ``env=atv``) is a batched TorchRL environment of
its own, :class:`~beta_rl.envs.offroad.OffRoadEnv`: ``num_envs`` vehicles simulated as tensors in
one process (it clips actions and rejects NaN itself), with ``RewardSum`` and ``StepCounter``.

Transforms of the gymnasium tasks, in order: :class:`ClipAction` (the environment receives the
action clipped to the action spec: how §3.2's approach 1 is realised for every task, including
MuJoCo), ``RewardSum`` (``episode_reward``) and ``StepCounter`` (``step_count``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import gymnasium as gym
import torch
from torchrl.data import Bounded, TensorSpec
from torchrl.envs import (
    Compose,
    EnvBase,
    RewardSum,
    StepCounter,
    Transform,
    TransformedEnv,
)

from beta_rl.envs.gym_batch import GymBatchEnv
from beta_rl.envs.offroad import GYM_ID as OFFROAD_ID
from beta_rl.envs.offroad import OffRoadEnv
from beta_rl.errors import ConfigError

# Headless MuJoCo rendering (eval videos) needs EGL or OSMesa; GLFW, MuJoCo's default, needs a
# display. A user's own MUJOCO_GL wins. It must be set before MuJoCo's renderer is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = [
    "ClipAction",
    "EnvFactory",
    "GymBatchEnv",
    "OffRoadEnv",
    "make_env",
    "observation_samples",
]


class ClipAction(Transform):
    """Clip the action sent to the environment to per-dimension bounds, keeping the policy's action.

    An inverse transform: the base environment sees ``clip(action, low, high)`` while the
    TensorDict returned to the caller (and so the replay data and log π) keeps the unclipped
    action. TorchRL's ``ClipTransform`` only takes scalar bounds, hence this class.

    Args:
        low: lower bounds, shape ``[d]``.
        high: upper bounds, shape ``[d]``.
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor, action_key: str = "action"):
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key]
        )
        self.register_buffer("low", torch.as_tensor(low).clone())
        self.register_buffer("high", torch.as_tensor(high).clone())

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        if torch.isnan(action).any():
            raise ValueError("the policy produced a NaN action; allowed: finite actions")
        return torch.maximum(torch.minimum(action, self.high), self.low)


@dataclass(frozen=True)
class EnvFactory:
    """Copies of one task: what :func:`make_env` builds, without the batch size and the seed.

    Picklable (collector workers and evaluation build their own copies with it). An env that
    :func:`make_env` returned carries its factory as ``env.factory``.

    Attributes:
        id: a gymnasium environment id, or ``beta_rl/OffRoad-v0`` (the ATV task, batched).
        kwargs: keyword arguments of ``gymnasium.make`` (of :class:`OffRoadEnv` for the ATV task).
        envs: the copies of one batch: what one collector worker steps together.
        forward_velocity: the step ``info`` entry of a locomotion task's forward velocity
            (MuJoCo's ``x_velocity``), which evaluation reports; ``None``: none.
    """

    id: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    envs: int = 1
    forward_velocity: str | None = None

    def __call__(
        self,
        num_envs: int | None = None,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        info_keys: Sequence[str] = (),
    ) -> TransformedEnv:
        """``num_envs`` copies (default :attr:`envs`) seeded ``seed, seed + 1, ...``
        (:func:`make_env`)."""
        return make_env(
            self.id,
            envs=self.envs if num_envs is None else num_envs,
            seed=seed,
            device=device,
            info_keys=info_keys,
            forward_velocity=self.forward_velocity,
            **self.kwargs,
        )

    @property
    def max_episode_steps(self) -> int:
        """The task's time limit: ``kwargs["max_episode_steps"]``, else gymnasium's ``TimeLimit``."""
        limit = self.kwargs.get("max_episode_steps") or _spec(self.id).max_episode_steps
        if not limit:
            raise ConfigError(
                f"env.id={self.id} has no time limit; set env.kwargs.max_episode_steps"
            )
        return int(limit)


def _spec(env_id: str) -> gym.envs.registration.EnvSpec:
    try:
        return gym.spec(env_id)
    except gym.error.Error as err:
        raise ConfigError(
            f"env.id={env_id}: not a registered gymnasium environment ({err})"
        ) from None


def _gym_factory(env_id: str, kwargs: dict) -> gym.Env:
    return gym.make(env_id, **kwargs)


def make_env(
    env_id: str,
    envs: int = 1,
    seed: int | None = None,
    *,
    device: str | torch.device = "cpu",
    info_keys: Sequence[str] = (),
    forward_velocity: str | None = None,
    **kwargs: Any,
) -> TransformedEnv:
    """A batch of ``envs`` copies of a task, as one TorchRL environment.

    Args:
        env_id: a gymnasium environment id (``"InvertedPendulum-v5"``, your own registered
            task), or ``"beta_rl/OffRoad-v0"``, the ATV task.
        envs: the batch size.
        seed: seeds the copies ``seed, seed + 1, ...``; ``None`` leaves them unseeded.
        device: where the TensorDicts are put (the simulation runs on CPU).
        info_keys: entries of a gymnasium task's step ``info`` returned as entries of the
            step's TensorDict (:class:`~beta_rl.envs.gym_batch.GymBatchEnv`), e.g. the
            ``x_velocity`` that evaluation reports for the locomotion tasks.
        forward_velocity: the ``info`` entry of the task's forward velocity, for evaluation to
            report (its ``factory`` keeps it; this env returns it only if in ``info_keys``).
        **kwargs: the task's own arguments (``gymnasium.make``'s, or :class:`OffRoadEnv`'s).

    Returns:
        A ``TransformedEnv`` with ``batch_size=[envs]``; its ``factory`` (an :class:`EnvFactory`)
        builds more copies, as the algorithms do for their workers and evaluation.
    """
    factory = EnvFactory(env_id, kwargs, int(envs), forward_velocity)
    if env_id == OFFROAD_ID:
        try:
            base = OffRoadEnv(batch_size=[envs], device=device, seed=seed or 0, **kwargs)
        except ConfigError:  # already names its key (a bad map file)
            raise
        except (TypeError, ValueError) as err:
            raise ConfigError(f"env.kwargs: {err}") from None
        env = TransformedEnv(base, Compose(RewardSum(), StepCounter()))
        env.factory = factory
        return env
    _spec(env_id)
    try:
        base = GymBatchEnv(
            [partial(_gym_factory, env_id, kwargs) for _ in range(envs)],
            env_id,
            device=device,
            info_keys=info_keys,
        )
    except gym.error.DependencyNotInstalled as err:  # a MuJoCo task without the mujoco package
        extra = "beta-rl[mujoco]" if "mujoco" in str(err).lower() else "its package"
        raise ConfigError(
            f"env.id={env_id}: needs a package not installed here ({str(err).splitlines()[0]}); "
            f"allowed: install {extra}, or a task whose packages are installed"
        ) from None
    spec = base.action_spec
    transforms: list[Transform] = []
    if isinstance(spec, Bounded):
        low, high = (b.reshape(-1, spec.shape[-1])[0] for b in (spec.space.low, spec.space.high))
        transforms.append(ClipAction(low, high))
    env = TransformedEnv(base, Compose(*transforms, RewardSum(), StepCounter()))
    if seed is not None:
        env.set_seed(seed)
    env.factory = factory
    return env


def observation_samples(env: EnvBase, n: int, seed: int) -> torch.Tensor:
    """Observations to standardize features with (§4.1): uniform samples of a bounded observation
    space, otherwise the observations of a random-action rollout of about ``n`` steps."""
    spec: TensorSpec = env.observation_spec["observation"]
    if (
        isinstance(spec, Bounded)
        and torch.isfinite(spec.space.low).all()
        and torch.isfinite(spec.space.high).all()
    ):
        gen = torch.Generator().manual_seed(seed)
        low = spec.space.low.reshape(-1, spec.shape[-1])[0].cpu()
        high = spec.space.high.reshape(-1, spec.shape[-1])[0].cpu()
        return low + (high - low) * torch.rand(n, low.shape[0], generator=gen)
    steps = max(1, n // env.batch_size.numel())
    rollout = env.rollout(steps, break_when_any_done=False)
    return rollout["observation"].reshape(-1, spec.shape[-1]).cpu()
