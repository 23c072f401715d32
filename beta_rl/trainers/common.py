"""Pieces every training loop shares: progress bar, episode statistics, deterministic evaluation,
the graceful stop on SIGINT/SIGTERM."""

from __future__ import annotations

import math
import os
import random
import signal
import sys
import threading
import warnings
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from functools import partial
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm import tqdm

from beta_rl.arguments import device_name
from beta_rl.envs import EnvFactory
from beta_rl.errors import ConfigError, Stopped, TrainingDiverged
from beta_rl.models import Networks
from beta_rl.policies import SamplingPolicy, head_size, make_actor, policy_family
from beta_rl.threads import available_cores
from beta_rl.workers import STOP_SIGNALS, cluster_signal, start_server, worker_signals

__all__ = [
    "GracefulStop",
    "Progress",
    "check_rendering",
    "diverged",
    "ensure_finite",
    "episode_metrics",
    "mlp_actor_critic",
    "evaluate",
    "make_collector",
    "make_eval_env",
    "num_workers",
    "on_policy_batch",
    "policy_metrics",
    "record_video",
    "resolve_device",
    "task_specs",
]


class GracefulStop:
    """SIGINT (Ctrl-C) and SIGTERM (``kill``, SLURM's preemption, requeue, ``scancel`` and time
    limit) ask training to stop at the end of the current iteration, instead of killing it.

    Used as a context manager around a trainer (:func:`beta_rl.train.train`): it installs its
    handler for the duration and restores the previous ones after. A handler only records the
    signal; each loop reads :attr:`requested` once per iteration and, when set, logs and writes
    its checkpoint at that point, shuts its collector down and raises :meth:`stopped`
    (:class:`~beta_rl.errors.Stopped`), which ``cli.py`` reports in one line with exit code
    128 + the signal. A second Ctrl-C stops at once (``KeyboardInterrupt``, the collector still
    shut down by the loop's ``finally``); a repeated SIGTERM changes nothing (SLURM's ``srun``
    forwards the one the job step already got).

    Under submitit (``hydra/launcher=slurm``) the job's preemption signal (SIGUSR2, sent
    ``hydra.launcher.signal_delay_s`` before the time limit) is taken over too when submitit
    has a handler for it: the run checkpoints first, then :meth:`Stopped.hand_over` gives the
    signal to submitit's handler, which requeues the job. Outside the main thread (where Python
    cannot set signal handlers) this is a no-op and :attr:`requested` stays false.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}  # the handlers before __enter__, restored on exit
        self._installed = False

    @property
    def requested(self) -> bool:
        """Whether a stop signal has arrived."""
        return self.signum is not None

    def __enter__(self) -> GracefulStop:
        if threading.current_thread() is not threading.main_thread():
            return self
        signals = list(STOP_SIGNALS)
        usr = cluster_signal()
        if usr is not None and usr not in signals and callable(signal.getsignal(usr)):
            signals.append(usr)  # submitit's checkpoint-and-requeue handler: ours first
        for signum in signals:
            self._previous[signum] = signal.signal(signum, self._handle)
        self._installed = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            for signum, handler in self._previous.items():
                signal.signal(signum, signal.SIG_DFL if handler is None else handler)
            self._installed = False

    def _handle(self, signum: int, frame: object) -> None:
        if self.signum is not None:
            if signum == signal.SIGINT:  # a second Ctrl-C: stop at once
                signal.signal(signal.SIGINT, signal.default_int_handler)
                raise KeyboardInterrupt
            return
        self.signum = signum
        again = "; Ctrl-C again to stop at once" if signum == signal.SIGINT else ""
        # os.write, not print: the handler may run while the progress bar writes to stderr.
        os.write(
            2,
            f"\nbeta-rl: {signal.Signals(signum).name} received: stopping after this iteration "
            f"(checkpoint, then exit){again}\n".encode(),
        )

    def stopped(self, frames: int, run_dir: str | Path) -> Stopped:
        """The :class:`~beta_rl.errors.Stopped` error for a run stopped at ``frames``."""
        assert self.signum is not None, "no stop signal arrived"
        return Stopped(self.signum, frames, run_dir, self._previous.get(self.signum))


@contextmanager
def _signals_blocked():
    """Block the stop signals (:func:`~beta_rl.workers.worker_signals`) in this thread while
    collector workers start, and ignore them for the moment each one is started
    (``Process.start``: the fork and exec; a fork of the workers' server has them ignored from
    the server). A process started so keeps the ignored signals through exec (a spawned one keeps no
    mask), so a Ctrl-C during its start-up (the interpreter, the imports, the env) does not kill
    it. In this process a signal sent meanwhile stays pending and reaches
    :class:`GracefulStop` once unblocked (one pending as a process starts is raised again)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = worker_signals()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    start = BaseProcess.start

    def start_ignoring(process: BaseProcess) -> None:
        if threading.current_thread() is not threading.main_thread():
            start(process)
            return
        pending = signal.sigpending() & set(signals)  # setting SIG_IGN discards these
        handlers = {signum: signal.signal(signum, signal.SIG_IGN) for signum in signals}
        try:
            start(process)
        finally:
            for signum, handler in handlers.items():
                signal.signal(signum, signal.SIG_DFL if handler is None else handler)
            for signum in pending:
                signal.pthread_kill(threading.get_ident(), signum)  # pending again

    BaseProcess.start = start_ignoring  # for the processes TorchRL's collector starts
    try:
        yield
    finally:
        BaseProcess.start = start
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _worker_env(factory: EnvFactory, num_envs: int, seed: int, learner: int) -> EnvBase:
    """``num_envs`` copies of the task for a collector worker process, which ignores SIGINT,
    SIGTERM and SLURM's ``--signal`` (:func:`~beta_rl.workers.worker_signals`): Ctrl-C reaches
    the whole process group and SLURM signals every process of the job step, but the learner
    decides the stop and shuts the workers down (a worker that died first would take the learner
    down with it). The worker's random generators (torch's, which draws the policy's actions,
    numpy's and Python's) are seeded with its copies' ``seed``: the run's seed fixes its draws,
    and two workers forked from one server (:mod:`beta_rl.workers`) do not share a stream.
    ``learner`` is the learner's pid: in that process nothing is changed."""
    if os.getpid() != learner:
        ignored = worker_signals()
        for signum in ignored:
            signal.signal(signum, signal.SIG_IGN)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, ignored)  # ignored now, not pending
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        random.seed(seed)
    return factory(num_envs, seed)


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


