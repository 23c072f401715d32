"""ACER training throughput: environment steps/s and gradient updates/s by replay ratio and
number of collector workers, on InvertedDoublePendulum-v5 by default.

Each configuration is one ``beta-rl algo=acer`` run in a child process, as a user would run it,
with the default ACER settings (8 copies of the task per worker, 50-step segments, one segment
per update, Poisson(r) replay updates after each on-policy update) and replay from the first
batch on (``algo.replay_start_frames=0``) so that every batch is measured at its ratio. Rates:
frames and updates over the time of the training iterations (collection + updates), and frames
over the wall time of the whole run (start-up and the final evaluation included).

    python benchmarks/acer_throughput.py                      # r in {0.25, 1, 4} x workers {1, 2}
    python benchmarks/acer_throughput.py --frames 40000 --ratios 4 --workers 2
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def run(env: str, dist: str, frames: int, ratio: float, workers: int) -> dict[str, float]:
    """One ``beta-rl`` run in a fresh process; its rates from ``metrics.csv``."""
    from beta_rl.loggers import read_metrics

    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                str(ROOT / "cli.py"),
                "algo=acer",
                f"env={env}",
                f"dist={dist}",
                f"replay_ratio={ratio}",
                f"total_frames={frames}",
                "algo.replay_start_frames=0",
                f"algo.num_workers={workers}",
                "logger=csv",
                "log_interval_frames=1",  # one row per batch: the loop time is their sum
                f"eval.interval_frames={10 * frames}",
                "eval.episodes=1",
                f"hydra.run.dir={run_dir}",
            ],
            check=True,
            capture_output=True,
        )
        wall = time.perf_counter() - start
        series = read_metrics(run_dir)
    done = series["train/frames"][-1][1]
    updates = series["train/updates"][-1][1]
    loop = sum(v for _, v in series["time/collect_s"]) + sum(v for _, v in series["time/update_s"])
    update_time = sum(v for _, v in series["time/update_s"])
    return {
        "steps_per_s": done / loop,
        "updates_per_s": updates / loop,
        "updates_per_update_s": updates / update_time,
        "whole_run_steps_per_s": done / wall,
        "updates": updates,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="inverted_double_pendulum")
    parser.add_argument("--dist", default="beta")
    parser.add_argument("--frames", type=int, default=24000)
    parser.add_argument("--ratios", type=float, nargs="+", default=[0.25, 1.0, 4.0])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__}; env={args.env} dist={args.dist} frames={args.frames}"
    )
    print(
        f"{'workers':>7} {'ratio':>5} | {'env steps/s':>11} {'updates/s':>9} "
        f"{'updates/s (update time only)':>28} {'whole-run steps/s':>17} {'updates':>7}"
    )
    for workers in args.workers:
        for ratio in args.ratios:
            r = run(args.env, args.dist, args.frames, ratio, workers)
            print(
                f"{workers:>7} {ratio:>5g} | {r['steps_per_s']:>11,.0f} {r['updates_per_s']:>9,.1f} "
                f"{r['updates_per_update_s']:>28,.1f} {r['whole_run_steps_per_s']:>17,.0f} "
                f"{r['updates']:>7,.0f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
