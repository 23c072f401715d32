"""Config checks shared by the validators of the run, the algorithms and the distributions: each
raises a one-line :class:`~beta_rl.errors.ConfigError` naming the key, its value and what is
allowed."""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig

from beta_rl.errors import ConfigError

__all__ = ["boolean", "get", "integer", "number", "workers"]


def get(cfg: DictConfig, key: str) -> Any:
    """``cfg``'s value at the dotted ``key``; a missing key is a ``ConfigError``."""
    node: Any = cfg
    for part in key.split("."):
        if not isinstance(node, DictConfig) or part not in node:
            raise ConfigError(f"{key} is missing from the config")
        node = node[part]
    return node


def integer(cfg: DictConfig, key: str, minimum: int) -> int:
    """An integer (or a float with an integer value) >= ``minimum``."""
    value = get(cfg, key)
    ok = isinstance(value, int) and not isinstance(value, bool)
    if isinstance(value, float) and value.is_integer():
        ok, value = True, int(value)
    if not ok or value < minimum:
        raise ConfigError(f"{key}={value}: must be an integer >= {minimum}")
    return value


def number(
    cfg: DictConfig, key: str, low: float, high: float = float("inf"), *, open_low: bool = True
) -> float:
    """A number in (low, high] (``open_low=False``: [low, high])."""
    value = get(cfg, key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
        raise ConfigError(f"{key}={value}: must be a number")
    if (value <= low if open_low else value < low) or value > high:
        bound = f"> {low}" if open_low else f">= {low}"
        raise ConfigError(
            f"{key}={value}: must be {bound}" + (f" and <= {high}" if high < float("inf") else "")
        )
    return float(value)


def boolean(cfg: DictConfig, key: str) -> bool:
    """``true`` or ``false``."""
    value = get(cfg, key)
    if not isinstance(value, bool):
        raise ConfigError(f"{key}={value}: must be true or false")
    return value


def workers(cfg: DictConfig) -> None:
    """``algo.num_workers`` (an integer >= 1 or ``auto``) and ``algo.envs_per_worker``, for the
    algorithms that collect with :func:`~beta_rl.trainers.common.make_collector`."""
    if get(cfg, "algo.num_workers") != "auto":
        integer(cfg, "algo.num_workers", 1)
    integer(cfg, "algo.envs_per_worker", 1)
