"""A batch of gymnasium environments stepped in one process, as one TorchRL environment.

TorchRL's ``GymWrapper`` around a gymnasium ``SyncVectorEnv`` is general (any space, any info
key, autoreset modes) and pays for it on every step: it converts the info dict of every copy
into a TensorDict, swaps the autoreset observation with the final one (``VecGymEnvTransform``),
and converts float64 observations in a separate transform: on the MuJoCo tasks that overhead is
larger than the simulation itself (benchmarks/RESULTS.md). :class:`GymBatchEnv` does only what beta-rl's tasks need: Box observations, Box (or,
to be refused with a clear error, Discrete) actions, float32 tensors, and per-copy resets through
TorchRL's partial-reset protocol (``_reset`` mask), so the final observation of an episode is the
one in ``("next", "observation")`` and a time-limit truncation can be bootstrapped.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase

from beta_rl.errors import ConfigError

__all__ = ["GymBatchEnv"]


def _box_spec(space: gym.spaces.Box, batch: int) -> TensorSpec:
    """A float32 spec ``[batch, *space.shape]``: Bounded where every bound is finite."""
    shape = (batch, *space.shape)
    low, high = (
        torch.tensor(np.broadcast_to(b, space.shape), dtype=torch.float32)
        for b in (space.low, space.high)
    )
    if torch.isfinite(low).all() and torch.isfinite(high).all():
        return Bounded(
            low=low.expand(shape).clone(),
            high=high.expand(shape).clone(),
            shape=shape,
            dtype=torch.float32,
        )
    return Unbounded(shape=shape, dtype=torch.float32)


class GymBatchEnv(EnvBase):
    """``batch_size=[B]`` copies of a gymnasium environment, stepped one after the other.

    Args:
        factories: one callable per copy, each returning a fresh ``gymnasium.Env`` (with its
            ``TimeLimit``, as ``gymnasium.make`` gives it).
        env_id: the task's name, for error messages.
        device: where the returned TensorDicts are put (the simulation runs on CPU).
        info_keys: entries of each step's ``info`` (numbers, e.g. MuJoCo's ``x_velocity``) to
            return as float32 ``[B, 1]`` entries of the same name (as TorchRL's
            ``GymWrapper.set_info_dict_reader``); 0 after a reset. A step whose ``info`` lacks
            one raises.

    Copy ``i`` is seeded with ``seed + i`` at the first reset after ``set_seed(seed)``.
    """

    batch_locked = True

    def __init__(
        self,
        factories: Sequence[Callable[[], gym.Env]],
        env_id: str = "",
        device: str | torch.device = "cpu",
        info_keys: Sequence[str] = (),
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([len(factories)]))
        self.envs = [make() for make in factories]
        first = self.envs[0]
        self.info_keys = tuple(info_keys)
        #: Seconds of simulated time per step (MuJoCo's ``dt``), None where the task has none.
        self.dt = getattr(first.unwrapped, "dt", None)
        name = env_id or str(first.spec.id if first.spec else type(first.unwrapped).__name__)
        obs_space, act_space = first.observation_space, first.action_space
        if not isinstance(obs_space, gym.spaces.Box):
            raise ConfigError(
                f"env.id={name}: observation space {obs_space} is not supported; allowed: "
                "tasks with a Box observation space"
            )
        n = len(self.envs)
        self._obs_shape = obs_space.shape
        info = {k: Unbounded(shape=(n, 1), dtype=torch.float32) for k in self.info_keys}
        self.observation_spec = Composite(observation=_box_spec(obs_space, n), **info, shape=(n,))
        if isinstance(act_space, gym.spaces.Box):
            self.action_spec = _box_spec(act_space, n)
            self._action_dtype = act_space.dtype
        elif isinstance(act_space, gym.spaces.Discrete):
            # Kept as what it is, so that the distribution check names it (no policy here fits).
            self.action_spec = Categorical(int(act_space.n), shape=(n,), dtype=torch.int64)
            self._action_dtype = np.int64
        else:
            raise ConfigError(
                f"env.id={name}: action space {act_space} is not supported; allowed: Box actions"
            )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        flag = dict(n=2, shape=(n, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=Categorical(**flag),
            terminated=Categorical(**flag),
            truncated=Categorical(**flag),
            shape=(n,),
        )
        self._seeds: list[int | None] = [None] * n
        self._obs = np.zeros((n, *self._obs_shape), dtype=np.float32)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = len(self.envs)
        if tensordict is not None and "_reset" in tensordict.keys():  # noqa: SIM118 (a TensorDict has no `in`)
            rows = np.flatnonzero(tensordict.get("_reset").reshape(n).cpu().numpy())
        else:
            rows = range(n)
        obs = self._obs.copy()  # the returned tensors must not change with the next step
        for i in rows:
            obs[i], _ = self.envs[i].reset(seed=self._seeds[i])
            self._seeds[i] = None
        self._obs = obs
        false = torch.zeros(n, 1, dtype=torch.bool, device=self.device)
        info = {k: torch.zeros(n, 1, device=self.device) for k in self.info_keys}
        return TensorDict(
            {
                "observation": self._tensor(obs),
                **info,
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = (
            tensordict.get("action").detach().cpu().numpy().astype(self._action_dtype, copy=False)
        )
        n = len(self.envs)
        obs = np.empty((n, *self._obs_shape), dtype=np.float32)
        reward = np.empty((n, 1), dtype=np.float32)
        terminated = np.empty((n, 1), dtype=bool)
        truncated = np.empty((n, 1), dtype=bool)
        info = np.empty((len(self.info_keys), n, 1), dtype=np.float32)
        for i, env in enumerate(self.envs):
            obs[i], reward[i, 0], terminated[i, 0], truncated[i, 0], step_info = env.step(
                actions[i]
            )
            for j, key in enumerate(self.info_keys):
                info[j, i, 0] = step_info[key]
        self._obs = obs
        terminated_t, truncated_t = self._tensor(terminated), self._tensor(truncated)
        return TensorDict(
            {
                "observation": self._tensor(obs),
                **{k: self._tensor(info[j]) for j, k in enumerate(self.info_keys)},
                "reward": self._tensor(reward),
                "done": terminated_t | truncated_t,
                "terminated": terminated_t,
                "truncated": truncated_t,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._seeds = [None if seed is None else seed + i for i in range(len(self.envs))]

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)
