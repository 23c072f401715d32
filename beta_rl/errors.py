"""User-facing errors: the CLI prints them as one line and exits with code 2."""

from __future__ import annotations

__all__ = ["ConfigError", "TrainingDiverged"]


class ConfigError(ValueError):
    """A bad value given by the user (a config value, a path, an action space that does not fit).

    The message names the value and what is allowed; ``cli.py`` prints it without a traceback.
    """


class TrainingDiverged(RuntimeError):
    """A NaN or inf in a loss, gradient or parameter: the run stops before the bad update is
    applied or checkpointed. The message names the iteration, the value and the last good
    checkpoint, which stays intact; ``cli.py`` prints it as one line (exit code 3)."""
