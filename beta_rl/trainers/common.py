"""Pieces every training loop shares: progress bar, episode statistics, deterministic evaluation."""

from __future__ import annotations

import os
import sys
import warnings
from functools import partial
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm import tqdm

from beta_rl.envs import env_kwargs, make_env
from beta_rl.errors import ConfigError, TrainingDiverged
from beta_rl.policies import DEFAULT_COMPONENTS, make_actor, param_keys

__all__ = [
    "Progress",
    "actor_from_config",
    "check_rendering",
    "diverged",
    "ensure_finite",
    "episode_metrics",
    "evaluate",
    "make_collector",
    "num_workers",
    "policy_metrics",
    "record_video",
]


class Progress:
    """A tqdm bar over environment frames showing the latest training and evaluation returns."""

    def __init__(self, total_frames: int) -> None:
        self._bar = tqdm(
            total=total_frames,
            unit="frames",
            unit_scale=True,
            dynamic_ncols=True,
            mininterval=1.0,
            file=sys.stderr,
        )
        self._post: dict[str, str] = {}

    def update(self, frames: int) -> None:
        self._bar.update(frames)

    def set_return(self, value: float | None) -> None:
        if value is not None:
            self._post["return"] = f"{value:.1f}"
            self._bar.set_postfix(self._post, refresh=False)

    def set_eval(self, value: float) -> None:
        self._post["eval"] = f"{value:.1f}"
        self._bar.set_postfix(self._post, refresh=False)

    def close(self) -> None:
        self._bar.close()


def actor_from_config(
    dist_cfg: DictConfig, network: torch.nn.Module, action_spec, in_keys: list[str] | None = None
):
    """:func:`~beta_rl.policies.make_actor` with the options of a ``dist`` config group."""
    return make_actor(
        network,
        action_spec,
        dist_cfg.name,
        clip=dist_cfg.get("clip", "env"),
        sigma=dist_cfg.get("sigma", "softplus"),
        in_keys=in_keys,
        components=dist_cfg.get("components", DEFAULT_COMPONENTS),
    )


def ensure_finite(
    values: dict[str, float | torch.Tensor],
    *,
    iteration: int,
    checkpoint: Path | None = None,
    parameters=None,
) -> None:
    """Stop training at the first NaN or inf among ``values`` (losses, gradient norms) or in
    ``parameters``, with a message naming the iteration and the last good checkpoint.

    Raises:
        TrainingDiverged: before the bad update is applied or checkpointed.
    """
    bad = [
        f"{k}={float(v)}" for k, v in values.items() if not torch.isfinite(torch.as_tensor(v)).all()
    ]
    if parameters is not None and not bad:
        bad = ["a parameter"] if any(not torch.isfinite(p).all() for p in parameters) else []
    if bad:
        raise diverged(", ".join(bad), iteration, checkpoint)


def diverged(what: str, iteration: int, checkpoint: Path | None = None) -> TrainingDiverged:
    """The :class:`TrainingDiverged` error for ``what`` (e.g. ``loss=nan``) at ``iteration``."""
    saved = (
        f"the last good checkpoint is {checkpoint} (resume=PATH continues from it)"
        if checkpoint is not None and Path(checkpoint).exists()
        else "no checkpoint had been written yet"
    )
    return TrainingDiverged(
        f"iteration {iteration}: {what} is not finite; training stopped, {saved}"
    )


def num_workers(value: int | str) -> int:
    """``algo.num_workers``: an integer, or ``auto`` for one collector process per CPU core this
    job may use: a SLURM job's ``cpus_per_task``, else the cores of this process's affinity
    mask (not every core of a shared node)."""
    if value != "auto":
        return int(value)
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "")
    if slurm.isdigit() and int(slurm) > 0:
        return int(slurm)
    return max(
        1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    )


def make_collector(
    env_cfg: DictConfig,
    policy,
    *,
    workers: int,
    envs_per_worker: int,
    frames_per_batch: int,
    total_frames: int,
    seed: int,
):
    """Collect with ``workers`` processes (TorchRL's ``MultiSyncCollector``), each stepping
    ``envs_per_worker`` copies of the task as one batched env, so that the per-call cost of the
    policy is shared by many environments; 1 worker: a plain ``Collector`` in this process.

    Batches come as ``[workers, envs_per_worker, time]`` (``[envs_per_worker, time]`` for one
    worker); worker w's copies are seeded from ``seed + 1000·(w + 1)``. Call
    ``update_policy_weights_()`` after each update to push the weights to the workers.
    """
    factories = [
        partial(make_env, env_cfg, envs_per_worker, seed + 1000 * (w + 1)) for w in range(workers)
    ]
    common = dict(
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        device="cpu",
        storing_device="cpu",
    )
    if workers == 1:
        return Collector(factories[0](), policy, auto_register_policy_transforms=False, **common)
    # The workers read the learner's weights in place (no copy per update): safe here, since a
    # synchronous collector's workers are idle while the learner updates. TorchRL 0.15 warns
    # unless this is said explicitly (its default becomes a private copy per worker in 0.16).
    sync = SharedMemWeightSyncScheme(atomic=False)
    return MultiSyncCollector(
        factories, policy, cat_results="stack", weight_sync_schemes={"policy": sync}, **common
    )


