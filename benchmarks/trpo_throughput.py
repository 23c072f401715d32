"""TRPO training throughput: beta-rl against sb3-contrib's TRPO on the same task and settings.

Runs, one after the other in this process's machine: the raw single-process step rate of the task
with random actions; sb3-contrib TRPO (one env, ``n_steps`` = frames per batch); beta-rl TRPO
(its collector workers). Same frames per batch, 64-64 tanh networks, critic epochs and minibatch,
γ, λ, max KL, CG and line-search settings, and the same number of frames; beta-rl runs in a child
process, as a user would run it. sb3-contrib's rate is timed around ``learn`` (after its imports
and the model's construction); beta-rl's three rates: over the whole process (Python's start-up,
the imports, the workers' start, both evaluations and the exit), over the training job (the
summary line's seconds: after the imports, the workers' start and evaluations included; the
counterpart of sb3-contrib's figure), and over the training iterations alone.

    python benchmarks/trpo_throughput.py --env inverted_double_pendulum
    python benchmarks/trpo_throughput.py --env humanoid

300,000 frames by default: a training job's fixed costs (starting the workers, the first and the
last evaluation) weigh on a short run and are shared by the frames of a real one (1M).

Needs the ``bench`` extra (``pip install -e ".[bench]"``).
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

import gymnasium as gym
import torch

ROOT = Path(__file__).resolve().parents[1]
ENVS = {
    "inverted_pendulum": ("InvertedPendulum-v5", 5000),
    "inverted_double_pendulum": ("InvertedDoublePendulum-v5", 15000),
    "humanoid": ("Humanoid-v5", 50000),
}


def raw_rate(env_id: str, seconds: float = 5.0) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        n += 1
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - start)


def sb3_rate(env_id: str, frames: int, frames_per_batch: int) -> float:
    from sb3_contrib import TRPO

    model = TRPO(
        "MlpPolicy",
        gym.make(env_id),
        n_steps=frames_per_batch,
        batch_size=256,
        n_critic_updates=5,
        gamma=0.995,
        gae_lambda=0.97,
        target_kl=0.01,
        cg_max_steps=10,
        cg_damping=0.1,
        line_search_max_iter=10,
        learning_rate=1e-3,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
        seed=0,
        device="cpu",
        verbose=0,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=frames)
    return model.num_timesteps / (time.perf_counter() - start)


def beta_rl_rate(env: str, frames: int, dist: str, workers: str) -> tuple[float, float, float]:
    """Run ``beta-rl`` in a fresh process (as a user would) and read its metrics.

    Returns frames/s over the process's wall time, over the training job's time (the summary
    line's seconds: from the logger's creation, so after Python's start and the imports, to the
    end of the last evaluation; the counterpart of timing sb3-contrib's ``learn``, which this
    script does), and over the training iterations alone."""
    from beta_rl.loggers import read_metrics

    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        result = subprocess.run(
            [
                sys.executable,
                str(ROOT / "cli.py"),
                "algo=trpo",
                f"env={env}",
                f"dist={dist}",
                f"total_frames={frames}",
                "logger=none",
                f"algo.num_workers={workers}",
                f"eval.interval_frames={10 * frames}",
                "eval.episodes=1",
                f"hydra.run.dir={run_dir}",
            ],
            check=True,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - start
        series = read_metrics(run_dir)
    summary = [line for line in result.stdout.splitlines() if line.startswith("beta-rl: done")]
    job = float(summary[-1].split(" | ")[3].removesuffix(" s"))
    done = series["train/frames"][-1][1]
    loop = sum(v for _, v in series["time/collect_s"]) + sum(v for _, v in series["time/update_s"])
    return done / wall, done / job, done / loop


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", choices=sorted(ENVS), default="inverted_double_pendulum")
    parser.add_argument(
        "--frames", type=int, default=None, help="default: 300,000, at least 4 batches"
    )
    parser.add_argument("--dist", default="gaussian")
    parser.add_argument("--workers", default="auto")
    args = parser.parse_args()
    env_id, fpb = ENVS[args.env]
    frames = args.frames or max(300_000, 4 * fpb)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
    )
    print(f"task {env_id}, {frames} frames, {fpb} frames per batch, dist={args.dist}")
    raw = raw_rate(env_id)
    print(f"raw gymnasium step rate (1 process, random actions): {raw:,.0f} steps/s")
    sb3 = sb3_rate(env_id, frames, fpb)
    print(f"sb3-contrib TRPO: {sb3:,.0f} steps/s (overhead {raw / sb3:.1f}x the raw rate)")
    ours_total, ours_job, ours_loop = beta_rl_rate(args.env, frames, args.dist, args.workers)
    print(
        f"beta-rl TRPO: {ours_total:,.0f} steps/s for the whole process, {ours_job:,.0f} for the "
        f"training job (after the imports, as sb3-contrib's learn), {ours_loop:,.0f} in the "
        "training iterations"
    )
    print(
        f"ratio beta-rl / sb3-contrib: process {ours_total / sb3:.2f}x, job {ours_job / sb3:.2f}x, "
        f"iterations {ours_loop / sb3:.2f}x"
    )


if __name__ == "__main__":
    main()
