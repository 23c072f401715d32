"""ACER training throughput: today's per-segment update (``ACERLoss`` + the trainer's ``update``,
line for line) against :class:`~beta_rl.objectives.acer_fast.ACERFastUpdate`, side by side in
one process, on the same replay batches (issue 19, item 3).

For each task (InvertedDoublePendulum-v5 and the ATV task by default, both ``dist=beta``,
``replay_ratio=4``, the ACER defaults: 8 copies, 50-step segments, one segment per update) the
networks are built as the trainer builds them (``beta_rl.trainers.acer.build``/``make_loss``,
the same seed for each path), segments are collected with the policy, and then:

* **updates/s**: the trainer's update schedule (each on-policy segment, then Poisson(r) replay
  segments) is replayed with each path on the same batches, in alternating rounds (the other
  jobs on the machine load both alike); the ratio is per round;
* **env steps/s**: a collect + update loop as the trainer's (an in-process collector of the 8
  copies, the replay buffer, the updates, the observation statistics), for each path in turn.

    python benchmarks/acer_throughput.py                         # IDP and ATV, beta, r = 4
    python benchmarks/acer_throughput.py --tasks inverted_double_pendulum --dists beta gaussian
    python benchmarks/acer_throughput.py --profile               # cProfile top entries per path
    python benchmarks/acer_throughput.py --compile               # also the torch.compile path
    python benchmarks/acer_throughput.py --cli --ratios 4 --workers 1   # whole beta-rl runs
    python benchmarks/acer_throughput.py --cli --ratios 4 --learners 1 2  # algo.learners 1 vs 2

The default run ends with whole ``beta-rl`` runs of IDP at r = 4 with ``algo.learners`` 1 and 2
(``--learner-frames``, 0: none; each in a child process, alternating, ``--learner-rounds``):
end-to-end env steps/s and updates/s over all learners.

The learner runs with ``torch.set_num_threads(1)``, as the trainer does.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import platform
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def compose_config(*overrides: str):
    """The config ``beta-rl`` builds for these overrides."""
    from hydra import compose, initialize_config_module

    with initialize_config_module("beta_rl.conf", version_base=None):
        return compose("config", overrides=list(overrides))


class Learner:
    """One path's networks, loss, optimizer and update, built as the ACER trainer builds them."""

    def __init__(self, cfg, spec_env, path: str, seed: int) -> None:
        from torch import nn
        from torchrl.objectives import SoftUpdate

        from beta_rl.objectives.acer_fast import ACERFastUpdate
        from beta_rl.trainers.acer import build, make_loss

        algo = cfg.algo
        torch.manual_seed(seed)
        actor, value, advantage, norm = build(
            cfg, spec_env.observation_spec, spec_env.action_spec_unbatched
        )
        loss = make_loss(cfg, actor, value, advantage)
        average = SoftUpdate(loss, eps=float(algo.average_decay))
        actor_params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
        critic_params = [
            p
            for params in (loss.value_network_params, loss.advantage_network_params)
            for p in params.values(True, True)
            if p.requires_grad
        ]
        optim = torch.optim.Adam(actor_params + critic_params, lr=float(algo.lr))
        max_grad_norm = float(algo.max_grad_norm)
        logged = [k for k in loss.out_keys if k != "loss_objective"]
        self.actor, self.norm, self.loss, self.path = actor, norm, loss, path

        def reference(batch) -> dict[str, float]:  # beta_rl/trainers/acer.py's update
            out = loss(batch)
            optim.zero_grad(set_to_none=True)
            (out["loss_objective"] + out["loss_critic"]).backward()
            actor_norm = nn.utils.clip_grad_norm_(actor_params, max_grad_norm)
            critic_norm = nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
            for v in (out["loss_objective"], out["loss_critic"], actor_norm, critic_norm):
                if not torch.isfinite(v):  # the trainer's ensure_finite
                    raise FloatingPointError("not finite")
            optim.step()
            average.step()
            loss.sync_average_buffers()
            return {
                **{k: out[k].item() for k in logged},
                "grad_norm_actor": actor_norm.item(),
                "grad_norm_critic": critic_norm.item(),
            }

        if path == "reference":
            self.update = reference
        else:
            self.update = ACERFastUpdate(
                loss,
                optim,
                average_decay=float(algo.average_decay),
                max_grad_norm=max_grad_norm,
                compile=path == "compiled",
            )


def collect(env, actor, batches: int) -> list:
    """``batches`` rollouts of 50 steps of every copy: ``[copies, 50]`` segment batches."""
    out = []
    with torch.no_grad():
        for _ in range(batches):
            out.append(env.rollout(50, actor, break_when_any_done=False))
    return out


def schedule(data: list, ratio: float, seed: int) -> list:
    """The trainer's order of updates over collected batches: each on-policy segment, then
    Poisson(ratio) segments drawn from everything collected so far."""
    import torch as t

    g = t.Generator().manual_seed(seed)
    seen, batches = [], []
    for batch in data:
        seen.append(batch)
        pool = t.cat(seen, 0)
        for i in range(batch.shape[0]):
            batches.append(batch[i : i + 1])
            count = int(t.poisson(t.tensor(float(ratio)), generator=g).item())
            for j in t.randint(pool.shape[0], (count,), generator=g).tolist():
                batches.append(pool[j : j + 1])
    return batches


