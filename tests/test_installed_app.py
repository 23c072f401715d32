"""The console script from a non-editable install into a fresh virtual environment (slow)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TORCH = os.environ.get("TORCH", "torch==2.13.0")


@pytest.mark.slow
def test_non_editable_install_finds_its_configs(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    subprocess.run([*pip, TORCH], check=True, timeout=1800)
    subprocess.run([*pip, str(ROOT)], check=True, timeout=1800)
    work = tmp_path / "elsewhere"  # away from the checkout: only the installed files can be used
    work.mkdir()
    env = {**os.environ, "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "PYTHONPATH": ""}
    where = subprocess.run(
        [
            str(venv / "bin" / "python"),
            "-c",
            "import beta_rl, cli; print(beta_rl.__file__, cli.__file__)",
        ],
        cwd=work,
        capture_output=True,
        text=True,
        check=True,
        env=env,
    ).stdout
    assert str(ROOT) not in where and "site-packages" in where
    result = subprocess.run(
        [
            str(venv / "bin" / "beta-rl"),
            "total_frames=400",
            "eval.episodes=2",
            "logger=csv",
            "eval.interval_frames=200",
            f"hydra.run.dir={work}/run",
        ],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "beta-rl: done" in result.stdout
    assert (work / "run" / "metrics.csv").exists()
    bad = subprocess.run(
        [str(venv / "bin" / "beta-rl"), "env=nope"],
        cwd=work,
        capture_output=True,
        text=True,
        env=env,
    )
    assert bad.returncode == 2 and "env=nope is not an option; allowed: ant," in bad.stderr
    # conf/hydra/help/ is packaged: the help names the tool, not Hydra.
    help_ = subprocess.run(
        [str(venv / "bin" / "beta-rl"), "--help"], cwd=work, capture_output=True, text=True, env=env
    )
    assert help_.returncode == 0 and help_.stdout.startswith("beta-rl: the Beta policy"), help_
