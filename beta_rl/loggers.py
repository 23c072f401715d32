"""Metric logging: a TorchRL logger chosen by ``logger=...`` plus a local ``metrics.csv``.

Whatever the logger, every scalar also goes to ``<run_dir>/metrics.csv`` (long format: one
``frames,metric,value,wall_time`` row per scalar, flushed at each write) so that reports can read a
run without the logger's own format, and a killed run keeps what it had logged.

``logger=wandb`` runs offline by default: no account and no network are needed, and the run is
saved under ``<run_dir>/wandb``; ``wandb sync <run_dir>/wandb/offline-run-*`` uploads it later, and
``logger.mode=online`` logs live (it checks for an API key and that the server answers before the
run starts, and fails at once with one line otherwise: nothing waits on a network that is not
there).

A resumed run continues its logger where the checkpoint left it: the checkpoint holds the TorchRL
logger's state (:meth:`RunLogger.state_dict`), the wandb run keeps its id, TensorBoard drops the
events written after the checkpoint (``purge_step``), and the CSV files (ours and TorchRL's) drop
their rows beyond the checkpoint's frame count, so no step is logged twice.
"""

from __future__ import annotations

import csv
import errno
import importlib.util
import json
import math
import netrc
import os
import socket
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from beta_rl.arguments import LOGGERS, WANDB_MODES
from beta_rl.errors import ConfigError, DiskFull

__all__ = ["LOGGERS", "RunLogger", "check_logger", "read_metrics", "run_tags", "write_summary"]

CSV_NAME = "metrics.csv"
SUMMARY = "summary.json"  # written last: the mark that a run ended, with its final metrics
LAST_EVALS = 3  # the final return: the mean of the last this many evaluations


class RunLogger:
    """Fan scalars out to a TorchRL logger and to the run's ``metrics.csv``.

    Args:
        run_dir: the run directory (the CLI: Hydra's output directory).
        backend: ``wandb`` (offline by default), ``csv``, ``tensorboard`` or ``none``
            (``metrics.csv`` only).
        name: the run's name in the logger.
        hparams: the run's settings (plain containers), logged as hyper-parameters; its
            ``algo``, ``dist`` and ``env`` names (and ACER's ``replay_ratio``) become tags.
        tags: more dashboard tags.
        mode: wandb's ``offline``, ``online`` or ``disabled``.
        project: the wandb project.
        group: the wandb group (e.g. a sweep's name).
        resume_frames: a run resumed in its own directory from a checkpoint at this frame count:
            rows ``metrics.csv`` holds beyond it (logged after that checkpoint, before the run
            was stopped) are dropped, since the resumed run logs those iterations again.
        resume_state: the checkpoint's ``logger`` entry (:meth:`state_dict`): the TorchRL
            logger continues from it (the same wandb run, the CSV logger's counters).
    """

    def __init__(
        self,
        run_dir: str | Path,
        backend: str = "csv",
        *,
        name: str = "run",
        hparams: Mapping[str, Any] | None = None,
        tags: Sequence[str] = (),
        mode: str = "offline",
        project: str = "beta-rl",
        group: str | None = None,
        resume_frames: int | None = None,
        resume_state: Mapping[str, Any] | None = None,
    ) -> None:
        check_logger(backend, mode)  # before anything in run_dir is touched
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._start = time.time()
        self._full = False  # a write failed for lack of space
        path = self.run_dir / CSV_NAME
        if resume_frames is not None and path.exists():
            _truncate_rows(path, resume_frames, header=True)
        new = not path.exists()
        self._file = open(path, "a", newline="")  # noqa: SIM115 (kept open for the run)
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(["frames", "metric", "value", "wall_time"])
            self._file.flush()
        self.backend = backend
        saved = None
        if resume_state and resume_state.get("backend") == self.backend:
            saved = resume_state.get("torchrl")
        self.logger = _make_torchrl_logger(
            backend,
            self.run_dir,
            name,
            dict(hparams or {}),
            run_tags(hparams, tags),
            mode,
            project,
            group,
            resume_frames,
            saved,
        )
        if saved is not None:
            self.logger.load_state_dict(saved)

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the logger: its backend and the TorchRL logger's state."""
        return {
            "backend": self.backend,
            "torchrl": self.logger.state_dict() if self.logger is not None else None,
        }

    def log(self, metrics: Mapping[str, float], frames: int) -> None:
        """Log scalars at the given frame count (the x-axis of every curve)."""
        wall = time.time() - self._start
        try:
            for key, value in metrics.items():
                value = float(value)
                self._csv.writerow([frames, key, f"{value:.6g}", f"{wall:.2f}"])
                if self.logger is not None:
                    self.logger.log_scalar(key, value, step=frames)
            self._file.flush()
        except OSError as err:
            if err.errno in (errno.ENOSPC, errno.EDQUOT):
                self._full = True
                raise DiskFull(
                    f"no space left on the disk to write the metrics in {self.run_dir}; the last "
                    "checkpoint is intact: free some space, then resume=auto continues"
                ) from None
            raise

    def close(self) -> None:
        try:
            self._file.close()
        except OSError:  # a full disk: the rows it could not write are logged again on resume
            if not self._full:
                raise
        if self.backend == "wandb" and self.logger is not None:
            self.logger.experiment.finish()


