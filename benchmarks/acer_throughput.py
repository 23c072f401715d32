"""ACER training throughput: this checkout's update (``ACERLoss`` + ``ACERUpdate``, eager and
``algo.compile=true``) against the update of an earlier commit (default ``926f96b``, before the
per-segment update was made fast: its ``ACERLoss`` + its trainer's update), side by side in one
run.

The earlier commit is checked out with ``git archive`` into a temporary directory, and each path
runs in a worker process of its own that imports ``beta_rl`` from its checkout (this file's
``--worker`` mode). Each worker builds the networks as its trainer does (``trainers/acer.py``'s
``build``/``make_loss``, the same seed), collects segments of the task with its policy and
replays the trainer's schedule (each on-policy segment, then Poisson(r) segments from replay).
The parent asks the workers for a round each in turn, so the other jobs on the machine load every
path alike; the ratios are per round. The earlier commit's update is the closure inside its
``trainers/acer.py::_train`` (not importable), restated here line for line: ``loss(batch)``,
backward, ``clip_grad_norm_`` of the actor and the critics, the finiteness check, Adam,
``SoftUpdate``, ``sync_average_buffers``.

    python benchmarks/acer_throughput.py                    # IDP, beta, r = 4; learners 1 vs 2
    python benchmarks/acer_throughput.py --tasks inverted_double_pendulum atv --dists beta gaussian
    python benchmarks/acer_throughput.py --profile          # cProfile's top entries per path
    python benchmarks/acer_throughput.py --jobs 40000       # also whole beta-rl jobs, both commits

The default run ends with whole ``beta-rl`` runs of this checkout (IDP at r = 4) with
``algo.learners`` 1 and 2 (``--learner-frames``, 0: none; alternating, ``--learner-rounds``):
end-to-end env steps/s and updates/s over all learners. ``--jobs N`` adds whole jobs of N frames
at one learner with each commit's ``cli.py``, alternating, timed as a whole (wall clock).

Every process runs torch with one intra-op thread, as the trainer does.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import platform
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "926f96b"


# -- a worker: one path, in its own process ------------------------------------------------------
def compose_config(root: Path, *overrides: str):
    """The config ``beta-rl`` of the checkout ``root`` builds for these overrides."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(root / "conf"), version_base=None):
        return compose("config", overrides=list(overrides))


def baseline_update(cfg, loss):
    """The earlier commit's update (its ``trainers/acer.py::_train.update``), line for line."""
    import torch
    from torch import nn
    from torchrl.objectives import SoftUpdate

    algo = cfg.algo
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

    def update(batch) -> dict[str, float]:
        out = loss(batch)
        optim.zero_grad(set_to_none=True)
        (out["loss_objective"] + out["loss_critic"]).backward()
        actor_norm = nn.utils.clip_grad_norm_(actor_params, max_grad_norm)
        critic_norm = nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
        for v in (out["loss_objective"], out["loss_critic"], actor_norm, critic_norm):
            if not torch.isfinite(v):  # its ensure_finite
                raise FloatingPointError("not finite")
        optim.step()
        average.step()
        loss.sync_average_buffers()
        return {
            **{k: out[k].item() for k in logged},
            "grad_norm_actor": actor_norm.item(),
            "grad_norm_critic": critic_norm.item(),
        }

    return update


def current_update(cfg, loss, compile: bool):
    """This checkout's update, as its trainer builds it."""
    from beta_rl.trainers.acer import ACERUpdate, AverageUpdate, make_optimizer

    algo = cfg.algo
    return ACERUpdate(
        loss,
        make_optimizer(loss, float(algo.lr)),
        AverageUpdate(loss, eps=float(algo.average_decay)),
        max_grad_norm=float(algo.max_grad_norm),
        compile=compile,
    )


def schedule(data: list, ratio: float, seed: int) -> list:
    """The trainer's order of updates over collected batches: each on-policy segment, then
    Poisson(ratio) segments drawn from everything collected so far."""
    import torch

    g = torch.Generator().manual_seed(seed)
    seen, batches = [], []
    for batch in data:
        seen.append(batch)
        pool = torch.cat(seen, 0)
        for i in range(batch.shape[0]):
            batches.append(batch[i : i + 1])
            count = int(torch.poisson(torch.tensor(float(ratio)), generator=g).item())
            for j in torch.randint(pool.shape[0], (count,), generator=g).tolist():
                batches.append(pool[j : j + 1])
    return batches


def profile(update, batches: list, top: int) -> str:
    """cProfile's ``top`` entries by own time over ``batches``."""
    prof = cProfile.Profile()
    prof.enable()
    for b in batches:
        update(b)
    prof.disable()
    text = io.StringIO()
    pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(top)
    keep = [ln for ln in text.getvalue().splitlines() if ln.strip()]
    head = next(i for i, ln in enumerate(keep) if ln.strip().startswith("ncalls"))
    return "\n".join([keep[0].strip(), *keep[head:]])


