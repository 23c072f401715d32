"""Collector workers started by ``spawn`` against forks of a preloaded server (``forkserver``,
``beta_rl.workers``), side by side in one run: each way in a fresh process, rounds alternating.

Per way: the seconds from the process's start to the learner being built, the collector's start
(its two workers), each batch of PPO's collection (InvertedDoublePendulum, 2 × 8 copies, 2,048
frames), ``shutdown()``, and the whole. With the forkserver the server is started first, as a
CLI run does in its preflight, so that its imports overlap the learner's own start.

    python benchmarks/worker_start.py [--rounds 2] [--batches 8] [--env inverted_double_pendulum]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one(way: str, env: str, batches: int) -> dict:
    """In this (fresh) process: start the workers the ``way`` given and time each phase."""
    t0 = time.perf_counter()
    import multiprocessing

    if way == "forkserver":
        from beta_rl import workers

        workers.start_server()
    else:  # as before beta_rl.workers: TorchRL's spawn, no server
        import beta_rl.trainers.common as common

        multiprocessing.set_start_method("spawn", force=True)
        common.start_server = lambda: False
    from hydra import compose, initialize_config_module

    from beta_rl import build

    with initialize_config_module("beta_rl.conf", version_base=None):
        cfg = compose("config", [f"env={env}", "algo=ppo", "dist=gaussian", "logger=none"])
    algo = build.algorithm(cfg)
    out = {"built": time.perf_counter() - t0}
    t = time.perf_counter()
    collector = algo.make_collector(algo.frames_per_batch * batches, 0)
    out["start"] = time.perf_counter() - t
    it, times = iter(collector), []
    for _ in range(batches):
        t = time.perf_counter()
        next(it)
        times.append(time.perf_counter() - t)
    out["batch"] = statistics.median(times)
    t = time.perf_counter()
    collector.shutdown()
    out["shutdown"] = time.perf_counter() - t
    out["total"] = time.perf_counter() - t0
    assert multiprocessing.get_start_method() == way
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--env", default="inverted_double_pendulum")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.env, args.batches)))
        return
    load = os.getloadavg()[0]
    print(f"{time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, load {load:.2f}, {args.env}")
    ways = ["spawn", "forkserver"]
    results: dict[str, list[dict]] = {w: [] for w in ways}
    for r in range(args.rounds):
        for way in ways if r % 2 == 0 else ways[::-1]:
            cmd = [sys.executable, __file__, "--one", way, "--env", args.env,
                   "--batches", str(args.batches)]  # fmt: skip
            line = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
            results[way].append(json.loads(line.stdout.strip().splitlines()[-1]))
    for way in ways:
        keys = ("built", "start", "batch", "shutdown", "total")
        cells = [f"{k} {statistics.median(x[k] for x in results[way]):.3f} s" for k in keys]
        print(f"  {way:>10}: " + ", ".join(cells))


if __name__ == "__main__":
    main()
