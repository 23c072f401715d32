"""Shared fixtures: config composition with Hydra's compose API, the CLI in this process
(``main``: most CLI tests) and the installed command (``cli``, ``run_cli``: a handful)."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from importlib import resources
from pathlib import Path

import absl.logging
import pytest
import torch
from hydra import compose, initialize_config_module

# beta-rl-report's rliable imports absl, whose handler keeps the sys.stderr of its import: under
# pytest, a capture file. Hydra's logging set-up (an in-process cli.main) closes every handler,
# and absl's closes its stream unless it is one of sys's own: it would close pytest's capture.
absl.logging.get_absl_handler().python_handler.stream = sys.__stderr__
logging.getLogger("torchrl").setLevel(logging.WARNING)
torch.set_num_threads(1)  # tiny models; pytest-xdist runs one worker per core
os.environ.setdefault("WANDB_MODE", "offline")

ROOT = Path(__file__).resolve().parents[1]


def compose_config(*overrides: str):
    """The config ``beta-rl`` would build for these command-line overrides."""
    with initialize_config_module("beta_rl.conf", version_base=None):
        return compose("config", overrides=list(overrides))


def group_options(group: str) -> list[str]:
    """The options of a config group, from the packaged ``conf/`` folder."""
    folder = resources.files("beta_rl.conf") / group
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def beta_rl_command() -> list[str]:
    """The installed console script next to this interpreter, else ``python cli.py``."""
    script = Path(sys.executable).with_name("beta-rl")
    if script.exists():
        return [str(script)]
    found = shutil.which("beta-rl")
    return [found] if found else [sys.executable, str(ROOT / "cli.py")]


def run_cli(
    *args: str, cwd: Path, timeout: float = 300, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "WANDB_MODE": "offline",
        "MPLBACKEND": "Agg",
        "OMP_NUM_THREADS": "1",
        **(env or {}),
    }
    return subprocess.run(
        [*beta_rl_command(), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


@pytest.fixture
def cli(tmp_path):
    """Run ``beta-rl`` with its output directory under ``tmp_path``."""

    def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return run_cli(*args, f"hydra.run.dir={tmp_path}/run", cwd=tmp_path, timeout=timeout)

    return _run


@pytest.fixture
def main(capsys, monkeypatch):
    """Run ``beta-rl ARGS`` in this process: :func:`cli.main`, the console script's own code,
    without a start-up of Python, torch and Hydra per call. Returns what a subprocess would."""
    import cli

    def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
        if cwd is not None:
            monkeypatch.chdir(cwd)
        monkeypatch.setattr(sys, "argv", ["beta-rl", *args])
        capsys.readouterr()
        try:
            cli.main()
            code = 0
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else (exit_.code is not None)
        out = capsys.readouterr()
        return subprocess.CompletedProcess(["beta-rl", *args], code, out.out, out.err)

    return _run


# The longest fast tests, started first: with one worker per core, a 45 s test collected last
# leaves the other worker idle at the end (longest-first scheduling).
LONG_FIRST = ("tests/test_learning.py::", "tests/test_graceful_stop.py::")


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: not item.nodeid.startswith(LONG_FIRST))  # stable: else unchanged