def _make_torchrl_logger(
    backend: str,
    run_dir: Path,
    exp_name: str,
    hparams: dict[str, Any],
    tags: list[str],
    mode: str,
    project: str,
    group: str | None,
    resume_frames: int | None = None,
    saved: Mapping[str, Any] | None = None,
):
    if backend == "none":
        return None
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger

        if resume_frames is not None:
            for path in (run_dir / "csv" / exp_name / "scalars").rglob("*.csv"):
                _truncate_rows(path, resume_frames, header=False)
        return CSVLogger(exp_name, log_dir=str(run_dir / "csv"))
    if backend == "tensorboard":
        return _tensorboard_logger(exp_name, str(run_dir / "tensorboard"), resume_frames)
    # Offline must never touch the network or ask for an account.
    os.environ["WANDB_MODE"] = mode
    os.environ.setdefault("WANDB_SILENT", "true")
    from torchrl.record.loggers import WandbLogger

    return WandbLogger(
        exp_name,
        offline=mode != "online",
        save_dir=str(run_dir),
        project=project,
        mode=mode,
        group=group,
        tags=tags,
        config=hparams,
        log_env_packages=False,
        # A resumed run logs to the run its checkpoint was written by (resume="allow").
        id=(saved or {}).get("local", {}).get("id"),
    )


def _tensorboard_logger(exp_name: str, log_dir: str, resume_frames: int | None = None):
    """TorchRL's TensorboardLogger with ``purge_step``: a run resumed from a checkpoint at
    ``resume_frames`` drops the events an earlier process wrote after it, so no step appears
    twice. (Defined here, when it is used: this module imports no torch.)"""
    from torchrl.record.loggers import TensorboardLogger

    class PurgingTensorboardLogger(TensorboardLogger):
        def _create_experiment(self):
            from torch.utils.tensorboard import SummaryWriter

            log_dir = os.path.join(self.log_dir, self.exp_name)
            purge = None if resume_frames is None else resume_frames + 1
            return SummaryWriter(log_dir=log_dir, purge_step=purge)

    return PurgingTensorboardLogger(exp_name, log_dir=log_dir)


def check_logger(backend: str, mode: str = "offline") -> None:
    """What a logger setting needs, checked at once with a one-line ``ConfigError``: a known
    backend and wandb mode, the tensorboard package, and for ``mode="online"`` an API key and a
    server that answers."""
    if backend not in LOGGERS:
        raise ConfigError(f"logger.backend={backend}; allowed: {', '.join(LOGGERS)}")
    if backend == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ConfigError(
                "logger=tensorboard: the tensorboard package is not installed "
                "(pip install tensorboard); allowed here: wandb, csv, none"
            ) from None
    if backend == "wandb":
        if importlib.util.find_spec("wandb") is None:
            raise ConfigError(
                "logger=wandb: the wandb package is not installed (pip install 'beta-rl[wandb]'); "
                "allowed here: csv, tensorboard, none"
            )
        if mode not in WANDB_MODES:
            raise ConfigError(f"logger.mode={mode}; allowed: {', '.join(WANDB_MODES)}")
        if mode == "online":
            _check_wandb_online()


