"""The ``beta-rl`` command: a Hydra app that composes the config and calls :func:`beta_rl.train.train`.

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
exit code 130 or 143; a second Ctrl-C stops at once (exit code 130). In a multirun,
a job that fails (a bad value in one combination, a crash) is reported in one line, its traceback
written to ``<run_dir>/FAILED``, and the sweep goes on; the command then exits with code 1 and a
line naming the failed jobs.

The CLI composes nothing itself and reads no command line: Hydra composes the config (for the
run, after a probe of ``hydra.mode`` inside ``hydra.main``; and per job of a sweep) and raises
what it cannot compose (an unknown option, key or override syntax), which :func:`main` prints as
one line. The :class:`Preflight` callback checks a
single run (:func:`beta_rl.train.preflight`) before Hydra creates or rewrites its run directory;
a sweep that Hydra cannot compose leaves no sweep directory behind.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import shutil
import signal
import sys
import traceback
from collections.abc import Iterator
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import (
    ConfigCompositionException,
    MissingConfigException,
    OverrideParseException,
    SearchPathException,
)
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, InterpolationResolutionError

from beta_rl.errors import ConfigError, DiskFull, RunDirLocked, Stopped, TrainingDiverged

CONFIG_PACKAGE = "beta_rl.conf"
# What Hydra raises for bad command-line input; anything else from Hydra is a bug and raises.
HYDRA_USER_ERRORS = (ConfigCompositionException, OverrideParseException, SearchPathException)

_FAILED_JOBS: list[str] = []  # the jobs of this process's multirun that failed (see FailedJobs)
_NEW_SWEEP_DIR: Path | None = None  # the folder this launch's sweep created (see Preflight)


def _fail(message: str) -> None:
    print(f"beta-rl: error: {message}", file=sys.stderr)
    sys.exit(2)


def one_line(err: Exception) -> str:
    """Hydra's report of bad command-line input (several lines, or a traceback) as one line that
    names the bad value and what is allowed."""
    if isinstance(err, MissingConfigException) and err.options and err.missing_cfg_file:
        group, _, option = err.missing_cfg_file.rpartition("/")
        return f"{group}={option} is not an option; allowed: {', '.join(err.options)}"
    if isinstance(err, OverrideParseException):
        return f"{err.override}: {err.message.splitlines()[0]}; allowed: Hydra's override grammar"
    if isinstance(err.__cause__, (ConfigAttributeError, ConfigKeyError)) and "use +" in str(err):
        # Hydra's "Could not override 'KEY'.\nTo append to your config use +KEY=VALUE"
        override = str(err).rsplit("use +", 1)[1].strip()
        return f"{override}: no such config key; to add a new one write +{override}"
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip())


def _job_failed(err: BaseException) -> None:
    """Record a failed multirun job: one line on stderr, the traceback in ``<run_dir>/FAILED``."""
    hc = HydraConfig.get()
    name = " ".join(hc.overrides.task) or f"job {hc.job.num}"
    run_dir = Path(hc.runtime.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "FAILED").write_text("".join(traceback.format_exception(err)))
    first = str(err).splitlines()[0] if str(err) else type(err).__name__
    print(f"beta-rl: job failed ({name}): {first}; the sweep goes on", file=sys.stderr)


class Preflight(Callback):
    """Bad input stops a launch before Hydra writes anything (registered as
    ``hydra.callbacks.preflight`` in conf/config.yaml). A callback's exceptions are only warned
    about by Hydra, so a bad value exits here, with one line and code 2."""

    def on_run_start(self, config: DictConfig, **kwargs) -> None:
        """A single run: its values, device, logger, checkpoint and environment
        (:func:`beta_rl.train.preflight`), before Hydra creates the run directory (or rewrites
        the ``.hydra/`` record of a run already there)."""
        from beta_rl.train import preflight

        task = copy.deepcopy(config)
        with open_dict(task):
            del task["hydra"]
        try:
            preflight(task, OmegaConf.select(config, "hydra.run.dir"))
        except ConfigError as err:
            _fail(str(err))
        except InterpolationResolutionError as err:  # KEY=${nope}
            _fail(f"{err.full_key}: {str(err).splitlines()[0]}")

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        """A sweep: Hydra composes every job before it launches any, but after it has written
        ``multirun.yaml`` into the sweep directory; :func:`main` removes a directory this launch
        created there if composition fails (each job's values are checked as it starts)."""
        global _NEW_SWEEP_DIR
        sweep = Path(config.hydra.sweep.dir).absolute()
        new = sweep
        while not new.parent.exists():
            new = new.parent
        _NEW_SWEEP_DIR = None if new.exists() else new
        # One launch per sweep directory, checked before Hydra writes multirun.yaml: a second
        # launch stops here, and one into a finished sweep's folder must say resume=auto.
        from beta_rl import runlock

        try:
            runlock.acquire(sweep)
        except ConfigError as err:
            _fail(str(err).replace("hydra.run.dir=", "hydra.sweep.dir=", 1))
        if (sweep / "multirun.yaml").exists() and OmegaConf.select(config, "resume") != "auto":
            runlock.release(sweep)
            _fail(
                f"hydra.sweep.dir={sweep}: already holds a sweep (multirun.yaml); allowed: "
                "resume=auto to continue its jobs, or another directory"
            )
        runlock.announce(sweep)


class FailedJobs(Callback):
    """Collects a multirun's failed jobs from their ``FAILED`` files, in the process that runs
    the sweep: a launcher may run the jobs elsewhere (joblib workers, submitit or SLURM jobs, ray
    tasks), where :func:`_job_failed` cannot reach this process's memory. Registered as
    ``hydra.callbacks.failed_jobs`` in conf/config.yaml."""

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        self._before = self._failed_files(config)  # FAILED files of an earlier sweep, kept apart

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        for path, mtime in sorted(self._failed_files(config).items()):
            if self._before.get(path) == mtime:
                continue
            overrides = path.parent / ".hydra" / "overrides.yaml"
            task = OmegaConf.load(overrides) if overrides.exists() else []
            _FAILED_JOBS.append(" ".join(task) or path.parent.name)

    @staticmethod
    def _failed_files(config: DictConfig) -> dict[Path, float]:
        sweep = Path(config.hydra.sweep.dir)
        return {p: p.stat().st_mtime for p in sweep.glob("**/FAILED")} if sweep.is_dir() else {}


@hydra.main(version_base=None, config_path=f"pkg://{CONFIG_PACKAGE}", config_name="config")
def run(cfg: DictConfig) -> float:
    """Train one job; print a summary line. Returns the final evaluation return (for sweepers)."""
    from beta_rl.train import train

    # TorchRL logs spec-inference chatter at INFO; the progress bar is the CLI's status line.
    logging.getLogger("torchrl").setLevel(logging.WARNING)

    multirun = HydraConfig.get().mode == RunMode.MULTIRUN
    if multirun and cfg.logger.get("backend") == "wandb" and cfg.logger.get("group") is None:
        cfg.logger.group = Path(HydraConfig.get().sweep.dir).name  # a sweep is one wandb group
    try:
        summary = train(cfg, HydraConfig.get().runtime.output_dir)
    except RunDirLocked as err:  # another run's directory: write nothing into it
        if not multirun:
            _fail(str(err))
        print(f"beta-rl: job failed: {err}; the sweep goes on", file=sys.stderr)
        _FAILED_JOBS.append(" ".join(HydraConfig.get().overrides.task))
        return float("nan")
    except ConfigError as err:
        if not multirun:
            _fail(str(err))
        _job_failed(err)
        return float("nan")
    except DiskFull as err:
        print(f"beta-rl: error: {err}", file=sys.stderr)
        if not multirun:
            sys.exit(DiskFull.exit_code)
        with contextlib.suppress(OSError):  # the FAILED file needs space too
            _job_failed(err)
        return float("nan")
    except Stopped as err:
        print(f"beta-rl: {err}", file=sys.stderr)
        # Free the trainer's frames now (collector, envs, networks) rather than at interpreter
        # exit, where their finalizers wait on queue threads for seconds.
        err.__traceback__ = None
        if multirun and err.signum not in (signal.SIGINT, signal.SIGTERM):
            err.hand_over()  # submitit's SIGUSR2 (time limit): it requeues the job and exits,
            _job_failed(err)  # or it returns: the job is not requeued, a failed job
            return float("nan")
        # Exit without a result: a sweep stops here, and a SLURM job requeued by SIGTERM
        # (preemption, scontrol requeue) leaves no result for submitit to take as its last.
        sys.exit(err.exit_code)
    except KeyboardInterrupt:  # a second Ctrl-C (GracefulStop), or one before training began
        print(
            "beta-rl: interrupted at once; resume=auto continues from the last checkpoint",
            file=sys.stderr,
        )
        sys.exit(128 + signal.SIGINT)
    except TrainingDiverged as err:
        if not multirun:
            print(f"beta-rl: error: {err}", file=sys.stderr)
            sys.exit(3)
        _job_failed(err)
        return float("nan")
    except Exception as err:
        if not multirun:
            raise
        _job_failed(err)
        return float("nan")
    print(
        f"beta-rl: done | final eval return {summary['final_return']:.1f} | "
        f"{summary['frames']} frames | {summary['wall_time']:.1f} s | run dir {summary['run_dir']}"
    )
    return summary["final_return"]


@contextlib.contextmanager
def _hydra_errors_raised() -> Iterator[None]:
    """Hydra's own switch (``HYDRA_FULL_ERROR=1``) to raise its exceptions instead of printing
    them, so that :func:`main` can report bad input in one line and bugs raise as they are."""
    before = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        yield
    finally:
        if before is None:
            del os.environ["HYDRA_FULL_ERROR"]
        else:
            os.environ["HYDRA_FULL_ERROR"] = before


def _remove_new_sweep_dir() -> None:
    """Bad input loses nothing and leaves nothing: the sweep folder this launch created, if all
    it holds is Hydra's ``multirun.yaml`` (a sweep that failed to compose ran no job)."""
    new = getattr(sys.modules.get("cli"), "_NEW_SWEEP_DIR", _NEW_SWEEP_DIR)
    if new is not None and new.is_dir():
        files = [p for p in new.rglob("*") if not p.is_dir() and p.name != ".lock"]
        if [p.name for p in files] == ["multirun.yaml"]:
            shutil.rmtree(new)


def main() -> None:
    """Console-script entry point."""
    global _NEW_SWEEP_DIR
    _FAILED_JOBS.clear()
    _NEW_SWEEP_DIR = None
    try:
        with _hydra_errors_raised():
            run()
    except HYDRA_USER_ERRORS as err:
        _remove_new_sweep_dir()
        _fail(one_line(err))
    # FailedJobs, instantiated by Hydra from `cli.FailedJobs`, fills the `cli` module's list
    # (under `python cli.py` this module is `__main__`, another copy).
    failed = getattr(sys.modules.get("cli"), "_FAILED_JOBS", _FAILED_JOBS)
    if failed:
        print(
            f"beta-rl: {len(failed)} job(s) of the sweep failed: {'; '.join(failed)}",
            file=sys.stderr,
        )
        sys.exit(1)


if __name__ == "__main__":
    main()
