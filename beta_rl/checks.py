"""Checks of plain argument values, shared by the classes that take them (the algorithms, the
policies, the loggers): each check returns the value to use, or raises a one-line
:class:`ArgumentError` naming the argument, its value and what is allowed.

A class lists its checks by argument name (``ARGS``) and runs them with :func:`check_all`; the
config layer (:mod:`beta_rl.build`) runs the same checks before anything is built, and renames
an error's argument to its config key (``gamma`` → ``algo.gamma``) with
:meth:`ArgumentError.renamed`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from beta_rl.errors import ConfigError

__all__ = [
    "ArgumentError",
    "Check",
    "boolean",
    "check_all",
    "choice",
    "integer",
    "number",
    "optional",
    "positive_numbers",
    "sizes",
    "workers",
]

#: ``check(name, value) -> value``: the value to use, or an :class:`ArgumentError`.
Check = Callable[[str, Any], Any]


class ArgumentError(ConfigError):
    """A bad argument value: ``"<name><rest>"``, e.g. ``gamma=2: must be > 0.0 and <= 1.0``."""

    def __init__(self, name: str, rest: str) -> None:
        super().__init__(f"{name}{rest}")
        self.name, self.rest = name, rest

    def renamed(self, name: str) -> ArgumentError:
        """The same error naming the argument ``name`` (its config key)."""
        return ArgumentError(name, self.rest)


def integer(minimum: int) -> Check:
    """An integer (or a float with an integer value) >= ``minimum``."""

    def check(name: str, value: Any) -> int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        if isinstance(value, float) and value.is_integer():
            ok, value = True, int(value)
        if not ok or value < minimum:
            raise ArgumentError(name, f"={value}: must be an integer >= {minimum}")
        return value

    return check


def number(low: float, high: float = math.inf, *, open_low: bool = True) -> Check:
    """A number in (low, high] (``open_low=False``: [low, high])."""

    def check(name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
            raise ArgumentError(name, f"={value}: must be a number")
        if (value <= low if open_low else value < low) or value > high:
            bound = f"> {float(low)}" if open_low else f">= {float(low)}"
            upper = f" and <= {float(high)}" if high < math.inf else ""
            raise ArgumentError(name, f"={value}: must be {bound}{upper}")
        return float(value)

    return check


def boolean(name: str, value: Any) -> bool:
    """``true`` or ``false``."""
    if not isinstance(value, bool):
        raise ArgumentError(name, f"={value}: must be true or false")
    return value


def choice(*allowed: str) -> Check:
    """One of ``allowed``."""

    def check(name: str, value: Any) -> str:
        if value not in allowed:
            raise ArgumentError(name, f"={value}; allowed: {', '.join(allowed)}")
        return value

    return check


def optional(inner: Check) -> Check:
    """``None``, or what ``inner`` allows."""

    def check(name: str, value: Any) -> Any:
        return None if value is None else inner(name, value)

    return check


def workers(name: str, value: Any) -> int | str:
    """A number of worker processes: an integer >= 1, or ``auto`` (one per available core)."""
    return value if value == "auto" else integer(1)(name, value)


def positive_numbers(name: str, value: Any) -> list[float]:
    """A non-empty list of numbers > 0."""
    values = list(value) if isinstance(value, (list, tuple)) else None
    if not values or any(
        isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 for v in values
    ):
        raise ArgumentError(
            name, f"={values if values is not None else value}: must be positive numbers"
        )
    return [float(v) for v in values]


def sizes(name: str, value: Any) -> list[int]:
    """A non-empty list of integers >= 1 (hidden layer sizes)."""
    values = list(value) if isinstance(value, (list, tuple)) else None
    if not values or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in values):
        raise ArgumentError(
            name, f"={values if values is not None else value}: must be a list of integers >= 1"
        )
    return values


def check_all(checks: Mapping[str, Check], values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with each named check applied (in the order of ``checks``)."""
    out = dict(values)
    for name, check in checks.items():
        if name in out:
            out[name] = check(name, out[name])
    return out
