"""Run one training job from a composed config: validate, seed, train (:mod:`beta_rl.trainers.loop`, the
algorithm that ``algo._target_`` names), summarize."""

from __future__ import annotations

import importlib.util
import os
import random
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig

from beta_rl.checkpoint import LAST, check_resumable, load_checkpoint
from beta_rl.envs import make_env
from beta_rl.errors import ConfigError
from beta_rl.loggers import LOGGERS, RunLogger, check_logger
from beta_rl.models import MODELS
from beta_rl.policies import action_bounds, validate_dist
from beta_rl.threads import intra_op_threads, job_threads
from beta_rl.trainers import loop
from beta_rl.trainers.checks import get, integer, number
from beta_rl.trainers.common import GracefulStop
from beta_rl.trainers.loop import algorithm_class

__all__ = ["preflight", "resolve_device", "train", "validate"]

_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?|mps)$")


def validate(cfg: DictConfig) -> None:
    """Check every user-settable value a run depends on; raise a one-line ``ConfigError``. The
    run's own keys are checked here, the distribution's by its family
    (:func:`~beta_rl.policies.validate_dist`) and the algorithm's by its class (``algo._target_``'s
    ``validate``)."""
    integer(cfg, "seed", 0)
    integer(cfg, "total_frames", 1)
    integer(cfg, "log_interval_frames", 1)
    integer(cfg, "eval.interval_frames", 1)
    integer(cfg, "eval.episodes", 1)
    job_threads(get(cfg, "threads"))
    device = get(cfg, "device")
    if not isinstance(device, str) or not _DEVICE.match(device):
        raise ConfigError(f"device={device}; allowed: auto, cpu, cuda, cuda:N, mps")
    validate_dist(cfg)
    if get(cfg, "logger.backend") not in LOGGERS:
        raise ConfigError(f"logger.backend={cfg.logger.backend}; allowed: {', '.join(LOGGERS)}")
    if get(cfg, "model.name") not in MODELS:
        raise ConfigError(f"model={cfg.model.name}; allowed: {', '.join(MODELS)}")
    algorithm_class(cfg).validate(cfg)
    resume = cfg.get("resume")
    if resume is not None and resume != "auto" and not Path(str(resume)).is_file():
        raise ConfigError(f"resume={resume}: no such checkpoint file; allowed: a path or auto")
    integer(cfg, "checkpoint.interval_frames", 1)
    integer(cfg, "checkpoint.keep", 1)
    number(cfg, "checkpoint.replay_mb", 0.0, open_low=False)


def resolve_device(name: str) -> torch.device:
    """``auto`` → CUDA when available, else CPU; an explicit device must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={name}: CUDA is not available here; allowed: auto, cpu")
    if name == "mps" and not torch.backends.mps.is_available():
        raise ConfigError("device=mps: MPS is not available here; allowed: auto, cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def preflight(cfg: DictConfig, run_dir: str | Path | None = None) -> dict[str, Any] | None:
    """Every check a run can fail before it writes anything, so that bad input never costs data
    already in ``run_dir``: the config's values (:func:`validate`), the device, the logger
    (:func:`~beta_rl.loggers.check_logger`: wandb online needs an account and a network), the
    checkpoint to resume from (``resume=PATH``, or ``resume=auto``: ``run_dir``'s newest, if any)
    and whether it fits this config, and the environment (its id, its ``kwargs``, an ATV map
    file, an action space the distribution fits).

    Returns:
        The loaded checkpoint to resume from, or ``None`` for a fresh start.
    """
    validate(cfg)
    resolve_device(cfg.device)
    check_logger(cfg.logger)
    resume = cfg.get("resume")
    if resume == "auto":
        last = Path(run_dir) / "checkpoints" / LAST if run_dir is not None else None
        resume = str(last) if last is not None and last.is_file() else None
    state = None
    if resume:
        state = load_checkpoint(resume)
        check_resumable(state, cfg)
    env = make_env(cfg.env, num_envs=1)
    try:
        action_bounds(env.action_spec_unbatched, cfg.dist.name)  # the dist fits the actions
        algorithm_class(cfg).check_env(cfg, env)  # e.g. the model fits the observations
    finally:
        env.close()
    return state


def _requeued(run_dir: Path) -> bool:
    """Whether this is a SLURM job that was requeued (preempted, ``scontrol requeue``, or
    requeued by submitit at its time limit) after its first start wrote ``run_dir``'s
    checkpoint: ``SLURM_RESTART_COUNT`` counts the restarts."""
    restarts = os.environ.get("SLURM_RESTART_COUNT", "")
    return restarts.isdigit() and int(restarts) > 0 and (run_dir / "checkpoints" / LAST).is_file()


def train(cfg: DictConfig, run_dir: str | Path, jobs: int = 1) -> dict[str, Any]:
    """Train one configuration and write its metrics, learning curve and summary to ``run_dir``;
    ``jobs`` launched jobs run at once on this machine (``threads=auto`` takes a share).

    Returns:
        ``final_return`` (the last deterministic evaluation), ``frames``, ``wall_time`` (s) and
        ``run_dir``.
    """
    run_dir = Path(run_dir)
    if _requeued(run_dir):  # a requeued SLURM job continues from its own last checkpoint
        cfg.resume = "auto"
    auto = cfg.get("resume") == "auto"
    state = preflight(cfg, run_dir)
    device = resolve_device(cfg.device)
    seed_everything(int(cfg.seed))
    name = f"{cfg.algo.name}-{cfg.dist.name}-{cfg.env.name}-s{cfg.seed}"
    if auto:  # the run directory's newest checkpoint, if there is one
        cfg.resume = state["path"] if state else None
        print(
            f"beta-rl: resume=auto: continuing from {cfg.resume}"
            if state
            else f"beta-rl: resume=auto: no checkpoint in {run_dir}, starting afresh",
            file=sys.stderr,
        )
    resume_frames = int(state.get("frames", 0)) if state else None
    logger = RunLogger(
        cfg.logger,
        run_dir,
        name,
        cfg,
        resume_frames=resume_frames,
        resume_state=state.get("logger") if state else None,
    )
    start = time.perf_counter()
    # SIGINT/SIGTERM (and submitit's SIGUSR2) stop the loop at the end of an iteration, with a
    # checkpoint there; the loggers are flushed and closed (wandb's offline run finished) before
    # Stopped reaches cli.py.
    with GracefulStop() as stop, intra_op_threads(job_threads(cfg.threads, jobs)):
        try:
            result = loop.train(cfg, device, logger, run_dir, state, stop)
        finally:
            logger.close()
    if importlib.util.find_spec("matplotlib") is not None:  # the beta-rl[report] extra
        from beta_rl.report import plot_learning_curve

        plot_learning_curve(run_dir, title=name)
    return {**result, "wall_time": time.perf_counter() - start, "run_dir": str(run_dir)}