def worker(argv: list[str]) -> None:
    """``--worker ROOT PATH TASK DIST RATIO BATCHES UPDATES SEED``: build the path's update on
    its checkout, collect, warm up, then answer ``round`` / ``profile N`` / ``quit`` lines on
    stdin with one JSON line each on stdout."""
    root, path, task, dist = Path(argv[0]), argv[1], argv[2], argv[3]
    ratio, n_batches, n_updates, seed = float(argv[4]), int(argv[5]), int(argv[6]), int(argv[7])
    sys.path.insert(0, str(root))
    import torch

    torch.set_num_threads(1)
    cfg = compose_config(root, "algo=acer", f"env={task}", f"dist={dist}", f"replay_ratio={ratio}")
    if path == "baseline":  # the earlier commit's factories, which take the config
        from beta_rl.envs import make_env
        from beta_rl.trainers.acer import build, make_loss

        env = make_env(cfg.env, num_envs=int(cfg.algo.envs_per_worker), seed=seed)
        torch.manual_seed(seed)
        actor, value, advantage, _ = build(cfg, env.observation_spec, env.action_spec_unbatched)
        loss = make_loss(cfg, actor, value, advantage)
    else:  # this checkout's: the config through the factory layer
        from beta_rl import build as factory

        env = factory.env_factory(cfg)(seed=seed)
        torch.manual_seed(seed)
        acer = factory.algorithm(cfg)
        actor, loss = acer.actor, acer.loss
    if path == "baseline":
        update = baseline_update(cfg, loss)
    else:
        update = current_update(cfg, loss, compile=path == "compiled")
    with torch.no_grad():
        data = [
            env.rollout(50, actor, break_when_any_done=False).select(*loss.in_keys)
            for _ in range(n_batches)
        ]
    env.close()
    batches = schedule(data, ratio, seed)[:n_updates]
    start = time.perf_counter()
    for b in batches[:5]:  # warm-up (and the compile)
        update(b)
    reply = {"warmup_s": time.perf_counter() - start, "updates": len(batches)}
    if path == "compiled":
        reply["compiled"] = bool(update.compiled)
    print(json.dumps(reply), flush=True)
    for line in sys.stdin:
        command = line.split()
        if command[0] == "round":
            start = time.perf_counter()
            for b in batches:
                update(b)
            print(json.dumps({"rate": len(batches) / (time.perf_counter() - start)}), flush=True)
        elif command[0] == "profile":
            print(json.dumps({"text": profile(update, batches, int(command[1]))}), flush=True)
        else:
            return


# -- the parent: side by side ------------------------------------------------------------------
class Worker:
    """A ``--worker`` process and its line protocol."""

    def __init__(self, root: Path, path: str, task: str, dist: str, args) -> None:
        self.path = path
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ""}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(root), path, task]
        cmd += [dist, str(args.ratio), str(args.batches), str(args.updates), str(args.seed)]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=root
        )
        self.ready = self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the {self.path} worker ended (exit code {self.proc.wait()})")
        return json.loads(line)

    def ask(self, command: str) -> dict:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.close()
            self.proc.wait(timeout=60)


