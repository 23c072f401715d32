"""Collector workers: forks of one server process (beta_rl.workers), seeded from the run's seed.
Real TorchRL collectors and MuJoCo tasks; Linux (/proc)."""

from __future__ import annotations

import multiprocessing
import signal
import sys
from multiprocessing import forkserver
from pathlib import Path

import pytest
import torch

from beta_rl import PPO, make_env, workers

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")


def _batch(seed: int) -> torch.Tensor:
    """One batch of a 2-worker collector of a fresh PPO's policy: its actions."""
    torch.manual_seed(0)
    algo = PPO(make_env("InvertedPendulum-v5", envs=2), num_workers=2, frames_per_batch=64,
               compile=False)  # fmt: skip
    collector = algo.make_collector(64, seed)
    try:
        return next(iter(collector))["action"].clone()
    finally:
        collector.shutdown()


def test_a_seed_fixes_the_workers_draws_and_the_workers_draw_apart():
    first, again, other = _batch(1), _batch(1), _batch(2)
    assert first.shape[0] == 2  # [workers, copies, time, ...]
    assert torch.equal(first, again)
    assert not torch.equal(first, other)
    # Forks of one server start from one generator state: each is seeded with its own seed.
    assert not torch.equal(first[0], first[1])


def test_the_workers_are_forks_of_a_server_with_one_thread_and_the_stop_signals_ignored():
    before = {s: signal.getsignal(s) for s in workers.worker_signals()}
    assert workers.start_server()
    assert multiprocessing.get_start_method() == "forkserver"
    pid = forkserver._forkserver._forkserver_pid
    environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    assert b"OMP_NUM_THREADS=1" in environ
    ignored = int(Path(f"/proc/{pid}/status").read_text().split("SigIgn:")[1].split()[0], 16)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2):
        assert ignored & (1 << (sig - 1)), sig.name
    assert workers.start_server()  # idempotent: the same server
    assert forkserver._forkserver._forkserver_pid == pid
    # This process's own dispositions are back as they were.
    assert {s: signal.getsignal(s) for s in workers.worker_signals()} == before
