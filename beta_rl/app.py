"""The Hydra app behind ``beta-rl`` (:mod:`beta_rl.cli`): the task function that trains one job,
the callbacks that the root config registers, and the mapping of Hydra's errors to one line.

The app composes nothing itself and reads no command line: Hydra composes the config (for the
run, after a probe of ``hydra.mode`` inside ``hydra.main``; and per job of a sweep) and raises
what it cannot compose (an unknown option, key or override syntax), which :func:`main` prints as
one line. The :class:`Preflight` callback checks a single run (:func:`beta_rl.train.preflight`)
before Hydra creates or rewrites its run directory; a sweep that Hydra cannot compose leaves no
sweep directory behind. Nothing here imports torch before the config has composed.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import shutil
import signal
import string
import sys
import traceback
from collections.abc import Iterator
from importlib import resources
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
from beta_rl.threads import concurrent_jobs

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


def run(cfg: DictConfig) -> float:
    """Train one job; print a summary line. Returns the final evaluation return (for sweepers)."""
    from beta_rl.train import train

    # TorchRL logs spec-inference chatter at INFO; the progress bar is the CLI's status line.
    logging.getLogger("torchrl").setLevel(logging.WARNING)

    multirun = HydraConfig.get().mode == RunMode.MULTIRUN
    if multirun and cfg.logger.get("backend") == "wandb" and cfg.logger.get("group") is None:
        cfg.logger.group = Path(HydraConfig.get().sweep.dir).name  # a sweep is one wandb group
    try:
        # threads=auto: this job's share of the cores beside the jobs the launcher runs at once
        jobs = concurrent_jobs(HydraConfig.get())
        summary = train(cfg, HydraConfig.get().runtime.output_dir, jobs)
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
    except KeyboardInterrupt as err:  # a second Ctrl-C (GracefulStop), or one before training
        print(
            "beta-rl: interrupted at once; resume=auto continues from the last checkpoint",
            file=sys.stderr,
        )
        sys.exit(128 + getattr(err, "signum", signal.SIGINT))  # SIGTERM too (Interrupted)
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
    new = _NEW_SWEEP_DIR
    if new is not None and new.is_dir():
        files = [p for p in new.rglob("*") if not p.is_dir() and p.name != ".lock"]
        if [p.name for p in files] == ["multirun.yaml"]:
            shutil.rmtree(new)


def config_groups() -> str:
    """The app's config groups and their options, one ``group: a, b, c`` line each, sorted, as
    Hydra's ``$APP_CONFIG_GROUPS`` lists them, read from the packaged ``conf/`` folder: Hydra
    builds its list by loading its config repository afresh for every group it looks at, most
    of the time ``beta-rl --help`` took."""
    root = resources.files(CONFIG_PACKAGE)
    lines = []
    for group in sorted(p for p in root.iterdir() if p.is_dir() and p.name != "hydra"):
        options = sorted(
            f.name[: -len(".yaml")] for f in group.iterdir() if f.name.endswith(".yaml")
        )
        if options:
            lines.append(f"{group.name}: {', '.join(options)}")
    return "".join(f"{line}\n" for line in lines)


def app_help(overrides: list[str]) -> str:
    """``beta-rl --help [OVERRIDES]``: ``conf/hydra/help/beta_rl.yaml``'s template filled in as
    Hydra's ``app_help`` fills it (the config composed with the overrides, its hydra part
    removed), with the groups from :func:`config_groups`."""
    from hydra import compose, initialize_config_module

    with initialize_config_module(CONFIG_PACKAGE, version_base=None):
        cfg = compose("config", overrides=overrides, return_hydra_config=True)
    template = cfg.hydra.help.template
    with open_dict(cfg):
        del cfg["hydra"]
    return string.Template(template).substitute(
        FLAGS_HELP="",  # unused by the template; Hydra's --hydra-help shows its flags
        HYDRA_CONFIG_GROUPS="",
        APP_CONFIG_GROUPS=config_groups(),
        CONFIG=OmegaConf.to_yaml(cfg),
    )


def main() -> None:
    """Run the Hydra app on ``sys.argv`` (:func:`beta_rl.cli.main`, which handles the signals)."""
    global _NEW_SWEEP_DIR
    _FAILED_JOBS.clear()
    _NEW_SWEEP_DIR = None
    args = sys.argv[1:]
    app = hydra.main(version_base=None, config_path=f"pkg://{CONFIG_PACKAGE}", config_name="config")
    try:
        with _hydra_errors_raised():
            if {"--help", "-h"} & set(args) and all(
                a in ("--help", "-h") or "=" in a for a in args
            ):
                print(app_help([a for a in args if a not in ("--help", "-h")]))
                return
            app(run)()
    except HYDRA_USER_ERRORS as err:
        _remove_new_sweep_dir()
        _fail(one_line(err))
    failed = _FAILED_JOBS  # filled by FailedJobs
    if failed:
        print(
            f"beta-rl: {len(failed)} job(s) of the sweep failed: {'; '.join(failed)}",
            file=sys.stderr,
        )
        sys.exit(1)
