"""Intra-op threads that fit the machine: a run's processes share the cores with the other jobs
of its sweep, and OpenMP threads that outnumber the cores spin against each other.

The ``threads`` key of the root config sets the torch intra-op threads of a run's learner (the
job's own process); its child processes (collector workers, ACER's extra learners) use one. A
synchronous collector's workers are idle while the learner updates and the learner waits while
they step, so the learner can have the job's cores. ``auto`` is this job's share: the cores it
may use (:func:`available_cores`) ÷ the jobs its launcher runs at once (:func:`concurrent_jobs`),
capped by the cores other processes leave idle (:func:`idle_cores`).

Nothing here imports torch at module level: the CLI imports this before the config composes.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

from beta_rl.errors import ConfigError

__all__ = [
    "available_cores",
    "concurrent_jobs",
    "idle_cores",
    "intra_op_threads",
    "job_threads",
    "one_thread",
]

#: What a process started by a run (a collector worker, an ACER learner) reads at torch's import.
CHILD_THREADS = "1"


def available_cores() -> int:
    """The CPU cores this job may use: a SLURM job's ``cpus_per_task``, else the cores of this
    process's affinity mask (not every core of a shared node)."""
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "")
    if slurm.isdigit() and int(slurm) > 0:
        return int(slurm)
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def concurrent_jobs(hydra_cfg: Any) -> int:
    """How many jobs of this launch run at once on this machine, from Hydra's config of the job:
    a joblib sweep's ``n_jobs`` (joblib's rule for negative values: cores + 1 + n_jobs); for
    ``submitit_local``, which starts every job of the sweep at once, the cores (one thread
    each); else 1 (a single run, the basic launcher's one job after another, and SLURM and ray
    jobs, each of which gets its own CPUs)."""
    mode = hydra_cfg.get("mode")
    launcher = hydra_cfg.get("launcher")
    target = str(launcher.get("_target_", "")) if launcher is not None else ""
    if getattr(mode, "name", mode) != "MULTIRUN":
        return 1
    if target.endswith("submitit_launcher.LocalLauncher"):
        return available_cores()
    if "joblib" not in target.lower():
        return 1
    n = launcher.get("n_jobs")
    if not isinstance(n, int) or n == 0:
        return 1
    return max(1, n if n > 0 else available_cores() + 1 + n)


def idle_cores() -> int:
    """The cores of :func:`available_cores` that other processes do not keep busy: less the
    1-minute load average (at least 1)."""
    cores = available_cores()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    return max(1, min(cores, cores - round(load)))


def job_threads(setting: Any, jobs: int = 1) -> int:
    """The ``threads`` setting as a number: an integer >= 1 as it is; ``auto`` the job's share of
    the cores, ``available_cores() // jobs``, and no more than the :func:`idle_cores` when it
    starts (at least 1): threads on cores that other processes keep busy wait for each other,
    and the small layers of these models then run many times slower (benchmarks/RESULTS.md)."""
    if setting == "auto":
        return max(1, min(available_cores() // max(1, int(jobs)), idle_cores()))
    if isinstance(setting, bool) or not isinstance(setting, int) or setting < 1:
        raise ConfigError(f"threads={setting}: must be an integer >= 1 or auto")
    return setting


@contextlib.contextmanager
def intra_op_threads(threads: int) -> Iterator[None]:
    """This process with ``threads`` torch intra-op threads, and the processes it starts with one
    (``OMP_NUM_THREADS``, read when they import torch); both as they were afterwards."""
    import torch

    before, child = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    torch.set_num_threads(threads)
    os.environ["OMP_NUM_THREADS"] = CHILD_THREADS
    try:
        yield
    finally:
        torch.set_num_threads(before)
        if child is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = child


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Torch CPU ops on one intra-op thread for the duration, whatever the caller set: for small
    fixed work (an environment's map build) that gains less from threads than it loses to their
    start and to cores shared with other processes."""
    import torch

    before = torch.get_num_threads()
    if before == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
