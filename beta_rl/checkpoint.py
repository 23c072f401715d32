"""Checkpoints: atomic writes, validated reads.

A checkpoint is one ``torch.save`` file holding a dict with ``format`` = :data:`FORMAT`, the run's
config, the loss module's state (networks and observation statistics), optimizer states, RNG
states and counters. It is written to a temporary file, flushed to disk and renamed over the old
one, so a run killed mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from beta_rl.errors import ConfigError

__all__ = [
    "FORMAT",
    "RESUMABLE_CHANGES",
    "check_resumable",
    "load_checkpoint",
    "restore_training",
    "rng_state",
    "save_checkpoint",
    "save_training",
    "set_rng_state",
]

FORMAT = "beta-rl/1"
LAST = "last.pt"  # the newest checkpoint of a run: checkpoints/last.pt


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temporary file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save({"format": FORMAT, **state}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; a missing, truncated or foreign file
    raises a one-line ``ConfigError``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"resume={path}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # truncated or not a torch file
        raise ConfigError(
            f"resume={path}: not a readable checkpoint ({type(err).__name__})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ConfigError(f"resume={path}: not a beta-rl checkpoint (expected format {FORMAT})")
    state["path"] = str(path)
    return state


def rng_state() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_training(
    path: str | Path,
    cfg: DictConfig,
    loss: torch.nn.Module,
    optimizers: dict[str, torch.optim.Optimizer],
    counters: dict[str, int],
    keep: int = 1,
    extra: dict[str, Any] | None = None,
) -> Path:
    """A trainer's checkpoint: the resolved config, the loss module's state, each optimizer's
    state under its name, the RNG states, the counters (frames, iteration, ...) and ``extra``
    entries (the logger's state, ACER's replay buffer).

    Written atomically as ``frames_<N>.pt`` beside ``path`` (``.../last.pt``), which is then
    pointed at it (a hard link swapped in by rename, where the file system allows, else a second
    atomic write); only the newest ``keep`` numbered files are kept."""
    state: dict[str, Any] = {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "loss": loss.state_dict(),
        **{name: optim.state_dict() for name, optim in optimizers.items()},
        "rng": rng_state(),
        **counters,
        **(extra or {}),
    }
    path = Path(path)
    numbered = save_checkpoint(
        path.with_name(f"frames_{int(counters.get('frames', 0)):010d}.pt"), state
    )
    tmp = path.with_name(path.name + ".link")
    try:
        tmp.unlink(missing_ok=True)
        os.link(numbered, tmp)
        os.replace(tmp, path)
    except OSError:
        save_checkpoint(path, state)
    for old in sorted(path.parent.glob("frames_*.pt"))[:-keep]:
        old.unlink(missing_ok=True)
    return path


def restore_training(
    state: str | Path | dict[str, Any],
    loss: torch.nn.Module,
    optimizers: dict[str, torch.optim.Optimizer],
    counters: tuple[str, ...],
) -> dict[str, int]:
    """Load a :func:`save_training` checkpoint (a path, or the dict :func:`load_checkpoint`
    returned) into ``loss`` and ``optimizers``, restore the RNG states, and return the named
    counters. A checkpoint whose networks do not fit raises a one-line ``ConfigError``."""
    source = state if not isinstance(state, dict) else state.get("path", "the checkpoint")
    if not isinstance(state, dict):
        state = load_checkpoint(state)
    missing = [k for k in ("loss", "rng", *optimizers, *counters) if k not in state]
    if missing:
        raise ConfigError(f"resume={source}: the checkpoint lacks {', '.join(missing)}")
    try:
        loss.load_state_dict(state["loss"])
        for name, optim in optimizers.items():
            optim.load_state_dict(state[name])
    except (RuntimeError, KeyError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(
            f"resume={source}: the checkpoint's networks do not fit this run's config ({first})"
        ) from None
    set_rng_state(state["rng"])
    return {k: int(state[k]) for k in counters}


# Keys a resumed run may change: budgets, evaluation, logging, checkpointing, the device.
RESUMABLE_CHANGES = (
    "total_frames",
    "resume",
    "device",
    "log_interval_frames",
    "eval",
    "logger",
    "checkpoint",
)
# Settings of speed, not of the run, that a resumed run may change too (unlisted in messages).
_SPEED_SETTINGS = ("threads",)


def check_resumable(state: dict[str, Any], cfg: DictConfig) -> None:
    """A checkpoint continues only the run that wrote it: every config value outside
    :data:`RESUMABLE_CHANGES` must be the same, or a one-line ``ConfigError`` names the first
    that differs. Checked before anything in the run directory is touched."""
    saved = state.get("config")
    if not isinstance(saved, dict):
        raise ConfigError(f"resume={state.get('path')}: the checkpoint holds no config")
    now = OmegaConf.to_container(cfg, resolve=True)
    differences = sorted(  # another algorithm, task or distribution is named first
        _differences(saved, now),  # type: ignore[arg-type]
        key=lambda d: d[0] not in ("algo.name", "env.name", "dist.name"),
    )
    for key, was, new in differences:
        if key.split(".")[0] not in (*RESUMABLE_CHANGES, *_SPEED_SETTINGS):
            raise ConfigError(
                f"resume={state.get('path')}: the checkpoint was written with {key}={was}, "
                f"this run has {key}={new}; allowed: the checkpoint's config, changing only "
                f"{', '.join(RESUMABLE_CHANGES)}"
            )


def _differences(a: Any, b: Any, prefix: str = ""):
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=str):
            yield from _differences(a.get(key), b.get(key), f"{prefix}{key}.")
    elif a != b:
        yield prefix.rstrip("."), a, b
