"""User-facing errors: the CLI prints them as one line and exits with code 2 (a bad value), 3 (a
diverged run), 4 (a full disk, :class:`DiskFull`) or 128 + the signal (a run stopped by a signal,
:class:`Stopped`)."""

from __future__ import annotations

import contextlib
import signal as _signal
from pathlib import Path

__all__ = [
    "ConfigError",
    "DiskFull",
    "Interrupted",
    "RunDirLocked",
    "Stopped",
    "TrainingDiverged",
]


class ConfigError(ValueError):
    """A bad value given by the user (a config value, a path, an action space that does not fit).

    The message names the value and what is allowed; ``cli.py`` prints it without a traceback.
    """


class RunDirLocked(ConfigError):
    """Another live process holds the run directory's lock (:mod:`beta_rl.runlock`): the message
    names the holder (pid, host, start time); exit code 2, like any bad value."""


class DiskFull(RuntimeError):
    """A checkpoint or metrics write failed for lack of space (ENOSPC) or quota (EDQUOT). The
    previous checkpoint is intact and ``resume=auto`` continues once space is free; ``cli.py``
    prints the message as one line (exit code :attr:`exit_code`)."""

    exit_code = 4


class TrainingDiverged(RuntimeError):
    """A NaN or inf in a loss, gradient or parameter: the run stops before the bad update is
    applied or checkpointed. The message names the iteration, the value and the last good
    checkpoint, which stays intact; ``cli.py`` prints it as one line (exit code 3)."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM outside training (while Python, the libraries or the run start up, or
    between the jobs of a sweep): ``beta-rl`` raises it from its signal handler, wherever the
    process is, and reports it in one line with exit code 128 + :attr:`signum`. A
    ``KeyboardInterrupt``, so that no ``except Exception`` of a library swallows it."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(_signal.Signals(signum).name)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class Stopped(Exception):
    """A run stopped by SIGINT or SIGTERM (or the cluster's preemption signal) after writing its
    checkpoint at ``frames``: ``cli.py`` prints the message as one line and exits with
    :attr:`exit_code`, 128 + the signal number (130 for SIGINT, 143 for SIGTERM), as a shell
    reports a process a signal ended.

    Args:
        signum: the signal that asked the run to stop.
        frames: the frames trained, the checkpoint's frame count (and the last logged
            ``train/frames``).
        run_dir: the run directory, where ``resume=auto`` finds the checkpoint.
        previous: the handler the signal had before training (a cluster job's own, e.g.
            submitit's requeue on SIGUSR2), called by :meth:`hand_over`.
    """

    def __init__(self, signum: int, frames: int, run_dir: str | Path, previous=None) -> None:
        self.signum, self.frames, self.run_dir, self.previous = (
            signum,
            frames,
            Path(run_dir),
            previous,
        )
        super().__init__(
            f"stopped by {_signal.Signals(signum).name} at {frames:,} frames; resume with "
            f"resume=auto hydra.run.dir={self.run_dir}"
        )

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum)

    def hand_over(self) -> None:
        """Call the handler the signal had before training, if it was a Python function (under
        submitit on SLURM: its SIGUSR2 handler requeues the job and exits, or returns after
        saying why it does not requeue). Exceptions it raises (submitit's "not requeued") are
        swallowed; ``SystemExit`` goes through."""
        if callable(self.previous) and self.previous is not _signal.default_int_handler:
            with contextlib.suppress(Exception):
                self.previous(self.signum, None)
