"""Start-up latency of the ``beta-rl`` command and of the off-road task, quiet and under load.

Measures, for this checkout's ``beta-rl`` and (``--baseline``) another checkout's, in one run and
interleaved so that both see the same machine:

* ``--help``; an error Hydra raises while composing (``dist=nope``); a bad value (``seed=abc``);
* ``import beta_rl.distributions`` (and which of gymnasium, mujoco, wandb, matplotlib it loads);
* a run's fixed start-up: launch to its first logged iteration (the actor-critic on Pendulum,
  ``log_interval_frames`` = one collected batch, ``logger=csv``): the first row of
  ``metrics.csv``;
* ``gymnasium.make("beta_rl/OffRoad-v0")`` + ``reset(seed=new)``, four new seeds in one process.

``--load N`` runs everything beside N busy processes (a pure-Python loop each), the situation of
a sweep or of other users on the machine. Prints one table per measurement (median and best of
``--repeats``).

    python benchmarks/startup.py --baseline /work/main --load 0
    python benchmarks/startup.py --baseline /work/main --load 3
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("gymnasium", "mujoco", "wandb", "matplotlib", "torchrl", "tensordict")

OFFROAD = """
import time, beta_rl, gymnasium as gym, torch
gym.make("beta_rl/OffRoad-v0").reset(seed=12345)  # imports, first bank: not timed
times = []
for seed in range(4):
    t = time.perf_counter()
    env = gym.make("beta_rl/OffRoad-v0")
    env.reset(seed=1000 + seed)
    times.append(time.perf_counter() - t)
print(torch.get_num_threads(), *times)
"""

RBF = """
import time, torch
from beta_rl.models import RBFFeatures
f = RBFFeatures.from_samples(torch.rand(10000, 3) * 2 - 1, components=100,
                             bandwidths=[5.0, 2.0, 1.0, 0.5], seed=0)
x = torch.randn(10, 3)
out = []
for threads in (1, 2):
    torch.set_num_threads(threads)
    f(x)
    t = time.perf_counter()
    for _ in range(200):
        f(x)
    out.append((time.perf_counter() - t) / 200)
print(*out)
"""

IMPORTS = """
import sys, time
t = time.perf_counter()
import beta_rl.distributions
dt = time.perf_counter() - t
print(dt, ",".join(m for m in {heavy!r} if m in sys.modules) or "-")
"""


@contextlib.contextmanager
def busy(n: int) -> Iterator[None]:
    """``n`` processes that keep a core busy each, for the duration."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        time.sleep(0.5 if n else 0)
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def command(checkout: Path) -> list[str]:
    """The checkout's installed ``beta-rl`` (its own virtual environment)."""
    return [str(checkout / ".venv" / "bin" / "beta-rl")]


def python(checkout: Path) -> str:
    return str(checkout / ".venv" / "bin" / "python")