def _check_wandb_online(timeout: float = 5.0) -> None:
    """``logger.mode=online`` needs an API key and a server that answers: check both now, in a
    few seconds at most, rather than let wandb prompt for a login or retry for minutes."""
    base = os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai")
    host = base.split("://", 1)[-1].split("/", 1)[0]
    name, _, port = host.partition(":")
    key = os.environ.get("WANDB_API_KEY")
    if not key:
        try:
            key = (netrc.netrc().authenticators(name) or (None, None, None))[2]
        except (OSError, netrc.NetrcParseError):
            key = None
    if not key:
        raise ConfigError(
            f"logger.mode=online: no wandb API key for {base} (run `wandb login` or set "
            "WANDB_API_KEY); allowed without an account: logger.mode=offline, disabled"
        )
    try:
        socket.create_connection((name, int(port or 443)), timeout=timeout).close()
    except OSError as err:
        raise ConfigError(
            f"logger.mode=online: cannot reach {base} ({type(err).__name__}); allowed "
            "without a network: logger.mode=offline (then `wandb sync`), disabled"
        ) from None


def run_tags(config: Mapping[str, Any] | None, extra=None) -> list[str]:
    """The dashboard tags of a run: ``algo=``, ``dist=``, ``env=`` (and ``replay_ratio=`` for
    ACER) from its settings (plain containers), then ``extra``."""
    tags: list[str] = []
    config = config or {}
    for key in ("algo", "dist", "env"):
        name = (config.get(key) or {}).get("name")
        if name is not None:
            tags.append(f"{key}={name}")
    if (config.get("algo") or {}).get("name") == "acer":
        tags.append(f"replay_ratio={config.get('replay_ratio')}")
    return tags + [str(t) for t in (extra or [])]


def _truncate_rows(path: Path, frames: int, header: bool) -> None:
    """Keep the rows of a CSV file whose first column (frames) is at most ``frames`` (``-1``:
    none), rewriting it atomically. A row a killed or out-of-space write left incomplete is
    dropped too."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head, body = (rows[:1], rows[1:]) if header else ([], rows)
    kept = head + [r for r in body if _row_frames(r, head[0] if head else None) <= frames]
    if len(kept) == len(rows):
        return
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(kept)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _row_frames(row: list[str], header: list[str] | None) -> float:
    """A row's frame count; ``inf`` (dropped) for a row that is incomplete: fewer fields than the
    header names, or a number cut short (``metrics.csv``'s value and wall time; every field of
    TorchRL's headerless ``step,value`` files)."""
    try:
        if header is None:
            [float(v) for v in row]
        elif len(row) != len(header):
            return math.inf
        else:
            float(row[2]), float(row[3])
        return int(float(row[0]))
    except (ValueError, IndexError):
        return math.inf


def read_metrics(run_dir: str | os.PathLike[str]) -> dict[str, list[tuple[int, float]]]:
    """Read a run's ``metrics.csv`` into ``{metric: [(frames, value), ...]}``."""
    series: dict[str, list[tuple[int, float]]] = {}
    with open(Path(run_dir) / CSV_NAME, newline="") as f:
        for row in csv.DictReader(f):
            series.setdefault(row["metric"], []).append((int(row["frames"]), float(row["value"])))
    return series


def write_summary(run_dir: str | Path, result: dict) -> Path:
    """Write ``summary.json`` (atomically): the run's final metrics, and the mark that it ended.

    ``result`` is what ``beta_rl.train.train`` returns (``final_return``, ``frames``,
    ``wall_time``, ...); the mean of the last :data:`LAST_EVALS` evaluations is added as
    ``final``.
    """
    run_dir = Path(run_dir)
    evals = [v for _, v in read_metrics(run_dir).get("eval/return", [])][-LAST_EVALS:]
    summary = {
        **{k: v for k, v in result.items() if k != "run_dir"},
        "final": sum(evals) / len(evals) if evals else None,
    }
    out = run_dir / SUMMARY
    partial = out.with_name(out.name + ".partial")
    partial.write_text(json.dumps(summary, indent=1, default=float) + "\n")
    os.replace(partial, out)
    return out
