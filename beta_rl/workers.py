"""How collector worker processes start: as forks of one server process (multiprocessing's
``forkserver``) that has imported torch, TorchRL, MuJoCo and beta-rl once.

A worker started by ``spawn`` (TorchRL's default) is a fresh interpreter that imports all of
that itself (about 3 s on this project's 2-core machine, while the learner waits), and its exit
runs the interpreter's teardown of those modules (about 0.8 s, which ``shutdown()`` waits for).
A fork of the server starts in 0.1 s and exits at once. A run starts the server as soon as its
config has passed the checks that need no torch (:func:`beta_rl.train.preflight`), so that the
server's imports overlap the run's own start; by the time the collector starts its workers the
server is ready. (benchmarks/RESULTS.md, "Worker start-up".)

The server is started with what every worker must have from its first instruction: one OpenMP
thread (``OMP_NUM_THREADS``, :data:`beta_rl.threads.CHILD_THREADS`) and the stop signals
ignored (:func:`worker_signals`: Ctrl-C reaches the whole process group and SLURM signals every
process of the job step; the learner decides the stop). A fork keeps both.

The forkserver replaces ``spawn`` (which TorchRL sets as the global start method when it is
imported) and, in a joblib (loky) worker, loky's method (whose pickler cannot send the policy's
shared-memory tensors). Where the platform has no forkserver (Windows), workers are spawned;
where ``fork`` was chosen, it is kept.

Nothing here imports torch.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
from contextlib import contextmanager
from multiprocessing import forkserver

from beta_rl.threads import CHILD_THREADS

__all__ = ["PRELOAD", "STOP_SIGNALS", "cluster_signal", "start_server", "worker_signals"]

#: What the server imports before it forks workers: what a collector worker runs (the
#: collectors, the env factories and the MuJoCo tasks' modules).
PRELOAD = ("beta_rl.trainers.common", "beta_rl.envs", "gymnasium.envs.mujoco")

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_STANDARD = ("spawn", "fork", "forkserver")


def cluster_signal() -> signal.Signals | None:
    """The signal submitit asks SLURM for before a job's time limit (``--signal``; SIGUSR2
    unless ``SUBMITIT_PREEMPT_SIGNAL`` names another, as submitit reads it)."""
    return getattr(signal, "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2"), None)


def worker_signals() -> tuple[int, ...]:
    """What collector workers ignore: SIGINT, SIGTERM and SLURM's ``--signal``, which SLURM
    sends to every process of the job step (its default action would end a worker)."""
    usr = cluster_signal()
    return STOP_SIGNALS if usr is None or usr in STOP_SIGNALS else (*STOP_SIGNALS, usr)


@contextmanager
def _as_a_worker_starts():
    """The environment and signal dispositions a process started meanwhile inherits: one
    OpenMP thread, the stop signals ignored (SIG_IGN survives exec; Python keeps an ignored
    SIGINT at start-up). Restored afterwards; a stop signal already pending when they are set
    to SIG_IGN (which discards it) is raised again then, as ``trainers.common._signals_blocked``
    does for the collector's own process starts."""
    signals = worker_signals()
    main = threading.current_thread() is threading.main_thread()
    threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = CHILD_THREADS
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, signals) if main else None
    pending = signal.sigpending() & set(signals) if main else set()
    handlers = {s: signal.signal(s, signal.SIG_IGN) for s in signals} if main else {}
    try:
        yield
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
        for signum in pending:
            signal.pthread_kill(threading.get_ident(), signum)  # pending again, still blocked
        if old_mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
        if threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = threads


def start_server() -> bool:
    """Make the forkserver this process's start method and start its server now, if this
    platform has one and the start method is not ``fork``. Idempotent.

    Returns:
        Whether collector workers will be forks of the server.
    """
    current = multiprocessing.get_start_method(allow_none=True)
    if "forkserver" not in multiprocessing.get_all_start_methods():
        if current not in (None, *_STANDARD):  # loky's: TorchRL's own default instead
            multiprocessing.set_start_method("spawn", force=True)
        return False
    if current == "fork":
        return False
    if current != "forkserver":
        multiprocessing.set_start_method("forkserver", force=True)
    # Only read when the server starts: a no-op once it runs.
    multiprocessing.set_forkserver_preload(list(PRELOAD))
    if threading.current_thread() is not threading.main_thread():
        # Signal dispositions can only be set in the main thread: the server starts with the
        # first worker, which _signals_blocked starts from the main thread.
        return True
    with _as_a_worker_starts():
        forkserver.ensure_running()
    return True
