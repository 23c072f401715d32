"""The ``beta-rl`` command: a Hydra app that composes the config and calls :func:`beta_rl.train.train`.

Usage::

    beta-rl                                   # Beta actor-critic on Pendulum (the default job)
    beta-rl algo=ac dist=gaussian dist.clip=action env=mountaincar total_frames=100000
    beta-rl -m dist=beta,gaussian seed=0,1,2  # a multirun sweep
    beta-rl --cfg job                         # print the composed config

User errors (a bad value, an unknown option) print one line and exit with code 2; a run that
diverges (a NaN or inf in a loss, gradient or parameter) stops with one line and exit code 3. Ctrl-C
(SIGINT) or SIGTERM stops a run at the end of its iteration, with a checkpoint there, one line
(``beta-rl: stopped by SIGTERM at 123,456 frames; resume with resume=auto hydra.run.dir=...``) and
exit code 130 or 143; a second Ctrl-C stops at once (exit code 130). In a multirun,
a job that fails (a bad value in one combination, a crash) is reported in one line, its traceback
written to ``<run_dir>/FAILED``, and the sweep goes on; the command then exits with code 1 and a
line naming the failed jobs.
"""

from __future__ import annotations

import logging
import re
import signal
import sys
import traceback
from importlib import resources
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig

from beta_rl.errors import ConfigError, Stopped, TrainingDiverged

CONFIG_PACKAGE = "beta_rl.conf"
_GROUP_OVERRIDE = re.compile(r"^[+~]?([a-z_]+)=([A-Za-z0-9_.,\-]*)$")
_KEY_OVERRIDE = re.compile(r"^([A-Za-z_][\w]*(?:\.[\w]+)*)=")


_FAILED_JOBS: list[str] = []  # the jobs of this process's multirun that failed (see FailedJobs)


def _job_failed(err: BaseException) -> None:
    """Record a failed multirun job: one line on stderr, the traceback in ``<run_dir>/FAILED``."""
    hc = HydraConfig.get()
    name = " ".join(hc.overrides.task) or f"job {hc.job.num}"
    run_dir = Path(hc.runtime.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "FAILED").write_text("".join(traceback.format_exception(err)))
    first = str(err).splitlines()[0] if str(err) else type(err).__name__
    print(f"beta-rl: job failed ({name}): {first}; the sweep goes on", file=sys.stderr)


class FailedJobs(Callback):
    """Collects a multirun's failed jobs from their ``FAILED`` files, in the process that runs
    the sweep: a launcher may run the jobs elsewhere (joblib workers, submitit or SLURM jobs, ray
    tasks), where :func:`_job_failed` cannot reach this process's memory. Registered as
    ``hydra.callbacks.failed_jobs`` in conf/config.yaml."""

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        self._before = self._failed_files(config)  # FAILED files of an earlier sweep, kept apart

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        from omegaconf import OmegaConf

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


def _fail(message: str) -> None:
    print(f"beta-rl: error: {message}", file=sys.stderr)
    sys.exit(2)


def group_options(group: str) -> list[str]:
    """The options of a config group, from the packaged ``conf/`` folder."""
    folder = resources.files(CONFIG_PACKAGE) / group
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def check_group_overrides(args: list[str]) -> None:
    """Reject ``GROUP=OPTION`` (or a sweep ``GROUP=A,B``) naming an option that does not exist,
    with one line listing the options (Hydra's own message spans many lines)."""
    root = resources.files(CONFIG_PACKAGE)
    groups = {p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("_")}
    for arg in args:
        match = _GROUP_OVERRIDE.match(arg)
        if not match or match.group(1) not in groups or arg.startswith("~"):
            continue
        group, value = match.groups()
        options = group_options(group)
        for option in value.split(","):
            if option not in options:
                _fail(f"{group}={option} is not an option; allowed: {', '.join(options)}")


def check_key_overrides(args: list[str]) -> None:
    """Reject ``KEY=VALUE`` for a key the config does not have, in one line (Hydra's message
    spans many lines). The config checked is the defaults with the command's group choices (the
    first option of a sweep); ``+KEY=``, ``~KEY``, ``hydra.*`` and flags are left to Hydra."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    root = resources.files(CONFIG_PACKAGE)
    groups = {p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("_")}
    choices, keys = [], []
    for arg in args:
        match = _GROUP_OVERRIDE.match(arg)
        if match and match.group(1) in groups:
            plus = "+" if arg.startswith("+") else ""
            choices.append(f"{plus}{match.group(1)}={match.group(2).split(',')[0]}")
            continue
        match = _KEY_OVERRIDE.match(arg)
        if match and not match.group(1).startswith("hydra."):
            keys.append((arg, match.group(1)))
    if not keys:
        return
    with initialize_config_module(CONFIG_PACKAGE, version_base=None):
        cfg = compose("config", overrides=choices)
    missing = object()
    for arg, key in keys:
        if OmegaConf.select(cfg, key, default=missing) is missing:
            _fail(f"{arg}: no such config key; to add a new one write +{arg}")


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
    except ConfigError as err:
        if not multirun:
            _fail(str(err))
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


def preflight(args: list[str]) -> None:
    """A single run is checked before Hydra creates its run directory (and rewrites the
    ``.hydra/`` record of a run already there): its config, device, checkpoint and environment
    (:func:`beta_rl.train.preflight`). A multirun checks each job as it starts; other flags
    (``--cfg``, ``--help``) are left to Hydra."""
    if any(arg.startswith("-") for arg in args):
        return
    from hydra import compose, initialize_config_module

    from beta_rl.train import preflight as check

    run_dir = next((a.split("=", 1)[1] for a in args if a.startswith("hydra.run.dir=")), None)
    task = [a for a in args if not a.lstrip("+~").startswith(("hydra.", "hydra/"))]
    try:
        with initialize_config_module(CONFIG_PACKAGE, version_base=None):
            cfg = compose("config", overrides=task)
    except Exception:  # an override Hydra itself rejects: Hydra reports it as it starts
        return
    try:
        check(cfg, run_dir)
    except ConfigError as err:
        _fail(str(err))


def main() -> None:
    """Console-script entry point."""
    check_group_overrides(sys.argv[1:])
    check_key_overrides(sys.argv[1:])
    preflight(sys.argv[1:])
    run()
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