def checkout(commit: str, into: Path) -> Path:
    """``commit``'s ``beta_rl``, ``conf`` and ``cli.py`` under ``into`` (``git archive``)."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", commit, "beta_rl", "conf", "cli.py"],
        check=True,
        capture_output=True,
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def side_by_side(args, baseline_root: Path) -> None:
    paths = ["baseline", "eager", "compiled"]
    for task in args.tasks:
        for dist in args.dists:
            workers = []
            try:
                for path in paths:
                    root = baseline_root if path == "baseline" else ROOT
                    workers.append(Worker(root, path, task, dist, args))
                first = workers[0].ready
                print(
                    f"\n== {task}, dist={dist}, replay_ratio={args.ratio}: {first['updates']} "
                    f"updates of one 50-step segment per path and round; baseline = "
                    f"{args.baseline}",
                    flush=True,
                )
                for w in workers:
                    note = (
                        "" if "compiled" not in w.ready else f" (compiled: {w.ready['compiled']})"
                    )
                    print(f"  warm-up, 5 updates, {w.path}: {w.ready['warmup_s']:.2f} s{note}")
                if args.profile:
                    for w in workers:
                        text = w.ask(f"profile {args.top}")["text"]
                        print(f"\n-- cProfile, {w.path}\n{text}", flush=True)
                rates: dict[str, list[float]] = {p: [] for p in paths}
                for _ in range(args.rounds):
                    for w in workers:
                        rates[w.path].append(w.ask("round")["rate"])
                for path in paths:
                    r = rates[path]
                    text = f"  updates/s {path:>9}: median {statistics.median(r):7.1f} (rounds: "
                    text += ", ".join(f"{x:.1f}" for x in r) + ")"
                    if path != "baseline":
                        ratios = [a / b for a, b in zip(r, rates["baseline"], strict=True)]
                        text += f"; ratio to baseline: median {statistics.median(ratios):.2f} "
                        text += "(rounds: " + ", ".join(f"{x:.2f}" for x in ratios) + ")"
                    print(text, flush=True)
            finally:
                for w in workers:
                    w.close()


def run_cli(root: Path, env: str, dist: str, frames: int, ratio: float, learners: int = 1):
    """One ``beta-rl`` job of the checkout ``root`` in a fresh process; its rates."""
    sys.path.insert(0, str(ROOT))
    from beta_rl.loggers import read_metrics

    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                str(root / "cli.py"),
                # the checkout's own conf/ (an editable install's `conf` would win otherwise)
                f"--config-path={root / 'conf'}",
                "algo=acer",
                f"env={env}",
                f"dist={dist}",
                f"replay_ratio={ratio}",
                f"total_frames={frames}",
                "algo.replay_start_frames=0",
                *([f"algo.learners={learners}"] if learners > 1 else []),
                "logger=csv",
                "log_interval_frames=1",  # one row per batch: the loop time is their sum
                f"eval.interval_frames={10 * frames}",
                "eval.episodes=1",
                f"hydra.run.dir={run_dir}",
            ],
            check=True,
            capture_output=True,
            cwd=root,
            env={**os.environ, "PYTHONPATH": str(root)},
        )
        wall = time.perf_counter() - start
        series = read_metrics(run_dir)
    done = series["train/frames"][-1][1]
    updates = series["train/updates"][-1][1]
    loop = sum(v for _, v in series["time/collect_s"]) + sum(v for _, v in series["time/update_s"])
    return {
        "steps_per_s": done / loop,
        "updates_per_s": updates / loop,
        "wall_s": wall,
        "updates": updates,
    }


def learners_side_by_side(env: str, dist: str, frames: int, ratio: float, rounds: int) -> None:
    """Whole runs of this checkout with ``algo.learners`` 1 (the default collector) and 2."""
    print(f"\n== end to end, beta-rl runs: {env}, dist={dist}, r={ratio}, {frames} frames")
    rates: dict[int, list] = {1: [], 2: []}
    for _ in range(rounds):
        for n in (1, 2):
            rates[n].append(run_cli(ROOT, env, dist, frames, ratio, learners=n))
    for n in (1, 2):
        steps = [r["steps_per_s"] for r in rates[n]]
        ups = [r["updates_per_s"] for r in rates[n]]
        text = f"  learners={n}: env steps/s {', '.join(f'{x:.0f}' for x in steps)}; updates/s "
        text += ", ".join(f"{x:.1f}" for x in ups)
        if n == 2:
            ratios = [
                a["steps_per_s"] / b["steps_per_s"] for a, b in zip(rates[2], rates[1], strict=True)
            ]
            text += f"; ratio to learners=1 per round: {', '.join(f'{x:.2f}' for x in ratios)}"
        print(text, flush=True)


def jobs_side_by_side(args, baseline_root: Path) -> None:
    """Whole jobs (IDP, beta, one learner) of both commits, alternating; wall clock."""
    task = "inverted_double_pendulum"
    print(f"\n== whole jobs: {task}, dist=beta, r={args.ratio}, {args.jobs} frames, one learner")
    walls: dict[str, list[float]] = {"baseline": [], "current": []}
    for _ in range(args.job_rounds):
        for name, root in (("baseline", baseline_root), ("current", ROOT)):
            walls[name].append(run_cli(root, task, "beta", args.jobs, args.ratio)["wall_s"])
    ratios = [b / c for b, c in zip(walls["baseline"], walls["current"], strict=True)]
    for name, w in walls.items():
        print(f"  {name:>8} ({args.baseline if name == 'baseline' else 'this checkout'}): wall s "
              + ", ".join(f"{x:.1f}" for x in w))  # fmt: skip
    print("  speed-up (baseline wall / current wall): " + ", ".join(f"{x:.2f}" for x in ratios))


def main() -> None:
    if sys.argv[1:2] == ["--worker"]:
        worker(sys.argv[2:])
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["inverted_double_pendulum"])
    parser.add_argument("--dists", nargs="+", default=["beta"])
    parser.add_argument("--ratio", type=float, default=4.0)
    parser.add_argument("--batches", type=int, default=2, help="collected 8 x 50 batches")
    parser.add_argument("--updates", type=int, default=80, help="updates per path and round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--top", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--baseline", default=BASELINE, help="the commit to compare with")
    parser.add_argument("--learner-frames", type=int, default=16000)
    parser.add_argument("--learner-rounds", type=int, default=2)
    parser.add_argument("--jobs", type=int, default=0, help="frames of whole jobs; 0: none")
    parser.add_argument("--job-rounds", type=int, default=1)
    args = parser.parse_args()
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"load average {', '.join(f'{x:.2f}' for x in load)}; {time.strftime('%Y-%m-%d %H:%M')}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        baseline_root = checkout(args.baseline, Path(tmp))
        side_by_side(args, baseline_root)
        if args.jobs > 0:
            jobs_side_by_side(args, baseline_root)
    if args.learner_frames > 0:
        learners_side_by_side(
            "inverted_double_pendulum", "beta", args.learner_frames, args.ratio, args.learner_rounds
        )
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    print(f"\nload average at the end: {', '.join(f'{x:.2f}' for x in load)}")


if __name__ == "__main__":
    main()
