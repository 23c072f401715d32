"""Graceful stop: SIGINT (Ctrl-C) or SIGTERM (kill, SLURM) ends a run at the end of its iteration
with a checkpoint there, one line and exit code 130 / 143; its collector workers do not die first
and none is left behind; ``resume=auto`` then continues with every metric logged once.

The signals go to the run's whole process group, as Ctrl-C in a terminal and SLURM (which signals
every process of a job step) send them: the collector workers get them too."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from beta_rl.checkpoint import load_checkpoint
from beta_rl.errors import Stopped
from beta_rl.loggers import read_metrics
from beta_rl.trainers.common import GracefulStop
from tests.conftest import beta_rl_command, run_cli

LINE = re.compile(
    r"^beta-rl: stopped by (SIG[A-Z0-9]+) at ([\d,]+) frames; "
    r"resume with resume=auto hydra\.run\.dir=(\S+)$"
)
# Small budgets: the first logged iteration comes within seconds, the run's budget is far off.
RUNS = {
    # TRPO with two collector processes, the case of the issue
    "trpo": (
        "algo=trpo",
        "env=inverted_pendulum",
        "algo.num_workers=2",
        "algo.envs_per_worker=2",
        "algo.frames_per_batch=1000",
        "total_frames=100000",
        "eval.episodes=1",
        "eval.interval_frames=2000",
    ),
    # the actor-critic: one process, an update per step, checkpoints otherwise only at evaluations
    "ac": (
        "algo=ac",
        "env=pendulum",
        "algo.num_envs=4",
        "total_frames=200000",
        "log_interval_frames=400",
        "eval.episodes=1",
        "eval.interval_frames=100000",
    ),
    # ACER with two collector processes and replay; logs every 2 iterations
    "acer": (
        "algo=acer",
        "env=pendulum",
        "algo.num_workers=2",
        "algo.envs_per_worker=2",
        "algo.segment_length=50",
        "algo.replay_start_frames=0",
        "replay_ratio=1",
        "total_frames=100000",
        "log_interval_frames=400",
        "eval.episodes=1",
        "eval.interval_frames=100000",
    ),
}
# the check: InvertedDoublePendulum (fewer copies per worker than its 64)
RUNS["trpo-idp"] = tuple(
    {"env=inverted_pendulum": "env=inverted_double_pendulum"}.get(a, a) for a in RUNS["trpo"]
)
MORE = {"trpo": 2000, "ac": 800, "acer": 800}  # the resumed run's budget: this beyond the stop


def descendants(pid: int) -> set[int]:
    """The processes below ``pid`` (from /proc: Linux)."""
    found, todo = set(), [pid]
    while todo:
        for task in Path(f"/proc/{todo.pop()}/task").glob("*"):
            try:
                children = {int(c) for c in (task / "children").read_text().split()}
            except OSError:
                continue
            todo += children - found
            found |= children
    return found


def collector_workers(below: set[int]) -> tuple[list[int], list[int]]:
    """The worker servers and the collector workers among ``below``: the workers are forks of
    the server (beta_rl.workers), which the run started (or spawned interpreters)."""

    def parent(pid: int) -> int:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])

    def command(pid: int) -> bytes:
        return Path(f"/proc/{pid}/cmdline").read_bytes()

    servers = {p for p in below if b"forkserver import main" in command(p)
               and b"forkserver import main" not in command(parent(p))}  # fmt: skip
    return sorted(servers), [
        p for p in below if parent(p) in servers or b"spawn_main" in command(p)
    ]


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def start(args: list[str], run_dir: Path, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [*beta_rl_command(), *args, f"hydra.run.dir={run_dir}"],
        cwd=cwd,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=open(cwd / "stderr.txt", "w"),  # noqa: SIM115 (closed with the process)
        start_new_session=True,  # its own process group, signalled as a terminal would
    )


def wait_for_first_iteration(proc: subprocess.Popen, run_dir: Path, timeout: float = 120) -> None:
    metrics = run_dir / "metrics.csv"
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if metrics.exists() and "train/frames" in metrics.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"no iteration logged (exit code {proc.poll()})")


def stop_run(algo: str, signum: int, tmp_path: Path, logger: str = "csv") -> tuple[Path, list, int]:
    """Start ``algo``'s run, signal its process group after the first logged iteration, check
    the exit, the line, the checkpoint and the processes; returns the run dir, the arguments
    and the frames at the stop."""
    run_dir = tmp_path / "run"
    args = [*RUNS[algo], f"logger={logger}"]
    proc = start(args, run_dir, tmp_path)
    wait_for_first_iteration(proc, run_dir)
    below = descendants(proc.pid)
    if algo.startswith(("trpo", "acer")):
        servers, workers = collector_workers(below)
        assert len(workers) == 2, below
        for pid in servers + workers:  # they ignore SIGINT, SIGTERM and SLURM's --signal (SIGUSR2)
            status = Path(f"/proc/{pid}/status").read_text()
            ignored = int(status.split("SigIgn:")[1].split()[0], 16)
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2):
                assert ignored & (1 << (sig - 1)), (pid, sig.name)
    os.killpg(proc.pid, signum)
    code = proc.wait(timeout=120)
    stderr = (tmp_path / "stderr.txt").read_text()
    assert code == 128 + signum, stderr[-3000:]
    last = stderr.strip().splitlines()[-1]
    match = LINE.match(last)
    assert match, last
    assert match.group(1) == signal.Signals(signum).name and match.group(3) == str(run_dir)
    frames = int(match.group(2).replace(",", ""))
    assert "Traceback" not in stderr and "leaked" not in stderr, stderr[-3000:]
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    logged = read_metrics(run_dir)["train/frames"]
    assert state["frames"] == frames == logged[-1][0] == int(logged[-1][1])
    deadline = time.time() + 15  # mp's resource tracker leaves once its pipe is closed
    while time.time() < deadline and any(alive(p) for p in below):
        time.sleep(0.2)
    assert not [p for p in below if alive(p)], "processes left behind"
    return run_dir, args, frames


def check_resumed(run_dir: Path, args: list[str], budget: int, tmp_path: Path) -> None:
    resumed = [*(a for a in args if not a.startswith("total_frames=")), f"total_frames={budget}"]
    result = run_cli(*resumed, "resume=auto", f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resume=auto: continuing from" in result.stderr
    series = read_metrics(run_dir)
    assert series["train/frames"][-1][0] >= budget
    for key, points in series.items():
        frames = [f for f, _ in points]
        assert frames == sorted(set(frames)), key  # strictly increasing: nothing lost or twice
    for path in (run_dir / "csv").rglob("scalars/**/*.csv"):  # TorchRL's CSV logger too
        steps = [int(float(row.split(",")[0])) for row in path.read_text().splitlines() if row]
        assert steps == sorted(set(steps)), path


def test_sigint_stops_trpo_with_a_checkpoint_and_no_worker_left(tmp_path):
    """TRPO with two collector workers, Ctrl-C mid-run (the resume: the slow tests below).
    ``stop_run`` checks the exit code, the line, the checkpoint and that no process is left."""
    run_dir, _, frames = stop_run("trpo", signal.SIGINT, tmp_path)
    assert frames > 0 and (run_dir / "checkpoints" / "last.pt").is_file()


@pytest.mark.slow
def test_sigint_stops_trpo_on_inverted_double_pendulum_and_resume_continues(tmp_path):
    """The issue's check: TRPO on InvertedDoublePendulum with collector workers, Ctrl-C
    mid-run, then resume=auto to the budget."""
    run_dir, args, frames = stop_run("trpo-idp", signal.SIGINT, tmp_path)
    check_resumed(run_dir, args, frames + MORE["trpo"], tmp_path)


@pytest.mark.slow  # the fast suite's stop: SIGINT on TRPO above; resumes: tests/test_*_runs.py
def test_sigterm_stops_the_actor_critic_with_exit_code_143(tmp_path):
    run_dir, args, frames = stop_run("ac", signal.SIGTERM, tmp_path)
    check_resumed(run_dir, args, frames + MORE["ac"], tmp_path)


@pytest.mark.slow
def test_sigterm_stops_trpo_and_its_workers_do_not_die_first(tmp_path):
    """SLURM's case: SIGTERM to every process of the job; TensorBoard continues without a
    repeated step."""
    run_dir, args, frames = stop_run("trpo", signal.SIGTERM, tmp_path, logger="tensorboard")
    check_resumed(run_dir, args, frames + MORE["trpo"], tmp_path)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = (run_dir / "tensorboard").iterdir()
    accumulator = EventAccumulator(str(events))
    accumulator.Reload()
    steps = [e.step for e in accumulator.Scalars("train/frames")]
    assert steps == sorted(set(steps)) and steps[-1] >= frames + MORE["trpo"]


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_acer_stops_on_a_signal_and_resumes(tmp_path, signum):
    run_dir, args, frames = stop_run("acer", signum, tmp_path)
    check_resumed(run_dir, args, frames + MORE["acer"], tmp_path)


@pytest.mark.slow
def test_a_second_ctrl_c_stops_at_once(tmp_path):
    """Two Ctrl-C: the run ends without finishing its iteration (a long one here), in one line,
    and still shuts its workers down."""
    run_dir = tmp_path / "run"
    args = [*RUNS["trpo"], "algo.frames_per_batch=20000", "logger=csv"]
    proc = start([*args, "checkpoint.interval_frames=1000000"], run_dir, tmp_path)
    wait_for_first_iteration(proc, run_dir, timeout=240)
    below = descendants(proc.pid)
    os.killpg(proc.pid, signal.SIGINT)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGINT)
    code = proc.wait(timeout=60)
    stderr = (tmp_path / "stderr.txt").read_text()
    assert code == 130, stderr[-3000:]
    assert stderr.strip().splitlines()[-1].startswith("beta-rl: interrupted at once")
    assert "Traceback" not in stderr
    assert not (run_dir / "checkpoints").exists()  # at once: no checkpoint at the stop
    deadline = time.time() + 15
    while time.time() < deadline and any(alive(p) for p in below):
        time.sleep(0.2)
    assert not [p for p in below if alive(p)], "processes left behind"


def test_graceful_stop_records_the_signal_and_restores_the_handlers():
    before = signal.getsignal(signal.SIGTERM)
    # The handler found at the start (a job started in the background by a shell inherits
    # SIGINT ignored, not Python's default_int_handler).
    before_int = signal.getsignal(signal.SIGINT)
    with GracefulStop() as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)  # a repeated SIGTERM changes nothing
        time.sleep(0.05)
        assert stop.requested and stop.signum == signal.SIGTERM
        err = stop.stopped(123456, "/runs/x")
    assert signal.getsignal(signal.SIGTERM) is before
    assert isinstance(err, Stopped) and err.exit_code == 143
    assert str(err) == (
        "stopped by SIGTERM at 123,456 frames; resume with resume=auto hydra.run.dir=/runs/x"
    )
    with GracefulStop() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert stop.signum == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):  # the second Ctrl-C
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGINT) is before_int


def test_graceful_stop_hands_a_cluster_signal_over_after_the_checkpoint():
    """Under submitit, SIGUSR2 has submitit's handler (checkpoint and requeue): GracefulStop
    takes it over for training, and Stopped.hand_over() calls submitit's afterwards."""
    calls = []
    before = signal.signal(signal.SIGUSR2, lambda s, f: calls.append(s))
    try:
        with GracefulStop() as stop:
            os.kill(os.getpid(), signal.SIGUSR2)
            time.sleep(0.05)
            assert stop.signum == signal.SIGUSR2 and not calls  # not yet: the loop stops first
            err = stop.stopped(10, "/runs/x")
        err.hand_over()
        assert calls == [signal.SIGUSR2] and err.exit_code == 128 + signal.SIGUSR2
    finally:
        signal.signal(signal.SIGUSR2, before)