def updates_per_second(learners: list, batches: list, rounds: int) -> dict:
    """Replay ``batches`` with each learner in turn, ``rounds`` times; rates per round."""
    rates = {lr.path: [] for lr in learners}
    for _ in range(rounds):
        for lr in learners:
            start = time.perf_counter()
            for b in batches:
                lr.update(b)
            rates[lr.path].append(len(batches) / (time.perf_counter() - start))
    return rates


def env_steps_per_second(cfg, learner, iterations: int, ratio: float, seed: int) -> tuple:
    """The trainer's loop (collect 8 × 50 steps, store, update, replay, statistics) for
    ``iterations`` batches with one learner; (env steps/s, updates/s) over the loop."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from beta_rl.trainers.acer import update_observation_statistics
    from beta_rl.trainers.common import make_collector

    algo = cfg.algo
    n_envs, seg = int(algo.envs_per_worker), int(algo.segment_length)
    collector = make_collector(
        cfg.env,
        learner.actor,
        workers=1,
        envs_per_worker=n_envs,
        frames_per_batch=n_envs * seg,
        total_frames=(iterations + 1) * n_envs * seg,
        seed=seed,
    )
    buffer = ReplayBuffer(storage=LazyTensorStorage(2000), batch_size=1)
    keys = learner.loss.in_keys
    torch.manual_seed(seed)
    counts = torch.Generator().manual_seed(seed)  # the same replay counts for every path
    frames = updates = 0
    start = None
    try:
        for i, batch in enumerate(collector):
            if i == 1:  # the first batch warms up (env start, first calls)
                start, frames, updates = time.perf_counter(), 0, 0
            batch = batch.reshape(-1, batch.shape[-1])
            frames += batch.numel()
            data = batch.select(*keys)
            buffer.extend(data)
            for chunk in data.split(1, 0):
                learner.update(chunk)
                updates += 1
                for _ in range(int(torch.poisson(torch.tensor(ratio), counts).item())):
                    learner.update(buffer.sample())
                    updates += 1
            update_observation_statistics(learner.norm, learner.loss, data["observation"])
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    elapsed = time.perf_counter() - start
    return frames / elapsed, updates / elapsed


def profile(learner, batches: list, top: int) -> str:
    """cProfile's ``top`` entries by own time over ``batches``."""
    prof = cProfile.Profile()
    prof.enable()
    for b in batches:
        learner.update(b)
    prof.disable()
    text = io.StringIO()
    pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(top)
    lines = text.getvalue().splitlines()
    keep = [ln for ln in lines if ln.strip()]
    head = next(i for i, ln in enumerate(keep) if ln.strip().startswith("ncalls"))
    return "\n".join([keep[0].strip(), *keep[head:]])


def side_by_side(args) -> None:
    from beta_rl.envs import make_env

    paths = ["reference", "fast"] + (["compiled"] if args.compile else [])
    for task in args.tasks:
        for dist in args.dists:
            cfg = compose_config(
                "algo=acer", f"env={task}", f"dist={dist}", f"replay_ratio={args.ratio}"
            )
            env = make_env(cfg.env, num_envs=int(cfg.algo.envs_per_worker), seed=args.seed)
            learners = [Learner(cfg, env, path, args.seed) for path in paths]
            data = collect(env, learners[0].actor, args.batches)
            batches = schedule(data, args.ratio, args.seed)[: args.updates]
            print(
                f"\n== {task}, dist={dist}, replay_ratio={args.ratio}: {len(batches)} updates "
                f"of one {data[0].shape[-1]}-step segment per path and round",
                flush=True,
            )
            for lr in learners:  # warm-up (and the compile, timed)
                start = time.perf_counter()
                for b in batches[:5]:
                    lr.update(b)
                print(f"  warm-up, 5 updates, {lr.path}: {time.perf_counter() - start:.2f} s")
            if args.profile:
                for lr in learners:
                    print(
                        f"\n-- cProfile, {lr.path}, {len(batches)} updates\n"
                        + profile(lr, batches, args.top),
                        flush=True,
                    )
            rates = updates_per_second(learners, batches, args.rounds)
            ref = rates["reference"]
            for path in paths:
                r = rates[path]
                ratios = [a / b for a, b in zip(r, ref, strict=True)]
                print(
                    f"  updates/s {path:>9}: median {statistics.median(r):7.1f} "
                    f"(rounds: {', '.join(f'{x:.1f}' for x in r)})"
                    + (
                        ""
                        if path == "reference"
                        else f"; ratio to reference: median {statistics.median(ratios):.2f} "
                        f"(rounds: {', '.join(f'{x:.2f}' for x in ratios)})"
                    ),
                    flush=True,
                )
            if args.env_iterations > 0:
                loop = {}
                for _ in range(args.env_rounds):
                    for lr in learners:
                        loop.setdefault(lr.path, []).append(
                            env_steps_per_second(
                                cfg, lr, args.env_iterations, args.ratio, args.seed + 7
                            )
                        )
                for path in paths:
                    steps = [s for s, _ in loop[path]]
                    ups = [u for _, u in loop[path]]
                    ratio = statistics.median(steps) / statistics.median(
                        [s for s, _ in loop["reference"]]
                    )
                    print(
                        f"  collect+update loop {path:>9}: env steps/s median "
                        f"{statistics.median(steps):7.0f} (rounds: "
                        f"{', '.join(f'{x:.0f}' for x in steps)}), updates/s "
                        f"{statistics.median(ups):6.1f}"
                        + ("" if path == "reference" else f"; steps/s ratio {ratio:.2f}"),
                        flush=True,
                    )
            env.close()


