"""Hydra launchers: joblib (local parallel), submitit (SLURM, local processes) and ray.

The launcher config groups come from Hydra's plugins (``hydra_plugins.*``, each registers
``hydra/launcher/<name>`` in Hydra's ConfigStore); ``conf/hydra/launcher/`` adds the project's
``slurm`` on top of the plugin's ``submitit_slurm``."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import beta_rl.conf
import pytest
from hydra import compose, initialize_config_module

from tests.conftest import run_cli

LAUNCHERS = Path(beta_rl.conf.__file__).parent / "hydra" / "launcher"
PLUGINS = "hydra_plugins.hydra_{}_launcher"
TARGETS = {
    "joblib": "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher",
    "submitit_local": "hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher",
    "submitit_slurm": "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher",
    "slurm": "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher",
    "ray": "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher",
}
# Where each launcher comes from, and why it may be missing.
SUBMITIT = ("submitit", "hydra-submitit-launcher is not installed (make install-cluster)")
PLUGIN = {
    "joblib": ("joblib", "hydra-joblib-launcher is a base dependency: reinstall (make install)"),
    "submitit_local": SUBMITIT,
    "submitit_slurm": SUBMITIT,
    "slurm": SUBMITIT,
    "ray": (
        "ray",
        "hydra-ray-launcher is not installed: it pins cloudpickle<3 and would downgrade the "
        "cloudpickle 3.x of torchrl/tensordict/gymnasium (opt in: pip install -e '.[ray]')",
    ),
}
# A tiny job (the budgets of tests/test_config_and_cli.py's failing-sweep test).
TINY = [
    "algo=ac",
    "env=pendulum",
    "total_frames=200",
    "algo.num_envs=4",
    "eval.episodes=1",
    "logger=csv",
]


def need(launcher: str) -> None:
    plugin, reason = PLUGIN[launcher]
    if importlib.util.find_spec(PLUGINS.format(plugin)) is None:
        pytest.skip(reason)


def launcher_config(*overrides: str):
    """``hydra.launcher`` as ``beta-rl -m OVERRIDES`` would build it."""
    with initialize_config_module("beta_rl.conf", version_base=None):
        cfg = compose("config", overrides=list(overrides), return_hydra_config=True)
    return cfg.hydra.launcher


@pytest.mark.parametrize("launcher", list(TARGETS))
def test_every_launcher_composes(launcher):
    need(launcher)
    assert launcher_config(f"hydra/launcher={launcher}")._target_ == TARGETS[launcher]


def test_slurm_defaults_and_overrides():
    need("slurm")
    cfg = launcher_config("hydra/launcher=slurm")
    assert (cfg.timeout_min, cfg.cpus_per_task, cfg.mem_gb, cfg.array_parallelism) == (
        720,
        4,
        8,
        64,
    )
    cfg = launcher_config(
        "hydra/launcher=slurm",
        "hydra.launcher.partition=cpu",
        "hydra.launcher.timeout_min=60",
        "+experiment=fig4_2_trpo",
    )
    assert (cfg.partition, cfg.timeout_min, cfg.cpus_per_task) == ("cpu", 60, 4)


def test_slurm_settings_reach_sbatch(main, tmp_path, monkeypatch):
    """The real launcher up to `sbatch`, with stand-ins for `srun` (submitit looks for it) and
    `sbatch` (keeps the job script, then fails: there is no cluster here); in this process."""
    need("slurm")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")
    (bin_dir / "sbatch").write_text(
        '#!/bin/sh\ncp "$1" "$SBATCH_CAPTURE"\necho "sbatch: error: no cluster here" >&2\nexit 1\n'
    )
    for tool in bin_dir.iterdir():
        tool.chmod(0o755)
    script = tmp_path / "job.sh"
    sweep = tmp_path / "sweep"
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("SBATCH_CAPTURE", str(script))
    with pytest.raises(Exception, match="sbatch: error: no cluster here"):  # submitit's error
        main(
            "-m",
            "hydra/launcher=slurm",
            "hydra.launcher.partition=cpu",
            *TINY,
            "seed=0,1,2",
            f"hydra.sweep.dir={sweep}",
            cwd=tmp_path,
        )
    lines = script.read_text().splitlines()
    for option in (
        "--array=0-2%3",  # three jobs, at most min(3, array_parallelism) at once
        "--partition=cpu",
        "--time=720",
        "--cpus-per-task=4",
        "--mem=8GB",
        "--nodes=1",
        "--ntasks-per-node=1",
        "--job-name=cli",
        "--signal=USR2@120",
    ):
        assert f"#SBATCH {option}" in lines, (option, lines)
    (srun,) = [line for line in lines if line.startswith("srun ")]
    assert srun.endswith(f"-m submitit.core._submit {sweep}/.submitit/%j")


def _runs(sweep: Path) -> dict[str, Path]:
    """A sweep's job directories by job number (``<num>_<algo>_<dist>_<env>_s<seed>``)."""
    return {p.name.split("_", 1)[0]: p for p in sweep.iterdir() if p.is_dir() and p.name[0] != "."}


