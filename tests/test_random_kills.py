"""Runs killed with SIGKILL at random moments always resume, losing and doubling nothing.

For each algorithm, one tiny run is started again and again with ``resume=auto`` and killed
(its whole process group, as the OOM killer or a lost node would) at a random moment: during
start-up, or a random time after it began to log, and often inside a checkpoint write, which a
hook makes slow (``os.fsync`` and ``os.replace`` sleep in the killed process). Afterwards a last
``resume=auto`` finishes the run, and its ``metrics.csv`` must hold every logged batch exactly
once, in order. ``make test-all``; run this file alone with ``-s`` to see the counts.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from beta_rl.loggers import read_metrics
from tests.conftest import ROOT

pytestmark = pytest.mark.slow

KILLS = 20

# The CLI with slow checkpoint writes: a kill lands inside one often.
SLOW_WRITES = """
import os, sys, time
_fsync, _replace = os.fsync, os.replace
def fsync(fd):
    time.sleep(0.15)
    _fsync(fd)
def replace(a, b):
    time.sleep(0.1)
    _replace(a, b)
os.fsync, os.replace = fsync, replace
sys.argv = ["beta-rl", *sys.argv[1:]]
import cli
cli.main()
"""

COMMON = ("logger=csv", "eval.episodes=1", "checkpoint.keep=3", "env=pendulum")
# Per algorithm: its tiny settings, the frames of one batch (each batch is logged), the checkpoint
# interval and the budget (doubled whenever a run finishes before its kill).
ALGOS = {
    "ac": (
        ("algo=ac", "algo.num_envs=4", "algo.rbf.samples=50", "log_interval_frames=4"),
        4,
        "checkpoint.interval_frames=400",
        20000,
    ),
    "trpo": (
        ("algo=trpo", "algo.num_workers=1", "algo.envs_per_worker=2", "algo.frames_per_batch=64")
        + ("algo.critic_epochs=1", "log_interval_frames=64"),
        64,
        "checkpoint.interval_frames=256",
        12800,
    ),
    "acer": (
        ("algo=acer", "algo.num_workers=1", "algo.envs_per_worker=4", "algo.segment_length=10")
        + ("algo.segments_per_update=2", "algo.replay_start_frames=0", "log_interval_frames=40"),
        40,
        "checkpoint.interval_frames=80",
        4000,
    ),
    "ppo": (
        ("algo=ppo", "algo.envs_per_worker=2", "algo.frames_per_batch=64")
        + ("algo.minibatch_size=32", "algo.epochs=2", "log_interval_frames=64"),
        64,
        "checkpoint.interval_frames=256",
        12800,
    ),
}


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", SLOW_WRITES, *args],
        cwd=cwd,
        env={**env, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group: the kill takes its workers too
    )


def _rows(run: Path) -> int:
    try:
        return (run / "metrics.csv").stat().st_size
    except FileNotFoundError:
        return 0


@pytest.mark.parametrize("algo", list(ALGOS))
def test_runs_killed_at_random_moments_resume_with_nothing_lost_or_doubled(algo, tmp_path):
    settings, per_batch, ckpt_every, total = ALGOS[algo]
    run = tmp_path / "run"
    base = [*COMMON, *settings, ckpt_every, "resume=auto", f"hydra.run.dir={run}"]
    args = [*base, f"total_frames={total}"]
    rng = random.Random(f"kills-{algo}")
    counts = dict.fromkeys(("kills", "in_startup", "in_write", "finished_early"), 0)
    said: list[str] = []
    while counts["kills"] < KILLS:
        before = _rows(run)
        proc = _start(args, tmp_path)
        if rng.random() < 0.3:  # anywhere in start-up: imports, lock, preflight, truncation
            deadline = time.monotonic() + rng.uniform(0.2, 8.0)
            counts["in_startup"] += 1
        else:  # once training logs again, a moment later
            while _rows(run) <= before and proc.poll() is None:
                time.sleep(0.02)
            deadline = time.monotonic() + rng.uniform(0.0, 1.5)
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.01)
        if proc.poll() is not None:  # it finished (or failed) before the kill
            _, err = proc.communicate()
            assert proc.returncode == 0, err[-3000:]
            said += [line for line in err.splitlines() if "resume=auto" in line]
            counts["finished_early"] += 1
            total *= 2  # a longer budget for the same run: a resumable change
            args = [*base, f"total_frames={total}"]
            continue
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        said += [line for line in err.splitlines() if "resume=auto" in line]
        counts["kills"] += 1
        if list((run / "checkpoints").glob("*.tmp")) or list((run / "checkpoints").glob("*.link")):
            counts["in_write"] += 1
    final = subprocess.run(
        [sys.executable, "-c", SLOW_WRITES, *args],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert final.returncode == 0, final.stderr[-3000:]
    said += [line for line in final.stderr.splitlines() if "resume=auto" in line]
    series = read_metrics(run)
    for metric, points in series.items():
        frames = [f for f, _ in points]
        assert frames == sorted(set(frames)), (metric, frames)  # none doubled or out of order
    logged = [f for f, _ in series["train/frames"]]
    last = logged[-1]
    assert last >= total
    assert logged == list(range(per_batch, last + 1, per_batch))  # every batch, once: none lost
    assert [f for f, _ in series["eval/return"]][0] == 0
    counts["resumed"] = sum("continuing from" in line for line in said)
    counts["fell_back"] = sum("skipped" in line for line in said)
    counts["fresh_starts"] = sum("starting afresh" in line for line in said)
    print(f"\n{algo}: {counts}; rows {len(logged)} batches, frames to {last:,}: nothing lost")
    assert counts["kills"] >= KILLS and counts["resumed"] >= KILLS // 2