def test_a_requeued_slurm_job_continues_its_checkpoint_on_its_own(tmp_path, monkeypatch, capsys):
    """SLURM_RESTART_COUNT > 0 (a preempted or requeued job started again) and a checkpoint in
    the run directory: the run continues from it without resume=auto on the command line."""
    from beta_rl.train import train
    from tests.conftest import compose_config

    args = ("algo=ac", "algo.num_envs=4", "logger=csv", "eval.episodes=1")
    train(compose_config(*args, "total_frames=400", "eval.interval_frames=200"), tmp_path)
    monkeypatch.setenv("SLURM_RESTART_COUNT", "1")
    train(compose_config(*args, "total_frames=800", "eval.interval_frames=200"), tmp_path)
    assert f"continuing from {tmp_path}/checkpoints/last.pt" in capsys.readouterr().err
    frames = [f for f, _ in read_metrics(tmp_path)["train/frames"]]
    assert frames == sorted(set(frames)) and frames[-1] == 800


WORKERS_UNDER_FIRE = """
import os, signal, threading, time
from torch import nn
from beta_rl.envs import EnvFactory
from beta_rl.policies import make_actor
from beta_rl.trainers.common import GracefulStop, make_collector

task = EnvFactory("Pendulum-v1")
probe = task(1)
actor = make_actor(nn.Linear(3, 2), probe.action_spec_unbatched, "beta")
firing = True

def fire():  # SIGTERM to the whole group, as SLURM and Ctrl-C signal every process
    while firing:
        os.killpg(os.getpgid(0), signal.SIGTERM)
        time.sleep(0.02)

with GracefulStop() as stop:
    shooter = threading.Thread(target=fire)
    shooter.start()
    try:
        collector = make_collector(task, actor, workers=2, envs_per_worker=1,
                                   frames_per_batch=20, total_frames=40, seed=0)
    finally:
        firing = False
        shooter.join()
    batch = next(iter(collector))
    collector.shutdown()
    print("RESULT", stop.requested, batch.numel())
"""


def test_workers_started_under_a_rain_of_signals_live_and_the_learner_keeps_the_stop(tmp_path):
    """Collector workers ignore the stop signals from their first moment (they are started with
    the signals ignored, which a spawned process keeps through exec): signalled all through
    their start-up, they still collect, and the learner has recorded the stop."""
    result = subprocess.run(
        [sys.executable, "-c", WORKERS_UNDER_FIRE],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        start_new_session=True,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.splitlines()[-1] == "RESULT True 20", result.stderr[-3000:]
