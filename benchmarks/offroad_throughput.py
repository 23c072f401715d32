"""Throughput of the off-road task: the batched TorchRL env against the gymnasium version.

Prints vehicle-steps per second of ``OffRoadEnv`` (``step_and_maybe_reset`` with random actions:
the physics, the rewards, the per-vehicle resets with new procedural maps, and the local-map
extraction) at several batch sizes, and of ``gymnasium.make("beta_rl/OffRoad-v0")`` stepped one
vehicle at a time. Target: at least 200,000 vehicle-steps/s at B = 1024 on 2 CPU cores.

    python benchmarks/offroad_throughput.py [--batch 1024] [--seconds 5]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import gymnasium as gym
import torch

from beta_rl.envs.offroad import GYM_ID, OffRoadEnv


def batched_rate(batch: int, seconds: float, device: str) -> tuple[float, float, float]:
    """(best, median vehicle-steps/s, episodes ended per step) of ``OffRoadEnv`` over about
    ``seconds``, in trials of 30 steps: on a shared machine the best trial shows what the code
    can do, the median what a run gets."""
    env = OffRoadEnv(batch_size=[batch], device=device, seed=0)
    td = env.reset()
    gen = torch.Generator(device=device).manual_seed(0)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    for _ in range(5):  # warm-up
        td["action"] = low + (high - low) * torch.rand(low.shape, generator=gen, device=device)
        _, td = env.step_and_maybe_reset(td)
    steps, ended, trials, start = 0, 0, [], time.perf_counter()
    while time.perf_counter() - start < seconds or len(trials) < 3:
        t0 = time.perf_counter()
        for _ in range(30):
            td["action"] = low + (high - low) * torch.rand(low.shape, generator=gen, device=device)
            out, td = env.step_and_maybe_reset(td)
            ended += int(out["next", "done"].sum())
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        trials.append(30 * batch / (time.perf_counter() - t0))
        steps += 30
    return max(trials), statistics.median(trials), ended / steps


def gym_rate(seconds: float, warmup: float = 1.0) -> float:
    """Steps/s of the one-vehicle gymnasium env with random actions, after ``warmup`` seconds
    of the same (the map bank is built as the first resets draw from it)."""
    env = gym.make(GYM_ID)
    env.reset(seed=0)
    env.action_space.seed(0)
    for timed in (False, True):
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < (seconds if timed else warmup):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
            steps += 1
    return steps / (time.perf_counter() - start)


def make_reset_times(seed: int = 0) -> tuple[float, float]:
    """Seconds of ``gymnasium.make`` + ``reset(seed=seed)`` for a first and a second instance
    (a process's first instance pays for the maps it draws; later ones of the same seed share
    them)."""
    times = []
    envs = []
    for _ in range(2):
        start = time.perf_counter()
        envs.append(gym.make(GYM_ID))
        envs[-1].reset(seed=seed)
        times.append(time.perf_counter() - start)
    return times[0], times[1]


def cpu_times() -> tuple[float, float]:
    """(steal, total) jiffies of all CPUs from /proc/stat (Linux; zeros elsewhere)."""
    try:
        with open("/proc/stat") as stat:
            fields = [float(v) for v in stat.readline().split()[1:]]
    except OSError:
        return 0.0, 0.0
    return fields[7], sum(fields[:8])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024, 4096])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    print(
        f"# {platform.node()} · {os.cpu_count()} CPU cores · torch {torch.__version__} · "
        f"{torch.get_num_threads()} threads · device {args.device}"
    )
    steal0, total0 = cpu_times()
    first, second = make_reset_times(seed=12345)
    print(
        f"gymnasium.make({GYM_ID!r}) + reset(seed): first instance {1e3 * first:,.0f} ms, "
        f"second {1e3 * second:,.0f} ms"
    )
    one = gym_rate(args.seconds)
    print(f"gymnasium {GYM_ID}, one vehicle at a time: {one:,.0f} steps/s")
    for b in args.batch:
        best, median, ended = batched_rate(b, args.seconds, args.device)
        print(
            f"OffRoadEnv B={b:>5}: best {best:>10,.0f}, median {median:>10,.0f} vehicle-steps/s "
            f"({median / one:5.1f}× gymnasium; {ended:.1f} episodes reset per step)"
        )
    steal1, total1 = cpu_times()
    if total1 > total0:
        # On a shared VM the hypervisor can take a large share of the cores ("steal").
        print(
            f"CPU time stolen by the hypervisor during the run: {100 * (steal1 - steal0) / (total1 - total0):.0f}%"
        )


if __name__ == "__main__":
    main()
