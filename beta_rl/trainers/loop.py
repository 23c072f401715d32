"""The one training loop, for every algorithm: resume, collection, the log / evaluation /
checkpoint schedule, NaN guards, teardown, the video and the summary.

An algorithm is an :class:`Algorithm` subclass that the config names (``algo._target_``). It
supplies what is its own: its checks (``validate``), its networks, loss and optimizers
(``__init__``), and ``update(batch) -> metrics``; ACER adds its replay buffer to checkpoints
(``extra_state``). The shape follows SB3's ``OnPolicyAlgorithm.learn`` (the loop) and ``train``
(the algorithm's update); TorchRL's ``Trainer`` hooks are the same idea.

The schedule, in collected batches (an iteration: one batch of ``frames_per_batch`` frames and its
update): training metrics every ``log_interval_frames``, a deterministic evaluation every
``eval.interval_frames``, a checkpoint every ``checkpoint.interval_frames``, each rounded down to
whole batches (at least one), and all three after the last batch. A stop signal
(:class:`~beta_rl.trainers.common.GracefulStop`) finishes the batch under way, logs and
checkpoints it, then raises :class:`~beta_rl.errors.Stopped`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, ClassVar

import torch
from hydra.utils import get_class
from omegaconf import DictConfig
from tensordict import TensorDictBase

from beta_rl.checkpoint import LAST, restore_training, save_training
from beta_rl.envs import max_episode_steps
from beta_rl.errors import ConfigError, TrainingDiverged
from beta_rl.models import Networks
from beta_rl.trainers import common
from beta_rl.trainers.common import (
    GracefulStop,
    Progress,
    check_rendering,
    diverged,
    ensure_finite,
    episode_metrics,
    evaluate,
    make_eval_env,
    policy_metrics,
    record_video,
)

__all__ = ["Algorithm", "Window", "algorithm_class", "run", "train"]

Metrics = dict[str, float]


class Algorithm:
    """What one algorithm supplies to the loop (:func:`run`).

    A subclass sets, in ``__init__(cfg, device)``:

    * ``actor``: the policy that collects and is evaluated (a ``ProbabilisticActor``);
    * ``loss``: the ``LossModule`` that holds every network (its ``state_dict`` is checkpointed);
    * ``optimizers``: each optimizer by the name it is checkpointed under;
    * ``action_spec``: the task's unbatched action spec;
    * ``frames_per_batch``: frames of one collected batch, i.e. of one :meth:`update`.

    and implements :meth:`update`. The loop sets :attr:`iteration` before each update and
    :attr:`checkpoint_path`, which :meth:`check_finite` names when it stops a diverged run.
    """

    #: Names of the extra counters a checkpoint keeps (attributes of the instance, ints); each is
    #: logged as ``train/<name>`` with its rate ``time/<name>_per_second``.
    counters: ClassVar[tuple[str, ...]] = ()
    #: The learner's intra-op threads for the run (``None``: as they are).
    threads: ClassVar[int | None] = None

    actor: Any
    loss: torch.nn.Module
    optimizers: dict[str, torch.optim.Optimizer]
    action_spec: Any
    frames_per_batch: int
    iteration: int = 0
    checkpoint_path: Path | None = None

    def __init__(self, cfg: DictConfig, device: torch.device) -> None:
        self.cfg, self.device = cfg, device

    @staticmethod
    def validate(cfg: DictConfig) -> None:
        """Check this algorithm's ``algo`` keys (and the tasks or distributions it cannot serve)
        with one-line :class:`~beta_rl.errors.ConfigError`\\ s, before anything is built."""

    @staticmethod
    def check_env(cfg: DictConfig, env) -> None:
        """Checks against the task (``env``: one copy, built by ``preflight`` before anything is
        written). By default: the config's ``model`` fits the observations."""
        Networks(cfg.model, env.observation_spec)

    def make_collector(self, total_frames: int, seed: int):
        """The collector of ``total_frames`` frames in batches of :attr:`frames_per_batch`:
        ``algo.num_workers`` processes of ``algo.envs_per_worker`` copies of the task
        (:func:`~beta_rl.trainers.common.make_collector`), worker w seeded ``seed + 1000·(w+1)``.
        Kept as :attr:`collector`, whose workers :meth:`update` gives the new weights."""
        algo = self.cfg.algo
        self.collector = common.make_collector(
            self.cfg.env,
            self.actor,
            workers=common.num_workers(algo.num_workers),
            envs_per_worker=int(algo.envs_per_worker),
            frames_per_batch=self.frames_per_batch,
            total_frames=total_frames,
            seed=seed,
        )
        return self.collector

    def update(self, batch: TensorDictBase) -> Metrics | list[Metrics]:
        """Learn from one collected batch; return its metrics (a list: one dict per gradient
        update, each logged as the mean over the updates since the last log line)."""
        raise NotImplementedError

    def extra_state(self) -> dict[str, Any]:
        """Checkpoint entries beyond the loss, optimizers, RNG and counters."""
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`extra_state` saved, from a loaded checkpoint."""

    def close(self) -> None:
        """Release what ``__init__`` opened when no collector took it over."""

    def check_finite(self, values: dict[str, Any], parameters: Iterable | None = None) -> None:
        """:func:`~beta_rl.trainers.common.ensure_finite` at this iteration: call it before
        applying an update."""
        ensure_finite(
            values, iteration=self.iteration, checkpoint=self.checkpoint_path, parameters=parameters
        )

    def diverged(self, what: str) -> TrainingDiverged:
        """The error for ``what`` not being finite at this iteration."""
        return diverged(what, self.iteration, self.checkpoint_path)


def algorithm_class(cfg: DictConfig) -> type[Algorithm]:
    """The :class:`Algorithm` that ``algo._target_`` names (``module.Class``)."""
    target = cfg.algo.get("_target_")
    try:
        cls = get_class(str(target))
    except Exception:  # Hydra wraps every import failure in its own error types
        cls = None
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        raise ConfigError(
            f"algo._target_={target}: not an algorithm; allowed: a subclass of "
            "beta_rl.trainers.loop.Algorithm (module.Class)"
        )
    return cls


class Window:
    """What one log line reports: the means of the update metrics, the episodes that ended and
    the time spent, since the previous line."""

    def __init__(self, counters: dict[str, int]) -> None:
        self.t0 = time.perf_counter()
        self.counters = dict(counters)  # at the start, for their rates
        self.frames = 0
        self.collect_s = self.update_s = 0.0
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.returns: list[torch.Tensor] = []
        self.lengths: list[torch.Tensor] = []

    def add(self, batch: TensorDictBase, metrics: Metrics | list[Metrics]) -> None:
        """One collected batch and the metrics of its update."""
        for info in metrics if isinstance(metrics, list) else [metrics]:
            for k, v in info.items():
                self.sums[k] = self.sums.get(k, 0.0) + v
                self.counts[k] = self.counts.get(k, 0) + 1
        episodes = episode_metrics(batch)
        self.returns.append(episodes["returns"])
        self.lengths.append(episodes["lengths"])
        self.frames += batch.numel()

    def summary(self, counters: dict[str, int]) -> Metrics:
        """The log line: ``time/*``, the metric means, ``train/<counter>`` and, if any episode
        ended, ``train/episode_return``, ``train/episode_length`` and ``train/episodes``."""
        elapsed = max(time.perf_counter() - self.t0, 1e-9)
        out = {
            "time/steps_per_second": self.frames / elapsed,
            "time/collect_s": self.collect_s,
            "time/update_s": self.update_s,
            **{k: total / self.counts[k] for k, total in self.sums.items()},
        }
        for name, value in counters.items():
            out[f"train/{name}"] = value
            out[f"time/{name}_per_second"] = (value - self.counters[name]) / elapsed
        returns = torch.cat(self.returns)
        if returns.numel():
            out["train/episode_return"] = returns.double().mean().item()
            out["train/episode_length"] = torch.cat(self.lengths).double().mean().item()
            out["train/episodes"] = float(returns.numel())
        return out


def train(
    cfg: DictConfig,
    device: torch.device,
    logger,
    run_dir: str | Path,
    resume: dict | None = None,
    stop: GracefulStop | None = None,
) -> dict[str, float]:
    """Build the algorithm that ``algo._target_`` names and :func:`run` it."""
    cls = algorithm_class(cfg)
    if cfg.eval.video:  # fail now rather than at the end
        check_rendering(cfg.env)
    threads = torch.get_num_threads()
    if cls.threads is not None:
        torch.set_num_threads(cls.threads)
    try:
        algo = cls(cfg, device)
        return run(cfg, algo, logger, Path(run_dir), resume, stop or GracefulStop())
    finally:
        torch.set_num_threads(threads)


def run(
    cfg: DictConfig,
    algo: Algorithm,
    logger,
    run_dir: Path,
    resume: dict | None,
    stop: GracefulStop,
) -> dict[str, float]:
    """Train ``algo`` to ``total_frames`` (from the loaded checkpoint ``resume``, if given).

    Returns:
        ``final_return`` (the last evaluation; for a finished run resumed, the one its checkpoint
        holds, NaN in checkpoints written before it was saved) and ``frames``.
    """
    seed, total, per_batch = int(cfg.seed), int(cfg.total_frames), int(algo.frames_per_batch)
    frames, iteration, last_eval = 0, 0, math.nan
    if resume is not None:
        names = ("frames", "iteration", *algo.counters)
        restored = restore_training(resume, algo.loss, algo.optimizers, names)
        algo.load_extra_state(resume)
        frames, iteration = restored["frames"], restored["iteration"]
        for name in algo.counters:
            setattr(algo, name, restored[name])
        last_eval = float(resume.get("last_eval", math.nan))  # absent in older checkpoints
    iterations = max(0, math.ceil((total - frames) / per_batch))
    if iterations == 0:  # e.g. a finished sweep resumed: its result is the last evaluation
        algo.close()
        return {"final_return": last_eval, "frames": frames}
    algo.checkpoint_path = ckpt_path = run_dir / "checkpoints" / LAST

    def counters() -> dict[str, int]:
        return {name: int(getattr(algo, name)) for name in algo.counters}

    def checkpoint() -> None:
        extra = {"logger": logger.state_dict(), "last_eval": last_eval, **algo.extra_state()}
        values = {"frames": frames, "iteration": iteration, **counters()}
        save_training(
            ckpt_path, cfg, algo.loss, algo.optimizers, values, int(cfg.checkpoint.keep), extra
        )

    collector = algo.make_collector(iterations * per_batch, seed + iteration)
    eval_env = make_eval_env(cfg.env, int(cfg.eval.episodes), seed + 10_000)
    horizon = max_episode_steps(cfg.env)
    log_every, eval_every, ckpt_every = (
        max(1, int(interval) // per_batch)
        for interval in (
            cfg.log_interval_frames,
            cfg.eval.interval_frames,
            cfg.checkpoint.interval_frames,
        )
    )
    space = algo.action_spec.space
    bounds = (space.low, space.high)
    progress = Progress(total)
    progress.update(frames)
    if frames == 0:  # the untrained policy: the curves' start
        evaluation = evaluate(eval_env, algo.actor, horizon)
        last_eval = evaluation["eval/return"]
        logger.log(evaluation, 0)
    window = Window(counters())
    stopping = False
    t_collect = time.perf_counter()
    try:
        for batch in collector:
            t_update = time.perf_counter()
            iteration += 1
            frames += batch.numel()
            stopping = stop.requested and frames < total  # read once: log, checkpoint, stop
            algo.iteration = iteration
            window.add(batch, algo.update(batch))
            now = time.perf_counter()
            window.collect_s += t_update - t_collect
            window.update_s += now - t_update
            progress.update(batch.numel())
            last = frames >= total
            if iteration % log_every == 0 or last or stopping:
                metrics = {
                    "train/frames": frames,
                    **window.summary(counters()),
                    **policy_metrics(batch, cfg.dist.name, bounds),
                }
                logger.log(metrics, frames)
                progress.set_return(metrics.get("train/episode_return"))
                window = Window(counters())
            if iteration % eval_every == 0 or last:
                evaluation = evaluate(eval_env, algo.actor, horizon)
                last_eval = evaluation["eval/return"]
                logger.log(evaluation, frames)
                progress.set_eval(last_eval)
            if iteration % ckpt_every == 0 or last or stopping:
                checkpoint()
            if stopping:
                break
            t_collect = time.perf_counter()
    finally:  # also on an error, so that the bar does not print after its message
        progress.close()
        collector.shutdown()
        eval_env.close()
    if stopping:
        raise stop.stopped(frames, run_dir)
    if cfg.eval.video:
        record_video(cfg.env, algo.actor, run_dir / "eval.gif", horizon, seed + 20_000)
    return {"final_return": last_eval, "frames": frames}
