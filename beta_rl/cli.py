"""The ``beta-rl`` command: composes the config with Hydra and trains (:mod:`beta_rl.app`).

Usage::

    beta-rl                                   # Beta actor-critic on Pendulum (the default job)
    beta-rl algo=ac dist=gaussian dist.clip=action env=mountaincar total_frames=100000
    beta-rl -m dist=beta,gaussian seed=0,1,2  # a multirun sweep
    beta-rl --cfg job                         # print the composed config
    beta-rl --help                            # the groups, the config and more examples

User errors (a bad value, an unknown option, a run directory another run holds) print one line and
exit with code 2; a run that diverges (a NaN or inf in a loss, gradient or parameter) stops with
one line and exit code 3; a full disk (a checkpoint or metrics write fails with ENOSPC or EDQUOT)
stops a run with one line and exit code 4, its previous checkpoint intact. Ctrl-C
(SIGINT) or SIGTERM stops a run at the end of its iteration, with a checkpoint there, one line
(``beta-rl: stopped by SIGTERM at 123,456 frames; resume with resume=auto hydra.run.dir=...``) and
exit code 130 or 143; a second Ctrl-C stops at once (exit code 130). Before training begins
(while Python, the libraries and the run start up) either signal stops at once, with one line
and the same exit codes. In a multirun, a job that fails (a bad value in one combination, a
crash) is reported in one line, its traceback written to ``<run_dir>/FAILED``, and the sweep goes
on; the command then exits with code 1 and a line naming the failed jobs.

This module imports nothing but the standard library (and :mod:`beta_rl.errors`) before it has set its signal handlers, so
that a signal at any moment of start-up is one line rather than a traceback.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator

from beta_rl import while_importing  # the standard library only (beta_rl/__init__.py)
from beta_rl.errors import Interrupted

__all__ = ["main"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _interrupt(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def _raised_again(hook):  # noqa: ANN001, ANN202 (sys.unraisablehook's type is private)
    """``sys.unraisablehook`` for start-up: an :class:`Interrupted` raised where Python ignores
    exceptions (a weakref callback such as the import system's module-lock one, a ``__del__``)
    is not printed but delivered again a moment later, from a timer thread, so that the handler
    raises it in the main thread's own code; anything else goes to ``hook``."""

    def handle(unraisable) -> None:  # noqa: ANN001
        err = unraisable.exc_value
        if isinstance(err, Interrupted):
            again = threading.Timer(0.01, os.kill, (os.getpid(), err.signum))
            again.daemon = True
            again.start()
            return
        hook(unraisable)

    return handle


@contextlib.contextmanager
def _stop_signals_blocked() -> Iterator[None]:
    """SIGINT and SIGTERM blocked in this thread, for torch's own import (about 1.4 s of
    start-up): a handler that raises there sometimes runs inside a C++ callback of torch's
    initialization, which cannot pass the exception on, and the process aborts (SIGABRT, no
    line). A signal sent meanwhile stays pending and is raised as soon as the import has run."""
    before = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


def main() -> None:
    """Console-script entry point: :func:`beta_rl.app.main` with SIGINT and SIGTERM stopping at
    once (training installs its own graceful handlers for its duration)."""
    previous = {s: signal.signal(s, _interrupt) for s in STOP_SIGNALS}
    hook = sys.unraisablehook
    sys.unraisablehook = _raised_again(hook)
    while_importing("torch", _stop_signals_blocked)
    try:
        from beta_rl import app

        app.main()
    except KeyboardInterrupt as err:
        signum = getattr(err, "signum", signal.SIGINT)
        print(
            f"beta-rl: stopped by {signal.Signals(signum).name} before training began",
            file=sys.stderr,
        )
        sys.exit(128 + signum)
    finally:
        sys.unraisablehook = hook
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)


if __name__ == "__main__":
    main()