def timed(args: list[str], cwd: Path, env: dict[str, str]) -> tuple[float, float, int, str]:
    """Wall and CPU seconds (user + system, the command and its children), exit code, output."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    done = subprocess.run(args, cwd=cwd, capture_output=True, text=True, env=env, timeout=600)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    return wall, cpu, done.returncode, done.stdout + done.stderr


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process so far (Linux /proc): on a loaded machine,
    closer than the wall time to what the work takes on a quiet one."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def first_frame(checkout: Path, cwd: Path, env: dict[str, str]) -> tuple[float, float]:
    """Launch to the first row of ``metrics.csv``: start-up, one collected batch of the 32
    Pendulum copies and its update; wall and CPU seconds. The run is then killed (with its
    process group)."""
    run = Path(tempfile.mkdtemp(dir=cwd))
    args = [
        *command(checkout),
        "logger=csv",
        "algo.num_envs=32",
        "log_interval_frames=32",
        "total_frames=1000000",
        "eval.interval_frames=1000000",
        f"hydra.run.dir={run}",
    ]
    t = time.perf_counter()
    proc = subprocess.Popen(
        args,
        cwd=cwd,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    metrics = run / "metrics.csv"
    try:
        while time.perf_counter() - t < 300:
            if metrics.exists() and "train/frames" in metrics.read_text():
                return time.perf_counter() - t, cpu_seconds(proc.pid)
            if proc.poll() is not None:
                raise RuntimeError(f"{args} exited with {proc.returncode} before its first frame")
            time.sleep(0.01)
        raise RuntimeError(f"{args}: no frame within 300 s")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def row(name: str, values: list[float], unit: str = "s") -> str:
    return (
        f"| {name} | {statistics.median(values):.3f} | {min(values):.3f} | "
        f"{max(values):.3f} | {len(values)} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", type=Path, help="another checkout with its own .venv")
    parser.add_argument("--load", type=int, default=0, help="busy processes beside the runs")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-run", action="store_true", help="no first-frame measurement")
    args = parser.parse_args()
    checkouts = {"this": ROOT}
    if args.baseline is not None:
        checkouts["baseline"] = args.baseline.resolve()
    env = {**os.environ, "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "PYTHONPATH": ""}
    env.pop("OMP_NUM_THREADS", None)
    results: dict[str, list[float]] = {}
    notes: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp, busy(args.load):
        cwd = Path(tmp)
        cases = {
            "--help": ["--help"],
            "dist=nope (Hydra composition error)": ["dist=nope"],
            "seed=abc (bad value)": ["seed=abc"],
        }
        for _ in range(args.repeats):  # interleaved: both checkouts see the same machine
            for label, checkout in checkouts.items():
                for case, extra in cases.items():
                    dt, cpu, code, out = timed([*command(checkout), *extra], cwd, env)
                    expected = 0 if extra == ["--help"] else 2
                    if code != expected:
                        raise RuntimeError(f"{label} {extra}: exit {code}: {out[-2000:]}")
                    results.setdefault(f"{label}: beta-rl {case}", []).append(dt)
                    results.setdefault(f"{label}: beta-rl {case}, CPU s", []).append(cpu)
                script = IMPORTS.format(heavy=HEAVY)
                out = subprocess.run(
                    [python(checkout), "-c", script],
                    cwd=cwd,
                    env=env,
                    capture_output=True,
                    text=True,
                    check=True,
                ).stdout.split()
                name = f"{label}: import beta_rl.distributions"
                results.setdefault(name, []).append(float(out[0]))
                notes[name] = out[1]
                if not args.skip_run:
                    wall, cpu = first_frame(checkout, cwd, env)
                    name = f"{label}: launch to first logged iteration"
                    results.setdefault(name, []).append(wall)
                    results.setdefault(f"{name}, CPU s of the process", []).append(cpu)
                for threads in ("default", "1"):
                    run_env = env if threads == "default" else {**env, "OMP_NUM_THREADS": "1"}
                    out = subprocess.run(
                        [python(checkout), "-c", OFFROAD],
                        cwd=cwd,
                        env=run_env,
                        capture_output=True,
                        text=True,
                        check=True,
                    ).stdout.split()
                    key = f"{label}: OffRoad make + reset(seed=new), {out[0]} thread(s)"
                    results.setdefault(key, []).extend(float(x) for x in out[1:])
            # Why threads=auto stops at the idle cores: one small layer's forward (the
            # actor-critic's 400 RBF features of 10 states), on 1 and 2 intra-op threads.
            out = subprocess.run(
                [python(ROOT), "-c", RBF],
                cwd=cwd,
                env=env,
                capture_output=True,
                text=True,
                check=True,
            ).stdout.split()
            for threads, value in zip((1, 2), out, strict=True):
                results.setdefault(f"RBF 10 × 400 forward, {threads} thread(s), ms", []).append(
                    1e3 * float(value)
                )
    load = os.getloadavg()
    print(f"busy processes: {args.load}; load average after: {load[0]:.2f} {load[1]:.2f}")
    for label, checkout in checkouts.items():
        head = subprocess.run(
            ["git", "-C", str(checkout), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(checkout), "status", "--porcelain"], capture_output=True, text=True
        ).stdout.strip()
        print(f"{label}: {checkout} at {head}{' + uncommitted changes' if dirty else ''}")
    print("\n| measurement (s) | median | best | worst | n |\n|---|---|---|---|---|")
    for name, values in results.items():
        print(row(name if name not in notes else f"{name} (loads: {notes[name]})", values))


if __name__ == "__main__":
    main()
