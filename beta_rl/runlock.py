"""One writer per run directory: an exclusive ``fcntl.flock`` on ``<run_dir>/.lock``.

A run takes the lock in its preflight, before it reads a checkpoint or writes a file, and holds
it until it exits: a second run on the same directory (the same command started twice, a sweep
launched twice into one sweep directory) stops with one line naming the holder and changes no
file. The OS releases a ``flock`` with the process that holds it, so a killed run's lock is free
at once and the next ``resume=auto`` takes it over. ``flock`` works across the nodes of the
shared file systems clusters use (NFS emulates it with POSIX locks; Lustre mounted with
``flock``). A requeued SLURM job whose old instance still holds the lock (it is writing its last
checkpoint on another node) waits for it rather than failing.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from pathlib import Path

from beta_rl.errors import RunDirLocked

__all__ = ["LOCK_NAME", "acquire", "announce", "holder", "release"]

LOCK_NAME = ".lock"
REQUEUE_WAIT_S = 300.0  # a requeued job waits this long for its old instance to let go
# A holder that died (SIGKILL) may leave its worker processes holding the inherited lock for the
# moments they take to notice and exit: its successor waits this long for them.
ORPHAN_WAIT_S = 60.0
# A holder writes its name into the lock file once its preflight has passed: a run that finds the
# lock taken and the file still empty waits this long for the name, to say who holds it.
ANNOUNCE_WAIT_S = 10.0

_held: dict[Path, int] = {}  # run directory → the open lock file's descriptor, in this process


def holder(run_dir: str | Path) -> dict:
    """What the lock file says of its holder (``pid``, ``host``, ``started``, ``slurm_job``);
    empty if unreadable."""
    try:
        return json.loads((Path(run_dir) / LOCK_NAME).read_text() or "{}")
    except (OSError, ValueError):
        return {}


def _dead_here(info: dict) -> bool:
    """Whether the holder named in the lock file ran on this host and is gone."""
    if info.get("host") != socket.gethostname() or not isinstance(info.get("pid"), int):
        return False
    try:
        os.kill(info["pid"], 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _describe(info: dict) -> str:
    if not info:
        return "another process"
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(info.get("started", 0))))
    job = f", SLURM job {info['slurm_job']}" if info.get("slurm_job") else ""
    return f"pid {info.get('pid')} on {info.get('host')} (started {started}{job})"


def acquire(run_dir: str | Path, wait_s: float | None = None) -> bool:
    """Take ``run_dir``'s lock for this process (a no-op if it holds it already).

    Args:
        run_dir: the run directory, created if missing.
        wait_s: how long to wait for a holder to let go; by default none, except for a requeued
            SLURM job whose old instance (the same job id) holds the lock (``REQUEUE_WAIT_S``)
            and for a holder that died here while its workers still exit (``ORPHAN_WAIT_S``).

    Returns:
        Whether this call created ``run_dir`` (a caller whose preflight then fails removes it).

    Raises:
        RunDirLocked: a live process holds the lock; the message names it.
    """
    run_dir = Path(run_dir).absolute()
    if run_dir in _held:
        return False
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = None
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                info = holder(run_dir)
                now = time.monotonic()
                if deadline is None:
                    first = now
                    job = os.environ.get("SLURM_JOB_ID")
                    same_job = job is not None and str(info.get("slurm_job")) == job
                    if wait_s is not None:
                        limit = wait_s
                    elif same_job:
                        limit = REQUEUE_WAIT_S
                    else:
                        limit = ORPHAN_WAIT_S if _dead_here(info) else 0.0
                    deadline = now + limit
                unnamed = not info and now < first + ANNOUNCE_WAIT_S  # its preflight is running
                if now >= deadline and not unnamed:
                    raise RunDirLocked(
                        f"hydra.run.dir={run_dir}: in use by {_describe(info)}; allowed: one run "
                        "per run directory (wait for it, stop it, or choose another directory)"
                    ) from None
                time.sleep(0.2 if unnamed else 0.5)
    except BaseException:
        os.close(fd)
        if created:
            with contextlib.suppress(OSError):
                (run_dir / LOCK_NAME).unlink()
                run_dir.rmdir()
        raise
    _held[run_dir] = fd
    return created


def announce(run_dir: str | Path) -> None:
    """Write this process into the lock file it holds (pid, host, start time, SLURM job), for a
    second run's message. Called once the run's preflight has passed: a run that fails its
    preflight changes no file, the lock file included."""
    fd = _held.get(Path(run_dir).absolute())
    if fd is None:
        return
    info = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.time(),
        "slurm_job": os.environ.get("SLURM_JOB_ID"),
    }
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(info).encode(), 0)


def release(run_dir: str | Path) -> None:
    """Let go of ``run_dir``'s lock, if this process holds it (the OS does it at exit too)."""
    fd = _held.pop(Path(run_dir).absolute(), None)
    if fd is not None:
        os.close(fd)
