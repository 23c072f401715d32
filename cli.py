"""``python cli.py ARGS`` in a checkout: the ``beta-rl`` command (:func:`beta_rl.cli.main`)."""

from __future__ import annotations

from beta_rl.cli import main

if __name__ == "__main__":
    main()
