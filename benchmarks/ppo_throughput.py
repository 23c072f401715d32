"""PPO training throughput: beta-rl against Stable-Baselines3's PPO on the same task and settings.

Both run as whole jobs in fresh processes, side by side in one run of this script: rounds
alternate which one goes first, so that a change in the machine's load falls on both. The same
settings on both sides: 2,048 frames a batch, 10 epochs of 64-sample minibatches, 64-64 tanh
policy and value networks, lr 3e-4, γ 0.99, GAE λ 0.95, clip 0.2, value coefficient 0.5, no
entropy bonus, gradient norm 0.5, one intra-op thread (beta-rl's PPO sets it; SB3 is given it),
and the same number of frames. SB3's figure is timed around ``learn`` (after its imports and the
model's construction); beta-rl's over the training job (the summary line's seconds: after the
imports; the collector's start, the first compile, checkpoints and the first and last
evaluation, one episode each, included). Each side's whole-process rate (Python's start and the
imports included) is printed too, and its rate per CPU second of the whole process (user +
system time of it and the processes it waited for, such as inductor's compile workers): on a
shared machine the wall-clock rates move with the load of other work, the CPU-time ones much
less.

    python benchmarks/ppo_throughput.py --env inverted_double_pendulum
    python benchmarks/ppo_throughput.py --env humanoid --rounds 2
    python benchmarks/ppo_throughput.py --env humanoid --steps   # the minibatch step alone

``--steps`` times one minibatch step (loss, gradient, norm clipping, Adam) on a collected
batch, in this process, per CPU second, rounds alternating: ``ClipPPOLoss`` called on TensorDict
minibatches with ``backward`` (the update before the plain-tensor step), the plain-tensor step
eager, and compiled.

Needs stable-baselines3 (``pip install stable-baselines3``).
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
ENVS = {
    "inverted_pendulum": "InvertedPendulum-v5",
    "inverted_double_pendulum": "InvertedDoublePendulum-v5",
    "humanoid": "Humanoid-v5",
    "hopper": "Hopper-v5",
    "halfcheetah": "HalfCheetah-v5",
}

# SB3's PPO with the numbers of conf/algo/ppo.yaml; timed around learn(), printed as "sb3 <s>".
SB3_JOB = """
import sys, time, gymnasium as gym, torch
from stable_baselines3 import PPO
torch.set_num_threads(1)
env_id, frames, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
model = PPO(
    "MlpPolicy", gym.make(env_id), n_steps=2048, batch_size=64, n_epochs=10, learning_rate=3e-4,
    gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
    policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
    device="cpu", seed=seed, verbose=0,
)
start = time.perf_counter()
model.learn(total_timesteps=frames)
print("sb3", model.num_timesteps, time.perf_counter() - start)
"""


def _timed(command: list[str]) -> tuple[str, float, float]:
    """Run ``command``: its stdout, wall seconds and CPU seconds (user + system, with the
    processes it waited for)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    result = subprocess.run(command, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return result.stdout, wall, cpu


def sb3_run(env_id: str, frames: int, seed: int) -> tuple[float, float, float]:
    """SB3's PPO in a fresh process: frames/s over ``learn``, over the whole process and per
    CPU second of the process."""
    out, wall, cpu = _timed([sys.executable, "-c", SB3_JOB, env_id, str(frames), str(seed)])
    _, done, seconds = out.split()[-3:]
    return int(done) / float(seconds), int(done) / wall, int(done) / cpu


def beta_rl_run(
    env: str, frames: int, dist: str, seed: int, extra: list[str]
) -> tuple[float, float, float]:
    """``beta-rl algo=ppo`` in a fresh process, as a user runs it: frames/s over the training job
    (the summary line's seconds), over the whole process and per CPU second of the process."""
    with tempfile.TemporaryDirectory() as run_dir:
        out, wall, cpu = _timed(
            [
                sys.executable,
                str(ROOT / "cli.py"),
                "algo=ppo",
                f"env={env}",
                f"dist={dist}",
                f"seed={seed}",
                f"total_frames={frames}",
                "logger=none",
                f"eval.interval_frames={10 * frames}",  # the first and the last evaluation
                "eval.episodes=1",
                f"hydra.run.dir={run_dir}",
                *extra,
            ]
        )
    summary = [line for line in out.splitlines() if line.startswith("beta-rl: done")]
    parts = summary[-1].split(" | ")
    done = int(parts[2].split()[0])
    job = float(parts[3].removesuffix(" s"))
    return done / job, done / wall, done / cpu


def step_rates(env: str, dist: str, rounds: int, steps: int = 320) -> None:
    """Print the minibatch step's CPU milliseconds, three ways (see the module docstring)."""
    sys.path.insert(0, str(ROOT))
    from hydra import compose, initialize_config_module

    from beta_rl import build
    from beta_rl.trainers.ppo import MinibatchStep

    torch.set_num_threads(1)
    with initialize_config_module("beta_rl.conf", version_base=None):
        cfg = compose("config", [f"env={env}", "algo=ppo", f"dist={dist}", "logger=none"])
    algo = build.algorithm(cfg)
    collector = algo.make_collector(algo.frames_per_batch, 0)
    batch = next(iter(collector))
    collector.shutdown()
    batch = batch.reshape(-1, batch.shape[-1])
    with torch.no_grad():
        algo.gae(batch)
    flat = batch.reshape(-1)
    eager = MinibatchStep(algo.loss, max_grad_norm=0.5, compile=False)
    compiled = algo.step
    data = compiled.tensors(flat)
    n, size = flat.numel(), 64

    def reference(index: torch.Tensor) -> None:
        out = algo.loss(flat[index])
        algo.optim.zero_grad(set_to_none=True)
        (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
        torch.nn.utils.clip_grad_norm_(compiled.params, 0.5)
        algo.optim.step()

    def plain(step: MinibatchStep):
        def run(index: torch.Tensor) -> None:
            grads, _ = step(MinibatchStep.rows(data, index))
            for p, g in zip(step.params, grads, strict=True):
                p.grad = g
            algo.optim.step()

        return run

    ways = {"ClipPPOLoss on TensorDicts": reference, "plain eager": plain(eager)}
    start = time.perf_counter()
    plain(compiled)(torch.arange(size))
    print(f"first compiled step (compiles): {time.perf_counter() - start:.1f} s wall")
    ways["plain compiled"] = plain(compiled)
    for r in range(rounds):
        line = []
        for name, run in ways.items() if r % 2 == 0 else reversed(ways.items()):
            start = time.process_time()
            for i in range(steps):
                run(torch.randperm(n)[:size] if i % 32 == 0 else torch.arange(size) + i % 32)
            line.append(f"{name} {(time.process_time() - start) / steps * 1e3:.2f} ms")
        print(f"round {r + 1}, CPU time per minibatch step: " + ", ".join(line), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", choices=sorted(ENVS), default="inverted_double_pendulum")
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--dist", default="gaussian", help="beta-rl's policy (SB3's: gaussian)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", action="store_true", help="time the minibatch step alone")
    parser.add_argument(
        "overrides", nargs="*", help="more beta-rl overrides, e.g. algo.compile=false"
    )
    args = parser.parse_args()
    env_id = ENVS[args.env]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    if args.steps:
        print(f"task {env_id}, dist={args.dist}")
        step_rates(args.env, args.dist, args.rounds)
        return
    print(f"task {env_id}, {args.frames} frames, dist={args.dist} {' '.join(args.overrides)}")
    ratios, cpu_ratios = [], []
    for r in range(args.rounds):
        runs = {}
        order = ("sb3", "beta-rl") if r % 2 == 0 else ("beta-rl", "sb3")
        for who in order:
            if who == "sb3":
                runs[who] = sb3_run(env_id, args.frames, args.seed)
            else:
                runs[who] = beta_rl_run(args.env, args.frames, args.dist, args.seed, args.overrides)
        (ours_job, ours_proc, ours_cpu), (sb3_job, sb3_proc, sb3_cpu) = runs["beta-rl"], runs["sb3"]
        ratios.append(ours_job / sb3_job)
        cpu_ratios.append(ours_cpu / sb3_cpu)
        print(
            f"round {r + 1} ({' then '.join(order)}), load {os.getloadavg()[0]:.1f}: "
            f"beta-rl {ours_job:,.0f} frames/s (process {ours_proc:,.0f}, per CPU s "
            f"{ours_cpu:,.0f}), SB3 {sb3_job:,.0f} frames/s (process {sb3_proc:,.0f}, per CPU s "
            f"{sb3_cpu:,.0f}); ratio job {ours_job / sb3_job:.2f}x, process "
            f"{ours_proc / sb3_proc:.2f}x, CPU time {ours_cpu / sb3_cpu:.2f}x",
            flush=True,
        )
    print(
        f"ratio beta-rl / SB3, median of {args.rounds} rounds: training job "
        f"{statistics.median(ratios):.2f}x, CPU time {statistics.median(cpu_ratios):.2f}x"
    )


if __name__ == "__main__":
    main()
