"""The one training loop, for every algorithm: resume, collection, the log / evaluation /
checkpoint schedule, NaN guards, teardown, the video and the summary.

An algorithm is an :class:`Algorithm` subclass (``ActorCritic``, ``TRPO``, ``ACER``, ``PPO``): a
library object built from a task and keyword arguments, which supplies what is its own: its
argument checks (:attr:`Algorithm.ARGS`), its networks, loss and optimizers (``__init__``), and
``update(batch) -> metrics``; ACER adds its replay buffer to checkpoints (``extra_state``).
:meth:`Algorithm.learn` runs the loop (:func:`run`). The shape follows SB3's
``OnPolicyAlgorithm.learn`` (the loop) and ``train`` (the algorithm's update); TorchRL's
``Trainer`` hooks are the same idea.

The schedule, in collected batches (an iteration: one batch of ``frames_per_batch`` frames and its
update): training metrics every ``log_interval_frames``, a deterministic evaluation every
``eval_interval_frames``, a checkpoint every ``checkpoint_interval_frames`` (with a run
directory), each rounded down to whole batches (at least one), and all three after the last
batch. A stop signal (:class:`~beta_rl.trainers.common.GracefulStop`) finishes the batch under
way, logs and checkpoints it, then raises :class:`~beta_rl.errors.Stopped`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from beta_rl import checks
from beta_rl.arguments import ALGORITHMS
from beta_rl.checkpoint import (
    LAST,
    load_checkpoint,
    restore_training,
    save_checkpoint,
    save_training,
    training_state,
)
from beta_rl.envs import EnvFactory
from beta_rl.errors import ConfigError, TrainingDiverged
from beta_rl.models import Networks
from beta_rl.policies import check_dist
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
    resolve_device,
)

__all__ = ["COMMON_ARGS", "Algorithm", "Window", "own_args", "run"]

Metrics = dict[str, float]


class _Evaluations:
    """The logger of a run without one: keeps the evaluations (``eval/*``) in memory."""

    def __init__(self, history: list[tuple[int, Metrics]]) -> None:
        self.history = history

    def log(self, metrics: Mapping[str, float], frames: int) -> None:
        if "eval/return" in metrics:
            self.history.append((frames, dict(metrics)))

    def state_dict(self) -> dict[str, Any]:
        return {}


class Algorithm:
    """An algorithm on the one loop: built from a task and keyword arguments; :meth:`learn`
    trains it, :meth:`evaluate` runs its deterministic policy, :meth:`save` and :meth:`load`
    write and read its checkpoint.

    Args (of every algorithm):
        env: the task: an env that :func:`~beta_rl.envs.make_env` returned (its copies are one
            collector worker's batch) or an :class:`~beta_rl.envs.EnvFactory`. The algorithm
            builds the copies it collects with and evaluates on from it, seeded from ``seed``;
            the env itself only gives the specs.
        dist: the policy's distribution (``beta``, ``gaussian``, ``tanh_normal``,
            ``truncated_normal``, ``beta_mixture``: :data:`~beta_rl.policies.FAMILIES`).
        dist_options: its options (``clip``, ``sigma``, ``sigma_init``, ``components``: those it
            reads, :func:`~beta_rl.policies.make_actor`).
        model: the observation network, ``mlp`` or ``conv`` (an image entry through a CNN).
        model_options: ``conv``'s sizes (:class:`~beta_rl.models.ConvEncoder`).
        seed: seeds the networks' initialisation, the collection and the evaluation.
        device: ``auto`` (CUDA where there is one), ``cpu``, ``cuda``, ``cuda:N`` or ``mps``.

    A subclass sets, in ``__init__``:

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
    #: The learner's intra-op threads while it learns (``None``: as they are).
    threads: ClassVar[int | None] = None
    #: The checks of the subclass's own keyword arguments (:mod:`beta_rl.checks`), by name.
    ARGS: ClassVar[dict[str, checks.Check]] = {}
    #: Whether :attr:`model` is used (the RBF actor-critic reads the state vector only).
    uses_model: ClassVar[bool] = True

    actor: Any
    loss: torch.nn.Module
    optimizers: dict[str, torch.optim.Optimizer]
    action_spec: Any
    frames_per_batch: int
    iteration: int = 0
    checkpoint_path: Path | None = None

    #: The algorithm's name in the config (``algo.name``) and in checkpoints.
    name: ClassVar[str] = ""

    def __init__(
        self,
        env: EnvBase | EnvFactory,
        args: Mapping[str, Any] | None = None,
        *,
        dist: str = "beta",
        dist_options: Mapping[str, Any] | None = None,
        model: str = "mlp",
        model_options: Mapping[str, Any] | None = None,
        seed: int = 0,
        device: str | torch.device = "auto",
    ) -> None:
        self.env = task_of(env)
        self.check_setting(dist, self.env.id)
        self.dist = dist
        self.dist_options = check_dist(dist, dist_options)
        self.model, self.model_options = model, dict(model_options or {})
        #: The policy's and the networks' settings, as :func:`~beta_rl.trainers.common.mlp_actor_critic`
        #: takes them.
        self.policy = {
            "dist": self.dist,
            "dist_options": self.dist_options,
            "model": self.model,
            "model_options": self.model_options,
        }
        self.seed = checks.integer(0)("seed", seed)
        self.device = resolve_device(device)
        self.frames, self.iteration, self.last_eval = 0, 0, math.nan
        #: (frames, ``eval/*`` metrics) of each evaluation of a :meth:`learn` without a logger.
        self.evaluations: list[tuple[int, Metrics]] = []
        #: The target of the :meth:`learn` under way (PPO's learning-rate schedule reads it).
        self.total_frames = 0
        #: What checkpoints hold as ``config`` (the CLI: the whole run config).
        self.config: dict[str, Any] = {
            "env": {"id": self.env.id, "kwargs": dict(self.env.kwargs), "envs": self.env.envs},
            "dist": {"name": dist, **self.dist_options},
            "model": {"name": model, **self.model_options},
            "seed": self.seed,
        }
        #: The subclass's own arguments, checked (:meth:`check_args`).
        self.args = dict(args or {})
        self.config["algo"] = {"name": self.name, **self.args}

    @classmethod
    def check_args(cls, **kwargs: Any) -> dict[str, Any]:
        """The subclass's own keyword arguments, checked (:attr:`ARGS`).

        Raises:
            ArgumentError: one line naming the argument, its value and what is allowed.
        """
        return checks.check_all(cls.ARGS, kwargs)

    @classmethod
    def check_setting(cls, dist: str, env_id: str) -> None:
        """Refuse a distribution or a task this algorithm cannot serve (a one-line
        ``ConfigError``), before anything is built (:data:`~beta_rl.arguments.ALGORITHMS`)."""
        known = ALGORITHMS.get(cls.name)
        if known is not None:
            known.refuse(dist, env_id)

    @classmethod
    def check_task(cls, env: EnvBase, model: str = "mlp", model_options=None) -> None:
        """Checks against the task (one copy): by default, that ``model`` fits the observations."""
        if cls.uses_model:
            Networks(env.observation_spec, model, model_options)

    def _on_policy_networks(self, env: EnvBase | EnvFactory):
        """TRPO's and PPO's set-up: ``frames_per_batch`` rounded up to whole steps of the
        ``num_workers`` × ``envs`` copies, the task's specs, the tanh-MLP actor and critic
        (``hidden``) and their observation norm. Returns the critic."""
        self.workers = common.num_workers(self.args["num_workers"])
        copies = self.workers * self.env.envs
        self.frames_per_batch = common.on_policy_batch(self.args["frames_per_batch"], copies)
        observation_spec, self.action_spec = common.task_specs(env)
        nets, self.actor, critic = common.mlp_actor_critic(
            observation_spec, self.action_spec, hidden=self.args["hidden"], **self.policy
        )
        self.norm = nets.norm
        return critic

    # -- the library's interface -----------------------------------------------------------------
    def learn(
        self,
        total_frames: int,
        *,
        run_dir: str | Path | None = None,
        logger: Any = None,
        log_interval_frames: int = 2000,
        eval_interval_frames: int = 10000,
        eval_episodes: int = 10,
        checkpoint_interval_frames: int = 10000,
        checkpoint_keep: int = 2,
        video: bool = False,
        stop: GracefulStop | None = None,
    ) -> Algorithm:
        """Train until ``total_frames`` environment frames have been collected in all (a loaded
        or already trained algorithm continues from its own count).

        Args:
            total_frames: the frame budget, counting the frames of earlier calls and of the
                loaded checkpoint.
            run_dir: where checkpoints (``checkpoints/last.pt`` and numbered ones) and the video
                go; ``None``: neither.
            logger: anything with ``log(metrics, frames)`` and ``state_dict()``
                (:class:`~beta_rl.loggers.RunLogger`); ``None``: the evaluations are kept in
                :attr:`evaluations`.
            log_interval_frames, eval_interval_frames, checkpoint_interval_frames: the schedule,
                in frames (rounded down to whole batches, at least one).
            eval_episodes: episodes of each deterministic evaluation (in parallel).
            checkpoint_keep: numbered checkpoints kept beside ``last.pt``.
            video: save one evaluation episode as ``run_dir/eval.gif`` at the end.
            stop: the stop signal handler (the CLI's); ``None``: Ctrl-C interrupts.

        Returns:
            ``self``; :attr:`last_eval` holds the last evaluation's return.
        """
        schedule = checks.check_all(
            {
                "total_frames": checks.integer(1),
                "log_interval_frames": checks.integer(1),
                "eval_interval_frames": checks.integer(1),
                "eval_episodes": checks.integer(1),
                "checkpoint_interval_frames": checks.integer(1),
                "checkpoint_keep": checks.integer(1),
                "video": checks.boolean,
            },
            dict(
                total_frames=total_frames,
                log_interval_frames=log_interval_frames,
                eval_interval_frames=eval_interval_frames,
                eval_episodes=eval_episodes,
                checkpoint_interval_frames=checkpoint_interval_frames,
                checkpoint_keep=checkpoint_keep,
                video=video,
            ),
        )
        if schedule["video"]:
            if run_dir is None:
                raise ConfigError("video=True needs a run_dir to write eval.gif into")
            check_rendering(self.env)  # fail now rather than at the end
        with self._own_threads():
            run(
                self,
                logger=logger if logger is not None else _Evaluations(self.evaluations),
                run_dir=None if run_dir is None else Path(run_dir),
                stop=stop or GracefulStop(),
                **schedule,
            )
        return self

    @contextmanager
    def _own_threads(self):
        """Torch's intra-op threads at :attr:`threads` meanwhile (small networks: more threads
        only contend for the cores), then as they were."""
        threads = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        try:
            yield
        finally:
            torch.set_num_threads(threads)

    @torch.no_grad()
    def evaluate(self, episodes: int = 10, seed: int | None = None) -> Metrics:
        """Mean ``eval/return``, ``eval/episode_length`` (and for a locomotion task
        ``eval/x_velocity`` and ``eval/distance``) of the deterministic policy over ``episodes``
        episodes, run in parallel (seeds ``seed + 10_000`` on by default, apart from training)."""
        env = make_eval_env(self.env, checks.integer(1)("episodes", episodes), seed_or(seed, self))
        try:
            with self._own_threads():
                return evaluate(env, self.actor, self.env.max_episode_steps)
        finally:
            env.close()

    def state(self, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The checkpoint: :attr:`config`, the loss, the optimizers, the RNG, the counters
        (frames, iteration, ...), the last evaluation, :meth:`extra_state` and ``extra``."""
        values = {"frames": self.frames, "iteration": self.iteration}
        values |= {name: int(getattr(self, name)) for name in self.counters}
        return training_state(
            self.config,
            self.loss,
            self.optimizers,
            values,
            {"last_eval": self.last_eval, **self.extra_state(), **(extra or {})},
        )

    def save(self, path: str | Path) -> Path:
        """Write the checkpoint (:meth:`state`) to ``path`` atomically."""
        return save_checkpoint(path, self.state())

    def load(self, path: str | Path | dict[str, Any]) -> Algorithm:
        """Continue from a checkpoint (a path, or what :func:`~beta_rl.checkpoint.load_checkpoint`
        returned) of an algorithm built with the same settings: networks, optimizers, RNG,
        counters and the extra state (ACER's replay). Files are read with
        ``weights_only=True``: one carrying code is refused.

        Raises:
            ConfigError: for an unreadable file, or networks that do not fit this algorithm.
        """
        state = load_checkpoint(path) if not isinstance(path, dict) else path
        restored = restore_training(
            state, self.loss, self.optimizers, ("frames", "iteration", *self.counters)
        )
        self.load_extra_state(state)
        self.frames, self.iteration = restored["frames"], restored["iteration"]
        for name in self.counters:
            setattr(self, name, restored[name])
        self.last_eval = float(state.get("last_eval", math.nan))  # absent in older checkpoints
        return self

    # -- what a subclass supplies ----------------------------------------------------------------
    def make_collector(self, total_frames: int, seed: int):
        """The collector of ``total_frames`` frames in batches of :attr:`frames_per_batch`:
        :attr:`num_workers` processes of the task's ``envs`` copies each
        (:func:`~beta_rl.trainers.common.make_collector`), worker w seeded ``seed + 1000·(w+1)``.
        Kept as :attr:`collector`, whose workers :meth:`update` gives the new weights."""
        self.collector = common.make_collector(
            self.env,
            self.actor,
            workers=self.workers,
            envs_per_worker=self.env.envs,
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


#: The keyword arguments every algorithm takes (:class:`Algorithm`), and ``__init__``'s others.
COMMON_ARGS = ("env", "dist", "dist_options", "model", "model_options", "seed", "device")


def own_args(values: Mapping[str, Any]) -> dict[str, Any]:
    """A subclass's own keyword arguments, from the ``locals()`` at the start of its
    ``__init__``."""
    skip = (*COMMON_ARGS, "common", "self", "__class__")
    return {k: v for k, v in values.items() if k not in skip}


def task_of(env: Any) -> EnvFactory:
    """The :class:`~beta_rl.envs.EnvFactory` of an algorithm's ``env`` argument."""
    factory = env if isinstance(env, EnvFactory) else getattr(env, "factory", None)
    if not isinstance(factory, EnvFactory):
        raise TypeError(
            f"env={type(env).__name__}: the algorithms build copies of the task for collection and "
            "evaluation; allowed: an env from beta_rl.make_env, or a beta_rl.envs.EnvFactory"
        )
    return factory


def seed_or(seed: int | None, algo: Algorithm) -> int:
    """The evaluation seed: ``seed``, or the algorithm's ``seed + 10_000``."""
    return algo.seed + 10_000 if seed is None else int(seed)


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


def run(
    algo: Algorithm,
    *,
    total_frames: int,
    logger: Any,
    run_dir: Path | None,
    stop: GracefulStop,
    log_interval_frames: int,
    eval_interval_frames: int,
    eval_episodes: int,
    checkpoint_interval_frames: int,
    checkpoint_keep: int,
    video: bool,
) -> None:
    """Train ``algo`` from its counters to ``total_frames`` (see :meth:`Algorithm.learn`)."""
    seed, total, per_batch = algo.seed, int(total_frames), int(algo.frames_per_batch)
    algo.total_frames = total
    iterations = max(0, math.ceil((total - algo.frames) / per_batch))
    if iterations == 0:  # e.g. a finished sweep resumed: its result is the last evaluation
        algo.close()
        return
    algo.checkpoint_path = ckpt_path = None if run_dir is None else run_dir / "checkpoints" / LAST

    def counters() -> dict[str, int]:
        return {name: int(getattr(algo, name)) for name in algo.counters}

    def checkpoint() -> None:
        if ckpt_path is not None:
            state = algo.state({"logger": logger.state_dict()})
            save_training(ckpt_path, state, checkpoint_keep)

    collector = algo.make_collector(iterations * per_batch, seed + algo.iteration)
    eval_env = make_eval_env(algo.env, eval_episodes, seed + 10_000)
    horizon = algo.env.max_episode_steps
    log_every, eval_every, ckpt_every = (
        max(1, int(interval) // per_batch)
        for interval in (log_interval_frames, eval_interval_frames, checkpoint_interval_frames)
    )
    space = algo.action_spec.space
    bounds = (space.low, space.high)
    progress = Progress(total)
    progress.update(algo.frames)
    if algo.frames == 0:  # the untrained policy: the curves' start
        evaluation = evaluate(eval_env, algo.actor, horizon)
        algo.last_eval = evaluation["eval/return"]
        logger.log(evaluation, 0)
    window = Window(counters())
    stopping = False
    t_collect = time.perf_counter()
    try:
        for batch in collector:
            t_update = time.perf_counter()
            algo.iteration += 1
            algo.frames += batch.numel()
            frames, iteration = algo.frames, algo.iteration
            stopping = stop.requested and frames < total  # read once: log, checkpoint, stop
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
                    **policy_metrics(batch, algo.dist, bounds),
                }
                logger.log(metrics, frames)
                progress.set_return(metrics.get("train/episode_return"))
                window = Window(counters())
            if iteration % eval_every == 0 or last:
                evaluation = evaluate(eval_env, algo.actor, horizon)
                algo.last_eval = evaluation["eval/return"]
                logger.log(evaluation, frames)
                progress.set_eval(algo.last_eval)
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
        raise stop.stopped(algo.frames, run_dir)
    if video and run_dir is not None:
        record_video(algo.env, algo.actor, run_dir / "eval.gif", horizon, seed + 20_000)
