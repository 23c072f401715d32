"""User-facing errors: the CLI prints them as one line and exits with code 2."""

from __future__ import annotations

__all__ = ["ConfigError"]


class ConfigError(ValueError):
    """A bad value given by the user (a config value, a path, an action space that does not fit).

    The message names the value and what is allowed; ``cli.py`` prints it without a traceback.
    """