@pytest.mark.slow
def test_joblib_multirun_runs_jobs_in_parallel_processes(tmp_path):
    """Two jobs in two worker processes at the same time: each job's run directory is written
    (``.hydra/``) before the other job's ends (``learning_curve.png``)."""
    need("joblib")
    sweep = tmp_path / "sweep"
    result = run_cli(
        "-m",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        *TINY,
        "seed=0,1",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    runs = _runs(sweep)
    assert sorted(runs) == ["0", "1"]
    done = [line for line in result.stdout.splitlines() if line.startswith("beta-rl: done")]
    assert len(done) == 2  # the workers' stdout is the command's
    for run in runs.values():
        assert any(f"run dir {run}" in line for line in done)
        assert "eval/return" in (run / "metrics.csv").read_text()
        assert not (run / "FAILED").exists()
    start = {k: (r / ".hydra" / "config.yaml").stat().st_mtime for k, r in runs.items()}
    end = {k: (r / "learning_curve.png").stat().st_mtime for k, r in runs.items()}
    assert start["0"] < end["1"] and start["1"] < end["0"], (start, end)


@pytest.mark.slow
def test_joblib_jobs_start_collector_worker_processes(tmp_path):
    """A joblib job runs in a loky worker, whose global start method is loky's; the jobs'
    collectors (2 worker processes each, PPO's default) start them as forks of the workers'
    server all the same (loky's pickler cannot send their shared-memory policy: every such job
    failed before)."""
    need("joblib")
    sweep = tmp_path / "sweep"
    result = run_cli(
        "-m",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        "algo=ppo",
        "algo.num_workers=2",
        "algo.envs_per_worker=2",
        "algo.frames_per_batch=64",
        "algo.compile=false",
        "total_frames=128",
        "eval.episodes=1",
        "env=pendulum",
        "logger=csv",
        "dist=beta,gaussian",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    runs = _runs(sweep)
    assert len(runs) == 2
    for run in runs.values():
        assert not (run / "FAILED").exists(), (run / "FAILED").read_text()[-2000:]
        assert "train/frames" in (run / "metrics.csv").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local", "ray"])
def test_a_failing_job_does_not_stop_a_parallel_sweep(tmp_path, launcher):
    """seed=-1 fails validation in its own process; the other job still runs and the failure's
    traceback lands in the job's FAILED file."""
    need(launcher)
    sweep = tmp_path / "sweep"
    result = run_cli(
        "-m",
        f"hydra/launcher={launcher}",
        *TINY,
        "seed=0,-1",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    runs = _runs(sweep)
    assert sorted(runs) == ["0", "1"], result.stderr[-3000:]
    assert "eval/return" in (runs["0"] / "metrics.csv").read_text()
    assert "seed=-1: must be an integer >= 0" in (runs["1"] / "FAILED").read_text()
    assert not (runs["1"] / "metrics.csv").exists()
    if launcher != "submitit_local":  # joblib's workers and ray's tasks print to the command's
        output = result.stdout + result.stderr
    else:  # submitit: each job's output is in <sweep>/.submitit/<job id>/<job id>_0_log.*
        assert len(list((sweep / ".submitit").glob("*/*_result.pkl"))) == 2
        output = "".join(p.read_text() for p in (sweep / ".submitit").glob("*/*_log.*"))
    assert output.count("beta-rl: done") == 1
    assert "job failed" in output and "the sweep goes on" in output
    assert result.returncode == 1, result.stderr[-3000:]
    assert "1 job(s) of the sweep failed" in result.stderr.strip().splitlines()[-1]


@pytest.mark.slow
def test_submitit_local_runs_a_job(tmp_path):
    need("submitit_local")
    sweep = tmp_path / "sweep"
    result = run_cli(
        "-m",
        "hydra/launcher=submitit_local",
        *TINY,
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    runs = _runs(sweep)
    assert sorted(runs) == ["0"]
    assert "eval/return" in (runs["0"] / "metrics.csv").read_text()
    (log,) = (sweep / ".submitit").glob("*/*_0_log.out")
    assert f"run dir {runs['0']}" in log.read_text()