def main() -> None:
    if "--cli" in sys.argv[1:]:
        main_cli([a for a in sys.argv[1:] if a != "--cli"])
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["inverted_double_pendulum", "atv"])
    parser.add_argument("--dists", nargs="+", default=["beta"])
    parser.add_argument("--ratio", type=float, default=4.0)
    parser.add_argument("--batches", type=int, default=2, help="collected 8 x 50 batches")
    parser.add_argument("--updates", type=int, default=80, help="updates per path and round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--env-iterations", type=int, default=3, help="0: no collect loop")
    parser.add_argument("--env-rounds", type=int, default=2)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--top", type=int, default=15)
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cli", action="store_true", help="the whole-run benchmark instead")
    parser.add_argument("--learner-frames", type=int, default=16000)
    parser.add_argument("--learner-rounds", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__}, torch threads {torch.get_num_threads()}, "
        f"load average {', '.join(f'{x:.2f}' for x in load)}; {time.strftime('%Y-%m-%d %H:%M')}"
    )
    side_by_side(args)
    if args.learner_frames > 0:
        learners_side_by_side(
            "inverted_double_pendulum", "beta", args.learner_frames, args.ratio, args.learner_rounds
        )


def learners_side_by_side(env: str, dist: str, frames: int, ratio: float, rounds: int) -> None:
    """Whole runs with ``algo.learners`` 1 (the default collector) and 2, alternating."""
    print(
        f"\n== end to end, beta-rl runs: {env}, dist={dist}, replay_ratio={ratio}, {frames} frames"
    )
    rates: dict[int, list] = {1: [], 2: []}
    for _ in range(rounds):
        for n in (1, 2):
            rates[n].append(run_cli(env, dist, frames, ratio, None, learners=n))
    for n in (1, 2):
        steps = [r["steps_per_s"] for r in rates[n]]
        ups = [r["updates_per_s"] for r in rates[n]]
        ratio_text = ""
        if n == 2:
            ratios = [
                a["steps_per_s"] / b["steps_per_s"] for a, b in zip(rates[2], rates[1], strict=True)
            ]
            ratio_text = f"; ratio to learners=1 per round: {', '.join(f'{x:.2f}' for x in ratios)}"
        print(
            f"  learners={n}: env steps/s {', '.join(f'{x:.0f}' for x in steps)}; updates/s "
            f"{', '.join(f'{x:.1f}' for x in ups)}{ratio_text}",
            flush=True,
        )


def run_cli(
    env: str, dist: str, frames: int, ratio: float, workers: int | None, learners: int = 1
) -> dict[str, float]:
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
                *([f"algo.num_workers={workers}"] if workers is not None else []),
                f"algo.learners={learners}",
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
        # learners > 1 learn in their own processes: the loop's update time is ~0 there
        "updates_per_update_s": updates / update_time if update_time > 1e-3 else float("nan"),
        "whole_run_steps_per_s": done / wall,
        "updates": updates,
    }


def main_cli(argv: list[str]) -> None:
    """The whole-run benchmark (``--cli``): one ``beta-rl`` child process per configuration."""
    parser = argparse.ArgumentParser(
        description="ACER whole-run throughput (beta-rl child processes)"
    )
    parser.add_argument("--env", default="inverted_double_pendulum")
    parser.add_argument("--dist", default="beta")
    parser.add_argument("--frames", type=int, default=24000)
    parser.add_argument("--ratios", type=float, nargs="+", default=[0.25, 1.0, 4.0])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--learners", type=int, nargs="+", default=[1])
    args = parser.parse_args(argv)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__}; env={args.env} dist={args.dist} frames={args.frames}"
    )
    print(
        f"{'learners':>8} {'workers':>7} {'ratio':>5} | {'env steps/s':>11} {'updates/s':>9} "
        f"{'updates/s (update time only)':>28} {'whole-run steps/s':>17} {'updates':>7}"
    )
    for learners in args.learners:
        for workers in args.workers if learners == 1 else [1]:
            for ratio in args.ratios:
                r = run_cli(args.env, args.dist, args.frames, ratio, workers, learners)
                print(
                    f"{learners:>8} {workers:>7} {ratio:>5g} | {r['steps_per_s']:>11,.0f} {r['updates_per_s']:>9,.1f} "
                    f"{r['updates_per_update_s']:>28,.1f} {r['whole_run_steps_per_s']:>17,.0f} "
                    f"{r['updates']:>7,.0f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
