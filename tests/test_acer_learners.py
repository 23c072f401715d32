"""ACER with ``algo.learners`` > 1 (Hogwild learner processes on one shared model): a run, its
checkpoint of every learner, the NaN guard, and a SIGKILL followed by ``resume=auto``."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

import tests.test_reliability  # noqa: F401  (registers NaNRewardPendulum-v0)
from beta_rl.checkpoint import load_checkpoint
from beta_rl.errors import ConfigError, TrainingDiverged
from beta_rl.loggers import read_metrics
from beta_rl.train import train, validate
from tests.conftest import beta_rl_command, compose_config, run_cli

TWO = (
    "algo=acer",
    "algo.learners=2",
    "algo.envs_per_worker=4",
    "algo.segment_length=25",
    "algo.replay_start_frames=0",
    "logger=csv",
    "eval.episodes=1",
)


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def test_learners_must_be_a_positive_integer():
    with pytest.raises(ConfigError, match=r"algo.learners=0"):
        validate(compose_config("algo=acer", "algo.learners=0"))


def test_two_learners_train_one_model_to_the_budget_and_checkpoint_each_replay(tmp_path):
    cfg = compose_config(
        *TWO,
        "env=pendulum",
        "total_frames=1500",
        "log_interval_frames=500",
        "eval.interval_frames=500",
    )
    result = train(cfg, tmp_path)
    assert result["frames"] == 1500  # the budget over both learners: 15 batches of 100 frames
    series = read_metrics(tmp_path)
    assert [f for f, _ in series["train/frames"]] == [500, 1000, 1500]
    updates = series["train/updates"][-1][1]
    assert updates >= 15 * 4  # at least the on-policy updates, 4 segments a batch
    assert all(torch.isfinite(torch.tensor(v)) for _, v in series["eval/return"])
    state = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert state["frames"] == 1500 and state["updates"] == updates
    assert state["replay"] is None and len(state["learners"]) == 2
    batches = []
    for blob in state["learners"]:
        learner = torch.load(io.BytesIO(blob), weights_only=True)
        assert learner["replay"] is not None and learner["rng"]
        batches.append(learner["batches"])
    assert sum(batches) >= 15 and min(batches) > 0  # both learned, each from its own replay
    assert sum(learner_updates(state)) == updates
    # Adam's state is the learners' shared one: its step count is the number of updates
    steps = [s["step"] for s in state["optim"]["state"].values()]
    assert 0 < float(max(steps)) <= updates


def test_the_replay_start_counts_the_frames_of_all_learners(tmp_path):
    """replay_start_frames=1400 of a 1,500-frame budget: one learner would start replaying in
    its last batch; with two, each starts when it holds its 700 (under a per-learner count
    neither would, and every update would be on-policy: exactly 15 batches x 4 segments)."""
    cfg = compose_config(
        *TWO,
        "algo.replay_start_frames=1400",
        "replay_ratio=4",
        "env=pendulum",
        "total_frames=1500",
        "eval.interval_frames=1500",
    )
    result = train(cfg, tmp_path)
    assert result["frames"] == 1500
    assert read_metrics(tmp_path)["train/updates"][-1][1] > 15 * 4


def learner_updates(state) -> list[int]:
    return [torch.load(io.BytesIO(b), weights_only=True)["updates"] for b in state["learners"]]


def test_a_nan_in_a_learner_stops_the_run_naming_the_iteration(tmp_path):
    cfg = compose_config(
        *TWO,
        "env=pendulum",
        "env.id=NaNRewardPendulum-v0",
        "total_frames=3000",
        "checkpoint.interval_frames=1",
        "eval.interval_frames=100000",
    )
    with pytest.raises(
        TrainingDiverged, match=r"iteration \d+: .*\(learner \d\) is not finite"
    ) as err:
        train(cfg, tmp_path)
    assert "\n" not in str(err.value)
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["frames"] < 3000


@pytest.mark.slow  # 36 s; the fast suite checks the two learners' checkpoint (above)
def test_two_learners_killed_with_sigkill_resume_to_the_budget(tmp_path):
    """SIGKILL the main process: its learners end (they watch their parent); the same command
    with resume=auto continues every learner's replay and ends at the budget, each metric's
    frames strictly increasing."""
    run_dir = tmp_path / "run"
    args = [
        *TWO,
        "env=pendulum",
        "total_frames=4000",
        "log_interval_frames=100",
        "eval.interval_frames=1000",
        "checkpoint.interval_frames=1",
        "checkpoint.keep=2",
        "resume=auto",
        f"hydra.run.dir={run_dir}",
    ]
    env = {**os.environ, "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [*beta_rl_command(), *args],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    last = run_dir / "checkpoints" / "last.pt"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if last.exists() and load_checkpoint(last)["frames"] >= 1000:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be killed"
    learners = children(proc.pid)
    assert len(learners) >= 2
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 30

    def running() -> list[int]:  # neither gone nor a zombie waiting for init to reap it
        out = []
        for p in learners:
            try:
                if Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                    out.append(p)
            except OSError:
                pass
        return out

    while time.time() < deadline and running():
        time.sleep(0.2)
    assert not running(), "learners outlived their main process"
    state = load_checkpoint(last)
    killed_at = state["frames"]
    assert 0 < killed_at < 4000
    before = learner_updates(state)
    result = run_cli(*args, cwd=tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resume=auto: continuing from" in result.stderr
    series = read_metrics(run_dir)
    assert series["train/frames"][-1][1] >= 4000
    for key, points in series.items():
        frames = [f for f, _ in points]
        assert frames == sorted(set(frames)), key  # strictly increasing: no iteration twice
    state = load_checkpoint(last)
    assert state["frames"] >= 4000
    after = learner_updates(state)
    assert all(a > b for a, b in zip(after, before, strict=True))  # each continued its counts