def episode_metrics(batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """Returns and lengths of the episodes that ended in a collected batch (RewardSum/StepCounter)."""
    done = batch["next", "done"].squeeze(-1)
    return {
        "returns": batch["next", "episode_reward"].squeeze(-1)[done].detach().cpu(),
        "lengths": batch["next", "step_count"].squeeze(-1)[done].detach().cpu(),
    }


def policy_metrics(batch: TensorDictBase, dist: str) -> dict[str, float]:
    """Batch means of the distribution parameters: α and β, or μ and σ; for a Beta mixture α and
    β over all components and ``policy/max_weight``, the mean weight of the heaviest component
    (1/K: the components share the mass evenly; 1: one component has it all)."""
    if dist == "beta_mixture":
        logits, alpha, beta = (batch[k] for k in param_keys(dist))
        return {
            "policy/alpha": alpha.mean().item(),
            "policy/beta": beta.mean().item(),
            "policy/max_weight": logits.softmax(-1).amax(-1).mean().item(),
        }
    k1, k2 = param_keys(dist)
    names = ("alpha", "beta") if dist == "beta" else ("mu", "sigma")
    return {
        f"policy/{names[0]}": batch[k1].mean().item(),
        f"policy/{names[1]}": batch[k2].mean().item(),
    }


@torch.no_grad()
def evaluate(env: EnvBase, actor, max_steps: int) -> float:
    """Mean return of the first episode of every copy in ``env`` under the deterministic policy
    (``deterministic_sample``: the mean action). Stops as soon as every copy has finished one
    episode, or after ``max_steps`` steps."""
    td = env.reset()
    n = env.batch_size.numel()
    returns = torch.zeros(n)
    finished = torch.zeros(n, dtype=torch.bool)
    device = next(actor.parameters()).device
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(max_steps):
            td = actor(td.to(device)).to(env.device)
            td, td_next = env.step_and_maybe_reset(td)
            reward = td["next", "reward"].reshape(n).cpu()
            returns += torch.where(finished, torch.zeros_like(reward), reward)
            finished |= td["next", "done"].reshape(n).cpu()
            if finished.all():
                break
            td = td_next
    return returns.mean().item()


def _render_env(env_cfg: DictConfig) -> gym.Env:
    return gym.make(env_cfg.id, render_mode="rgb_array", **env_kwargs(env_cfg))


def check_rendering(env_cfg: DictConfig) -> None:
    """Fail at the start of a run, not its end, when ``eval.video=true`` cannot render here."""
    try:
        with warnings.catch_warnings():  # GLFW warns before it fails; the error below says it all
            warnings.simplefilter("ignore")
            env = _render_env(env_cfg)
            env.reset(seed=0)
            frame = env.render()
            env.close()
    except Exception as err:  # GL/EGL/OSMesa failures come in many types
        raise ConfigError(
            f"eval.video=true: env.id={env_cfg.id} cannot render here ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''}); MuJoCo needs MUJOCO_GL=egl or "
            "MUJOCO_GL=osmesa with the matching library installed, or set eval.video=false"
        ) from None
    if frame is None:
        raise ConfigError(f"eval.video=true: env.id={env_cfg.id} rendered no frame")


@torch.no_grad()
def record_video(
    env_cfg: DictConfig, actor, path: Path, max_steps: int, seed: int, every: int = 2, fps: int = 25
) -> Path:
    """Run one deterministic episode (mean action, clipped to the bounds) and save it as a GIF
    (every ``every``-th frame)."""
    env = _render_env(env_cfg)
    low, high = env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=seed)
    frames = [env.render()]
    device = next(actor.parameters()).device
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(max_steps):
            entries = obs if isinstance(obs, dict) else {"observation": obs}
            td = TensorDict(
                {
                    k: torch.as_tensor(v, dtype=torch.float32, device=device)
                    for k, v in entries.items()
                }
            )
            action = np.clip(actor(td)["action"].cpu().numpy(), low, high)
            obs, _, terminated, truncated, _ = env.step(action)
            frames.append(env.render())
            if terminated or truncated:
                break
    env.close()
    imageio.mimsave(path, frames[::every], duration=1000 / fps, loop=0)
    return path
