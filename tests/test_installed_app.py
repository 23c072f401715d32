"""The console script from non-editable installs into fresh virtual environments (slow): with
every extra, and with the core alone (``pip install beta-rl``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TORCH = os.environ.get("TORCH", "torch==2.13.0")


def _venv(tmp_path: Path, requirement: str) -> Path:
    """A fresh virtual environment with torch (pinned first) and ``requirement``; its bin/."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    subprocess.run([*pip, TORCH], check=True, timeout=1800)
    subprocess.run([*pip, requirement], check=True, timeout=1800)
    return venv / "bin"


def _run(args: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "PYTHONPATH": ""}
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.slow
def test_non_editable_install_finds_its_configs(tmp_path):
    bin_ = _venv(tmp_path, f"{ROOT}[all]")
    work = tmp_path / "elsewhere"  # away from the checkout: only the installed files can be used
    work.mkdir()
    where = _run(
        [
            str(bin_ / "python"),
            "-c",
            "import importlib.util, beta_rl.cli; "
            "print(beta_rl.cli.__file__, importlib.util.find_spec('cli'))",
        ],
        work,
    )
    assert where.returncode == 0, where.stderr
    assert str(ROOT) not in where.stdout and "site-packages" in where.stdout
    assert where.stdout.split()[-1] == "None"  # no top-level `cli` module in site-packages
    result = _run(
        [
            str(bin_ / "beta-rl"),
            "total_frames=400",
            "eval.episodes=2",
            "logger=csv",
            "eval.interval_frames=200",
            f"hydra.run.dir={work}/run",
        ],
        work,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "beta-rl: done" in result.stdout
    assert (work / "run" / "metrics.csv").exists()
    bad = _run([str(bin_ / "beta-rl"), "env=nope"], work)
    assert bad.returncode == 2 and "env=nope is not an option; allowed: ant," in bad.stderr
    # conf/hydra/help/ is packaged: the help names the tool, not Hydra.
    help_ = _run([str(bin_ / "beta-rl"), "--help"], work)
    assert help_.returncode == 0 and help_.stdout.startswith("beta-rl: the Beta policy"), help_


@pytest.mark.slow
def test_the_core_install_trains_builds_a_beta_actor_and_names_missing_extras(tmp_path):
    """``pip install beta-rl`` with no extra: no MuJoCo, wandb, matplotlib, scipy, pandas,
    rliable or launchers. The actor-critic trains on Pendulum with logger=csv; make_actor builds
    a Beta policy in plain TorchRL code; a task or logger that needs an extra is one line."""
    bin_ = _venv(tmp_path, str(ROOT))
    work = tmp_path / "elsewhere"
    work.mkdir()
    absent = _run(
        [
            str(bin_ / "python"),
            "-c",
            "import importlib.util as u; print([m for m in ('mujoco', 'wandb', 'matplotlib', "
            "'scipy', 'pandas', 'rliable', 'hydra_plugins.hydra_joblib_launcher') "
            "if u.find_spec(m.split('.')[0]) is not None and u.find_spec(m) is not None])",
        ],
        work,
    )
    assert absent.stdout.strip() == "[]", absent.stdout + absent.stderr
    result = _run(
        [
            str(bin_ / "beta-rl"),
            "logger=csv",
            "total_frames=2000",
            "eval.episodes=2",
            "eval.interval_frames=1000",
            f"hydra.run.dir={work}/run",
        ],
        work,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "beta-rl: done" in result.stdout
    assert "eval/return" in (work / "run" / "metrics.csv").read_text()
    actor = _run(
        [
            str(bin_ / "python"),
            "-c",
            "import torch\n"
            "from tensordict import TensorDict\n"
            "from torchrl.data import Bounded\n"
            "from beta_rl import ScaledBeta\n"
            "from beta_rl.policies import make_actor\n"
            "spec = Bounded(-2.0, 2.0, shape=(1,))\n"
            "actor = make_actor(torch.nn.Linear(3, 2), spec, dist='beta')\n"
            "td = actor(TensorDict({'observation': torch.randn(5, 3)}, batch_size=[5]))\n"
            "dist = actor.get_dist(td)\n"
            "print(type(dist) is ScaledBeta, bool(((td['action'] >= -2) & (td['action'] <= 2))"
            ".all()), tuple(td['action'].shape))\n",
        ],
        work,
    )
    assert actor.returncode == 0, actor.stderr[-3000:]
    assert actor.stdout.split() == ["True", "True", "(5,", "1)"]
    for args, line in [
        (["env=humanoid", "logger=csv"], "allowed: install beta-rl[mujoco]"),
        ([], "logger=wandb: the wandb package is not installed (pip install 'beta-rl[wandb]')"),
    ]:
        bad = _run([str(bin_ / "beta-rl"), *args, f"hydra.run.dir={work}/bad"], work)
        lines = [x for x in bad.stderr.splitlines() if x.strip()]
        assert bad.returncode == 2 and len(lines) == 1 and line in lines[0], bad.stderr[-3000:]
        assert not (work / "bad").exists()