def on_policy_batch(frames_per_batch: int, copies: int) -> int:
    """``frames_per_batch`` rounded up to whole time steps of every copy of the task."""
    return math.ceil(int(frames_per_batch) / copies) * copies


def task_specs(env):
    """The observation spec and the unbatched action spec of the task: ``env``'s own, or for an
    :class:`~beta_rl.envs.EnvFactory` those of one copy it builds."""
    if isinstance(env, EnvBase):
        return env.observation_spec, env.action_spec_unbatched
    probe = env(1)
    try:
        return probe.observation_spec, probe.action_spec_unbatched
    finally:
        probe.close()


def mlp_actor_critic(
    observation_spec,
    action_spec,
    *,
    dist: str,
    dist_options: Mapping[str, Any],
    model: str,
    model_options: Mapping[str, Any],
    hidden: Sequence[int],
):
    """TRPO's, ACER's and PPO's actor and value network: observation encoders (``model``)
    sharing one ``RunningNorm``, then tanh MLPs of ``hidden`` units (the policy's last layer
    scaled by 0.01, so that it starts near its zero-output distribution).

    Returns:
        The :class:`~beta_rl.models.Networks` (for more networks and its ``norm``), the actor and
        the value operator.
    """
    hidden = list(hidden)
    nets = Networks(observation_spec, model, model_options)
    outputs = head_size(dist, action_spec.shape[-1], dist_options)
    actor = make_actor(
        nets.trunk(outputs, hidden, out_scale=0.01),
        action_spec,
        dist,
        in_keys=nets.in_keys,
        **dist_options,
    )
    value = ValueOperator(nets.trunk(1, hidden), in_keys=nets.in_keys)
    return nets, actor, value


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


