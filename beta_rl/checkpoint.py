"""Checkpoints: atomic writes, safe and validated reads.

A checkpoint is one ``torch.save`` file holding a dict with ``format`` = :data:`FORMAT`, the run's
config (a plain dict), the loss module's state (networks and observation statistics), optimizer
states, RNG states (tensors and plain numbers) and counters. It is written to a temporary file,
flushed to disk and renamed over the old one, so a run killed mid-write leaves the previous
checkpoint intact.

Every read is ``torch.load(..., weights_only=True)``: a file that carries a pickled callable (a
crafted "checkpoint" whose unpickling would run code) is refused before anything in it runs.
Checkpoints written before the RNG states were stored as plain data hold numpy's legacy state
array; only numpy's array reconstruction is allowed for them, nothing callable.
"""

from __future__ import annotations

import errno
import io
import os
import pickle
import random
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from beta_rl.errors import ConfigError, DiskFull

__all__ = [
    "FORMAT",
    "RESUMABLE_CHANGES",
    "check_resumable",
    "load_checkpoint",
    "load_newest",
    "restore_training",
    "rng_state",
    "save_checkpoint",
    "save_training",
    "training_state",
    "set_rng_state",
]

FORMAT = "beta-rl/1"
LAST = "last.pt"  # the newest checkpoint of a run: checkpoints/last.pt


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temporary file, fsync, rename).

    Raises:
        DiskFull: the disk (or the quota) is full; the temporary file is removed and whatever
            ``path`` held before is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save({"format": FORMAT, **state}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if is_disk_full(err):
            raise DiskFull(
                f"no space left on the disk to write the checkpoint {path}; the previous one is "
                "intact: free some space, then resume=auto continues"
            ) from None
        raise
    return path


def is_disk_full(err: BaseException) -> bool:
    """Whether ``err`` (or the error it wraps: torch's writer raises ``RuntimeError``) is a full
    disk or quota."""
    while err is not None:
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if isinstance(err, RuntimeError) and "No space left on device" in str(err):
            return True
        err = err.__cause__ or err.__context__  # type: ignore[assignment]
    return False


def _numpy_array_globals() -> list[Any]:
    """What ``np.random.get_state()``'s legacy tuple needs to unpickle: numpy's array
    reconstruction and dtypes (data, nothing callable beyond building an array), under the module
    names numpy 1 and numpy 2 write."""
    core = getattr(np, "_core", None) or np.core
    reconstruct = core.multiarray._reconstruct
    return [
        (reconstruct, "numpy.core.multiarray._reconstruct"),
        (reconstruct, "numpy._core.multiarray._reconstruct"),
        np.ndarray,
        np.dtype,
        type(np.dtype(np.uint32)),
    ]


_LEGACY_GLOBALS = {
    "numpy.ndarray",
    "numpy.dtype",
    "numpy.core.multiarray._reconstruct",
    "numpy._core.multiarray._reconstruct",
    "numpy.dtypes.UInt32DType",
}


def safe_load(path: str | Path | bytes, what: str = "resume") -> Any:
    """``torch.load(path, weights_only=True)`` onto the CPU, with one-line errors.

    A file that needs a global beyond tensors and plain containers (a pickled callable) is
    refused without running it; checkpoints of the earlier RNG format get numpy's array
    reconstruction only (:func:`_numpy_array_globals`).

    Raises:
        ConfigError: ``{what}={path}: ...``, naming what is wrong and what is allowed.
    """
    data = path

    def source():  # a fresh reader for each pass over the file
        return io.BytesIO(data) if isinstance(data, bytes) else data

    if isinstance(path, bytes):
        path = "<bytes>"  # for the messages
    try:
        unsafe = set(torch.serialization.get_unsafe_globals_in_checkpoint(source()))
    except Exception:  # not a zip file: truncated, or not a torch file (read below says which)
        unsafe = set()
    refused = sorted(unsafe - _LEGACY_GLOBALS)
    if refused:
        raise ConfigError(
            f"{what}={path}: refused: the file carries pickled code or objects "
            f"({', '.join(refused[:3])}), which beta-rl never loads; allowed: a checkpoint "
            "that beta-rl wrote (tensors, numbers, strings, lists, dicts)"
        )
    try:
        with (
            warnings.catch_warnings(),
            torch.serialization.safe_globals(_numpy_array_globals() if unsafe else []),
        ):
            warnings.simplefilter("ignore")  # "Detected pickle protocol 4" on a plain pickle
            return torch.load(source(), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:  # not a torch zip: a plain pickle, or no pickle
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        if found is None:  # the restricted unpickler stopped at the first thing it does not know
            raise ConfigError(
                f"{what}={path}: not a readable checkpoint (UnpicklingError; nothing in it ran)"
            ) from None
        raise ConfigError(
            f"{what}={path}: refused: the file carries pickled code or objects "
            f"({found.group(1)}), which beta-rl never loads; allowed: a checkpoint that beta-rl "
            "wrote"
        ) from None
    except Exception as err:  # truncated, or not a torch file
        raise ConfigError(
            f"{what}={path}: not a readable checkpoint ({type(err).__name__})"
        ) from None


def load_checkpoint(path: str | Path, what: str = "resume") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (:func:`safe_load`); a missing,
    truncated, foreign or code-carrying file raises a one-line ``ConfigError`` whose message
    starts with ``{what}={path}``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what}={path}: no such checkpoint file")
    state = safe_load(path, what)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ConfigError(f"{what}={path}: not a beta-rl checkpoint (expected format {FORMAT})")
    state["path"] = str(path)
    return state


def checkpoint_files(folder: str | Path) -> list[Path]:
    """A run's checkpoints in the order ``resume=auto`` tries them: ``last.pt``, then the
    numbered ``frames_<N>.pt`` newest first."""
    folder = Path(folder)
    numbered = sorted(folder.glob("frames_*.pt"), reverse=True)
    return [p for p in [folder / LAST, *numbered] if p.is_file()]


def load_newest(folder: str | Path) -> tuple[dict[str, Any] | None, list[str]]:
    """The newest readable checkpoint in ``folder`` (a run's ``checkpoints/``), trying
    :func:`checkpoint_files` in order.

    Returns:
        The loaded checkpoint (``None`` when the folder holds none) and one ``name: reason`` per
        file skipped before it.

    Raises:
        ConfigError: checkpoints exist but none is readable; a run never starts afresh over
            them.
    """
    skipped: list[str] = []
    for path in checkpoint_files(folder):
        try:
            return load_checkpoint(path, what="resume"), skipped
        except ConfigError as err:
            skipped.append(f"{path.name}: {str(err).split(': ', 1)[-1]}")
    if skipped:
        raise ConfigError(
            f"resume=auto: no readable checkpoint in {folder} ({'; '.join(skipped)}); allowed: "
            "resume=PATH to a good checkpoint, or another hydra.run.dir to start afresh"
        )
    return None, skipped


def rng_state() -> dict[str, Any]:
    """The torch, numpy and Python RNG states as tensors and plain numbers (loadable with
    ``weights_only=True``)."""
    numpy = np.random.get_state(legacy=False)
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": numpy["bit_generator"],
            "key": torch.from_numpy(numpy["state"]["key"].astype(np.int64)),
            "pos": int(numpy["state"]["pos"]),
            "has_gauss": int(numpy["has_gauss"]),
            "gauss": float(numpy["gauss"]),
        },
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state` (or the earlier format, numpy's legacy tuple)."""
    torch.set_rng_state(state["torch"])
    numpy = state["numpy"]
    if isinstance(numpy, dict):
        key = np.asarray(numpy["key"].numpy() if torch.is_tensor(numpy["key"]) else numpy["key"])
        numpy = {
            "bit_generator": numpy["bit_generator"],
            "state": {"key": key.astype(np.uint32), "pos": numpy["pos"]},
            "has_gauss": numpy["has_gauss"],
            "gauss": numpy["gauss"],
        }
    np.random.set_state(numpy)
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def training_state(
    config: dict[str, Any],
    loss: torch.nn.Module,
    optimizers: dict[str, torch.optim.Optimizer],
    counters: dict[str, int],
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """What a trainer's checkpoint holds: its settings (``config``, plain containers), the loss
    module's state, each optimizer's state under its name, the RNG states, the counters (frames,
    iteration, ...) and ``extra`` entries (the logger's state, ACER's replay buffer)."""
    return {
        "config": config,
        "loss": loss.state_dict(),
        **{name: optim.state_dict() for name, optim in optimizers.items()},
        "rng": rng_state(),
        **counters,
        **(extra or {}),
    }


def save_training(path: str | Path, state: dict[str, Any], keep: int = 1) -> Path:
    """Write a :func:`training_state` as a run's checkpoint.

    Written atomically as ``frames_<N>.pt`` beside ``path`` (``.../last.pt``), which is then
    pointed at it (a hard link swapped in by rename, where the file system allows, else a second
    atomic write); only the newest ``keep`` numbered files are kept."""
    path = Path(path)
    numbered = save_checkpoint(
        path.with_name(f"frames_{int(state.get('frames', 0)):010d}.pt"), state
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


def check_resumable(state: dict[str, Any], now: dict[str, Any]) -> None:
    """A checkpoint continues only the run that wrote it: every value of the run's config
    (``now``, plain containers) outside :data:`RESUMABLE_CHANGES` must be the same, or a one-line
    ``ConfigError`` names the first that differs. Checked before anything in the run directory
    is touched."""
    saved = state.get("config")
    if not isinstance(saved, dict):
        raise ConfigError(f"resume={state.get('path')}: the checkpoint holds no config")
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
