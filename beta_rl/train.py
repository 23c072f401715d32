"""Run one training job from a composed config: validate, seed, train (:mod:`beta_rl.trainers.loop`, the
algorithm that ``algo._target_`` names), summarize."""

from __future__ import annotations

import importlib.util
import os
import random
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from beta_rl import build, runlock, workers
from beta_rl.errors import ConfigError
from beta_rl.loggers import CSV_NAME, write_summary
from beta_rl.threads import available_cores, intra_op_threads, job_threads

# Nothing above imports torch: a bad value is one line before it is (preflight's validate).
__all__ = ["preflight", "train", "validate"]


def validate(cfg: DictConfig) -> None:
    """Check every user-settable value a run depends on (:func:`beta_rl.build.validate`: the
    checks of the classes that use them); raise a one-line ``ConfigError``."""
    build.validate(cfg)


def seed_everything(seed: int) -> None:
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def holds_a_run(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds what a run writes (metrics or checkpoints), not only Hydra's
    ``.hydra/`` record or the lock."""
    run_dir = Path(run_dir)
    return (run_dir / CSV_NAME).is_file() or any((run_dir / "checkpoints").glob("*.pt"))


def preflight(cfg: DictConfig, run_dir: str | Path | None = None) -> dict[str, Any] | None:
    """Every check a run can fail before it writes anything, so that bad input never costs data
    already in ``run_dir``: the config's values (:func:`validate`), the device, the logger
    (:func:`~beta_rl.loggers.check_logger`: wandb online needs an account and a network), the
    run directory's lock (:mod:`beta_rl.runlock`: one run per directory, taken here and held
    until the process exits or :func:`train` ends), the checkpoint to resume from
    (``resume=PATH``; or ``resume=auto``: ``run_dir``'s newest readable one, if any, see
    :func:`~beta_rl.checkpoint.load_newest`) and whether it fits this config, and the
    environment (its id, its ``kwargs``, an ATV map file, an action space the distribution
    fits). A fresh run (no ``resume``) into a directory that holds a run is refused: its rows
    would mix with the old ones.

    Returns:
        The loaded checkpoint to resume from, or ``None`` for a fresh start. With
        ``resume=auto``, its ``"skipped"`` entry lists the newer files that were unreadable.
    """
    validate(cfg)
    build.check_logger_settings(cfg)
    if _collector_workers(cfg) > 1:  # its imports overlap the rest of the start (beta_rl.workers)
        workers.start_server()
    created = runlock.acquire(run_dir) if run_dir is not None else False
    try:
        state = _checkpoint_to_resume(cfg, run_dir)
        build.check_task(cfg)  # the dist fits the actions, the model the observations
        if not cfg.get("resume") and run_dir is not None and holds_a_run(run_dir):
            raise ConfigError(
                f"hydra.run.dir={run_dir}: already holds a run (metrics.csv or checkpoints); "
                "allowed: resume=auto to continue it, or another directory"
            )
    except BaseException:
        if run_dir is not None:  # bad input leaves nothing behind: not even the lock
            runlock.release(run_dir)
            if created:
                shutil.rmtree(run_dir, ignore_errors=True)
        raise
    if run_dir is not None:
        runlock.announce(run_dir)
    return state


def _collector_workers(cfg: DictConfig) -> int:
    """The collector worker processes the run will start (``algo.num_workers``; none for ACER's
    Hogwild learners, which fork themselves)."""
    algo = cfg.algo
    if "num_workers" not in algo or int(algo.get("learners", 1)) > 1:
        return 0
    return available_cores() if algo.num_workers == "auto" else int(algo.num_workers)


def _checkpoint_to_resume(cfg: DictConfig, run_dir: str | Path | None) -> dict[str, Any] | None:
    from beta_rl.checkpoint import check_resumable, load_checkpoint, load_newest

    resume = cfg.get("resume")
    state = None
    if resume == "auto":
        if run_dir is not None:
            state, skipped = load_newest(Path(run_dir) / "checkpoints")
            if state is not None:
                state["skipped"] = skipped
    elif resume:
        state = load_checkpoint(resume)
    if state is not None:
        check_resumable(state, build.plain(cfg))
    return state


def _requeued(run_dir: Path) -> bool:
    """Whether this is a SLURM job that was requeued (preempted, ``scontrol requeue``, or
    requeued by submitit at its time limit) after its first start wrote into ``run_dir``:
    ``SLURM_RESTART_COUNT`` counts the restarts."""
    restarts = os.environ.get("SLURM_RESTART_COUNT", "")
    return restarts.isdigit() and int(restarts) > 0 and holds_a_run(run_dir)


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
    try:
        state = preflight(cfg, run_dir)
        return _train(cfg, run_dir, state, auto, jobs)
    finally:
        runlock.release(run_dir)


def _train(
    cfg: DictConfig, run_dir: Path, state: dict[str, Any] | None, auto: bool, jobs: int
) -> dict[str, Any]:
    from beta_rl.trainers.common import GracefulStop

    seed_everything(int(cfg.seed))
    name = f"{cfg.algo.name}-{cfg.dist.name}-{cfg.env.name}-s{cfg.seed}"
    resume_frames = int(state.get("frames", 0)) if state else None
    if auto:  # the run directory's newest readable checkpoint, if there is one
        cfg.resume = state["path"] if state else None
        skipped = "".join(f"; skipped {s}" for s in state.get("skipped", [])) if state else ""
        print(
            f"beta-rl: resume=auto: continuing from {cfg.resume} ({resume_frames:,} frames)"
            f"{skipped}"
            if state
            else f"beta-rl: resume=auto: no checkpoint in {run_dir}, starting afresh",
            file=sys.stderr,
        )
        if state is None and holds_a_run(run_dir):
            resume_frames = -1  # rows logged before the first checkpoint: the fresh run redoes them
    logger = build.logger(cfg, run_dir, name, resume_frames, state.get("logger") if state else None)
    start = time.perf_counter()
    # SIGINT/SIGTERM (and submitit's SIGUSR2) stop the loop at the end of an iteration, with a
    # checkpoint there; the loggers are flushed and closed (wandb's offline run finished) before
    # Stopped reaches cli.py.
    with GracefulStop() as stop, intra_op_threads(job_threads(cfg.threads, jobs)):
        try:
            algo = build.algorithm(cfg)
            if state is not None:
                algo.load(state)
            algo.learn(run_dir=run_dir, logger=logger, stop=stop, **build.learn_settings(cfg))
        finally:
            logger.close()
    if importlib.util.find_spec("matplotlib") is not None:  # the beta-rl[report] extra
        from beta_rl.report.figures import plot_learning_curve

        plot_learning_curve(run_dir, title=name)
    result = {
        "final_return": algo.last_eval,
        "frames": algo.frames,
        "wall_time": time.perf_counter() - start,
        "run_dir": str(run_dir),
    }
    write_summary(run_dir, result)  # last: the mark that the run ended
    return result
