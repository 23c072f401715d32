"""Metric logging: a TorchRL logger chosen by ``logger=...`` plus a local ``metrics.csv``.

Whatever the logger, every scalar also goes to ``<run_dir>/metrics.csv`` (long format: one
``frames,metric,value,wall_time`` row per scalar, flushed at each write) so that reports can read a
run without the logger's own format, and a killed run keeps what it had logged.

``logger=wandb`` runs offline by default: no account and no network are needed, and the run is
saved under ``<run_dir>/wandb``; ``wandb sync <run_dir>/wandb/offline-run-*`` uploads it later, and
``logger.mode=online`` logs live.
"""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from beta_rl.errors import ConfigError

__all__ = ["LOGGERS", "RunLogger", "read_metrics", "run_tags"]

LOGGERS = ("wandb", "csv", "tensorboard", "none")
WANDB_MODES = ("offline", "online", "disabled")
CSV_NAME = "metrics.csv"


class RunLogger:
    """Fan scalars out to the configured TorchRL logger and to the run's ``metrics.csv``.

    Args:
        cfg: the ``logger`` config group (``backend``, ``project``, ``mode``, ``group``, ``tags``).
        run_dir: the run directory (Hydra's output directory).
        exp_name: the run's name in the logger.
        config: the whole run config, logged as hyper-parameters.
        resume_frames: a run resumed in its own directory from a checkpoint at this frame count:
            rows ``metrics.csv`` holds beyond it (logged after that checkpoint, before the run
            was stopped) are dropped, since the resumed run logs those iterations again.
    """

    def __init__(
        self,
        cfg: DictConfig,
        run_dir: Path,
        exp_name: str,
        config: DictConfig | None = None,
        resume_frames: int | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._start = time.time()
        path = self.run_dir / CSV_NAME
        if resume_frames is not None and path.exists():
            _truncate_metrics(path, resume_frames)
        new = not path.exists()
        self._file = open(path, "a", newline="")  # noqa: SIM115 (kept open for the run)
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(["frames", "metric", "value", "wall_time"])
            self._file.flush()
        self.backend = cfg.backend
        self.logger = _make_torchrl_logger(cfg, self.run_dir, exp_name, config)

    def log(self, metrics: Mapping[str, float], frames: int) -> None:
        """Log scalars at the given frame count (the x-axis of every curve)."""
        wall = time.time() - self._start
        for key, value in metrics.items():
            value = float(value)
            self._csv.writerow([frames, key, f"{value:.6g}", f"{wall:.2f}"])
            if self.logger is not None:
                self.logger.log_scalar(key, value, step=frames)
        self._file.flush()

    def close(self) -> None:
        self._file.close()
        if self.backend == "wandb" and self.logger is not None:
            self.logger.experiment.finish()


def _make_torchrl_logger(cfg: DictConfig, run_dir: Path, exp_name: str, config: DictConfig | None):
    backend = cfg.backend
    if backend not in LOGGERS:
        raise ConfigError(f"logger.backend={backend}; allowed: {', '.join(LOGGERS)}")
    if backend == "none":
        return None
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name, log_dir=str(run_dir / "csv"))
    if backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name, log_dir=str(run_dir / "tensorboard"))
    mode = cfg.get("mode", "offline")
    if mode not in WANDB_MODES:
        raise ConfigError(f"logger.mode={mode}; allowed: {', '.join(WANDB_MODES)}")
    # Offline must never touch the network or ask for an account.
    os.environ["WANDB_MODE"] = mode
    os.environ.setdefault("WANDB_SILENT", "true")
    from torchrl.record.loggers import WandbLogger

    hparams: dict[str, Any] = (
        OmegaConf.to_container(config, resolve=True) if config is not None else {}  # type: ignore[assignment]
    )
    return WandbLogger(
        exp_name,
        offline=mode != "online",
        save_dir=str(run_dir),
        project=cfg.project,
        mode=mode,
        group=cfg.get("group"),
        tags=run_tags(config, cfg.get("tags")),
        config=hparams,
        log_env_packages=False,
    )


def run_tags(config: DictConfig | None, extra=None) -> list[str]:
    """The dashboard tags of a run: ``algo=``, ``dist=``, ``env=`` (and ``replay_ratio=`` for
    ACER) from its config, then the user's ``logger.tags``."""
    tags: list[str] = []
    if config is not None:
        for key in ("algo", "dist", "env"):
            name = OmegaConf.select(config, f"{key}.name")
            if name is not None:
                tags.append(f"{key}={name}")
        if OmegaConf.select(config, "algo.name") == "acer":
            tags.append(f"replay_ratio={config.replay_ratio}")
    return tags + [str(t) for t in (extra or [])]


def _truncate_metrics(path: Path, frames: int) -> None:
    """Keep the rows of ``path`` logged at or before ``frames`` (atomically rewritten)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    kept = [rows[0]] + [r for r in rows[1:] if r and int(float(r[0])) <= frames]
    if len(kept) == len(rows):
        return
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(kept)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_metrics(run_dir: str | os.PathLike[str]) -> dict[str, list[tuple[int, float]]]:
    """Read a run's ``metrics.csv`` into ``{metric: [(frames, value), ...]}``."""
    series: dict[str, list[tuple[int, float]]] = {}
    with open(Path(run_dir) / CSV_NAME, newline="") as f:
        for row in csv.DictReader(f):
            series.setdefault(row["metric"], []).append((int(row["frames"]), float(row["value"])))
    return series