def resolve_device(name: str | torch.device) -> torch.device:
    """``auto`` → CUDA when available, else CPU; an explicit device must exist."""
    if isinstance(name, torch.device):
        return name
    device_name(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={name}: CUDA is not available here; allowed: auto, cpu")
    if name == "mps" and not torch.backends.mps.is_available():
        raise ConfigError("device=mps: MPS is not available here; allowed: auto, cpu")
    return torch.device(name)


def num_workers(value: int | str) -> int:
    """``algo.num_workers``: an integer, or ``auto`` for one collector process per CPU core this
    job may use: a SLURM job's ``cpus_per_task``, else the cores of this process's affinity
    mask (not every core of a shared node)."""
    return int(value) if value != "auto" else available_cores()


def make_collector(
    factory: EnvFactory,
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
    ``update_policy_weights_()`` after each update to push the weights to the workers. The
    workers ignore SIGINT and SIGTERM (:func:`_worker_env`): the learner's
    :class:`GracefulStop` decides the stop, and ``shutdown()`` ends them.
    """
    learner = os.getpid()
    policy = SamplingPolicy(policy) if isinstance(policy, ProbabilisticActor) else policy
    factories = [
        partial(_worker_env, factory, envs_per_worker, seed + 1000 * (w + 1), learner)
        for w in range(workers)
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
    start_server()  # workers are forks of it (beta_rl.workers); already running in a CLI run
    with _signals_blocked():  # the workers start with SIGINT/SIGTERM blocked, then ignore them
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


def policy_metrics(
    batch: TensorDictBase, dist: str, bounds: tuple[torch.Tensor, torch.Tensor] | None = None
) -> dict[str, float]:
    """The statistics of the distribution parameters its family logs
    (:attr:`~beta_rl.policies.PolicyFamily.statistics`): batch means of α and β, or μ and σ; for a
    Beta mixture α and β over all components and ``policy/max_weight``, the mean weight of the
    heaviest component (1/K: the components share the mass evenly; 1: one component has it all).
    With the action
    ``bounds`` (low, high), also ``policy/clipped``: the fraction of action entries at or beyond a
    bound, i.e. those the environment clips (a Gaussian's), or a policy run into a bound."""
    statistics = policy_family(dist).statistics
    metrics = {f"policy/{name}": stat(batch).item() for name, stat in statistics.items()}
    if bounds is not None:
        action = batch["action"]
        low, high = (b.to(action.device) for b in bounds)
        metrics["policy/clipped"] = ((action <= low) | (action >= high)).float().mean().item()
    return metrics


def make_eval_env(factory: EnvFactory, episodes: int, seed: int) -> EnvBase:
    """The evaluation env: ``episodes`` copies of the task, with the step ``info`` entry of its
    forward velocity (``factory.forward_velocity``, e.g. MuJoCo's ``x_velocity``) if it has one."""
    velocity = factory.forward_velocity
    return factory(episodes, seed, info_keys=[velocity] if velocity else [])


@torch.no_grad()
def evaluate(env: EnvBase, actor, max_steps: int) -> dict[str, float]:
    """The first episode of every copy in ``env`` under the deterministic policy
    (``deterministic_sample``: the mean action), stopped as soon as every copy has finished one
    episode, or after ``max_steps`` steps.

    Returns:
        Means over the copies: ``eval/return`` and ``eval/episode_length`` (steps); where the env
        returns a forward velocity (:func:`make_eval_env`; a locomotion task's ``x_velocity``,
        the velocity its reward pays for), also ``eval/x_velocity``, its mean over the
        episode's steps, and ``eval/distance``, the distance it travelled forward (Σ v·dt, in
        the task's length unit): a policy that stands still scores 0 on both, whatever its
        return.
    """
    base = getattr(env, "base_env", env)
    keys = getattr(base, "info_keys", ())
    velocity = keys[0] if keys else None
    td = env.reset()
    n = env.batch_size.numel()
    returns, lengths, travelled = torch.zeros(n), torch.zeros(n), torch.zeros(n)
    finished = torch.zeros(n, dtype=torch.bool)
    device = next(actor.parameters()).device
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(max_steps):
            td = actor(td.to(device)).to(env.device)
            td, td_next = env.step_and_maybe_reset(td)
            running = (~finished).float()  # this step belongs to each copy's first episode
            returns += running * td["next", "reward"].reshape(n).cpu()
            lengths += running
            if velocity is not None:
                travelled += running * td["next", velocity].reshape(n).cpu()
            finished |= td["next", "done"].reshape(n).cpu()
            if finished.all():
                break
            td = td_next
    metrics = {"eval/return": returns.mean().item(), "eval/episode_length": lengths.mean().item()}
    if velocity is not None:
        metrics["eval/x_velocity"] = (travelled / lengths).mean().item()
        metrics["eval/distance"] = (travelled * base.dt).mean().item()
    return metrics


def _render_env(factory: EnvFactory) -> gym.Env:
    return gym.make(factory.id, render_mode="rgb_array", **factory.kwargs)


def check_rendering(factory: EnvFactory) -> None:
    """Fail at the start of a run, not its end, when ``eval.video=true`` cannot render here."""
    try:
        with warnings.catch_warnings():  # GLFW warns before it fails; the error below says it all
            warnings.simplefilter("ignore")
            env = _render_env(factory)
            env.reset(seed=0)
            frame = env.render()
            env.close()
    except Exception as err:  # GL/EGL/OSMesa failures come in many types
        raise ConfigError(
            f"eval.video=true: env.id={factory.id} cannot render here ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''}); MuJoCo needs MUJOCO_GL=egl or "
            "MUJOCO_GL=osmesa with the matching library installed, or set eval.video=false"
        ) from None
    if frame is None:
        raise ConfigError(f"eval.video=true: env.id={factory.id} rendered no frame")


@torch.no_grad()
def record_video(
    factory: EnvFactory, actor, path: Path, max_steps: int, seed: int, every: int = 2, fps: int = 25
) -> Path:
    """Run one deterministic episode (mean action, clipped to the bounds) and save it as a GIF
    (every ``every``-th frame)."""
    env = _render_env(factory)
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
