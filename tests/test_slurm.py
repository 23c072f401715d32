"""A sweep on a real SLURM cluster (``make test-cluster``; tests/cluster/slurm-up.sh starts a
one-node one): four jobs through ``beta-rl -m hydra/launcher=slurm``, one of them requeued
mid-run with ``scontrol requeue``. SLURM sends it SIGTERM; it checkpoints and exits (143), and
when SLURM starts it again it continues from that checkpoint on its own (no ``resume=auto`` on
the command line: a requeued job always continues its run directory's checkpoint) and ends
with every metric logged once. Then ``beta-rl-report`` reads the sweep.

Marked ``slurm``: run by ``make test-all`` and ``make test-cluster``, skipped where there is no
``sbatch`` or no controller answers. ``BETA_RL_SLURM_PARTITION`` names the partition (else the
cluster's default one)."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from beta_rl.checkpoint import load_checkpoint
from beta_rl.loggers import read_metrics
from tests.conftest import beta_rl_command

pytestmark = pytest.mark.slurm

BUDGET = 20000  # frames per job: about 20 s of the actor-critic on Pendulum with 4 copies
REQUEUED = 1  # the job number requeued mid-run (dist=beta seed=1)


def need_cluster() -> None:
    if shutil.which("sbatch") is None:
        pytest.skip("no sbatch here: no SLURM cluster (tests/cluster/slurm-up.sh starts one)")
    if importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is None:
        pytest.skip("hydra-submitit-launcher is not installed (make install-cluster)")
    info = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    if info.returncode != 0 or not re.search(r"idle|mix", info.stdout):
        pytest.skip(f"no idle SLURM node answers sinfo ({(info.stderr or info.stdout).strip()})")


def wait_for(condition, timeout: float, what: str, proc: subprocess.Popen):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = condition()
        if value:
            return value
        if proc.poll() is not None:
            raise AssertionError(f"the sweep ended (exit code {proc.returncode}) before {what}")
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_sweep_on_slurm_survives_a_requeue_and_reports(tmp_path):
    need_cluster()
    sweep = tmp_path / "sweep"
    partition = os.environ.get("BETA_RL_SLURM_PARTITION")
    args = [
        "-m",
        "hydra/launcher=slurm",
        *([f"hydra.launcher.partition={partition}"] if partition else []),
        "hydra.launcher.cpus_per_task=1",
        "hydra.launcher.mem_gb=1",
        "hydra.launcher.timeout_min=8",
        "algo=ac",
        "env=pendulum",
        "dist=beta,gaussian",
        "seed=0,1",
        f"total_frames={BUDGET}",
        "algo.num_envs=4",
        "eval.episodes=2",
        "eval.interval_frames=4000",
        "logger=csv",
        f"hydra.sweep.dir={sweep}",
    ]
    env = {**os.environ, "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    out = open(tmp_path / "sweep.log", "w")  # noqa: SIM115 (closed below)
    start = time.time()
    proc = subprocess.Popen(
        [*beta_rl_command(), *args], cwd=tmp_path, env=env, stdout=out, stderr=subprocess.STDOUT
    )
    try:
        # submitit names each job's folder <array id>_<index>; index = the job number.
        folders = sweep / ".submitit"
        job = wait_for(
            lambda: next(
                (p.name for p in folders.glob(f"*_{REQUEUED}") if re.fullmatch(r"\d+_\d+", p.name)),
                None,
            ),
            120,
            "the job array's submission",
            proc,
        )
        run_dir = wait_for(
            lambda: next(iter(sweep.glob(f"{REQUEUED}_ac_*_s1")), None), 240, "job 1's start", proc
        )

        def mid_run() -> bool:
            try:
                frames = [f for f, _ in read_metrics(run_dir).get("train/frames", [])]
            except (FileNotFoundError, ValueError):
                return False
            return bool(frames) and 2000 <= frames[-1] < BUDGET // 2

        wait_for(mid_run, 240, "job 1 to be mid-run", proc)
        requeued_at = time.time()
        subprocess.run(["scontrol", "requeue", job], check=True, timeout=30)
        proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            subprocess.run(["scancel", job.split("_")[0]], check=False)
        out.close()
    log = (tmp_path / "sweep.log").read_text()
    assert proc.returncode == 0, log[-4000:]

    # The requeued job: stopped by SLURM's SIGTERM with a checkpoint, started again, continued.
    (job_err,) = (folders / job).glob("*_log.err")
    text = job_err.read_text()
    stopped = re.search(r"beta-rl: stopped by SIGTERM at ([\d,]+) frames", text)
    assert stopped, text[-3000:]
    assert f"continuing from {run_dir}/checkpoints/last.pt" in text, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    at = int(stopped.group(1).replace(",", ""))
    assert 0 < at < BUDGET
    series = read_metrics(run_dir)
    assert at in [f for f, _ in series["train/frames"]]  # its checkpoint's frames were logged
    for key, points in series.items():
        frames = [f for f, _ in points]
        assert frames == sorted(set(frames)), key  # strictly increasing: nothing lost or twice

    # Every job finished its budget, in its own run directory.
    runs = sorted(p for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert [p.name.split("_")[0] for p in runs] == ["0", "1", "2", "3"]
    for run in runs:
        assert load_checkpoint(run / "checkpoints" / "last.pt")["frames"] >= BUDGET, run
        assert read_metrics(run)["train/frames"][-1][0] >= BUDGET, run
        assert not (run / "FAILED").exists(), run

    report = subprocess.run(
        [str(Path(sys.executable).with_name("beta-rl-report")), str(sweep)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert report.returncode == 0, report.stderr[-3000:]
    assert (sweep / "report.md").exists() and (sweep / "report.png").exists()
    print(
        f"sweep with a requeue: {time.time() - start:.0f} s (requeued at {requeued_at - start:.0f} s)"
    )
