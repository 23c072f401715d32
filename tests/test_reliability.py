"""Numerical safety: a NaN stops a run with one message and leaves the last checkpoint intact."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv

from beta_rl.checkpoint import load_checkpoint
from beta_rl.errors import TrainingDiverged
from beta_rl.loggers import read_metrics
from beta_rl.train import train
from tests.conftest import beta_rl_command, compose_config, run_cli

ROOT = Path(__file__).resolve().parents[1]

NAN_AFTER = 150  # steps of each copy before its rewards turn NaN


class NaNRewardPendulum(PendulumEnv):
    """Pendulum whose reward becomes NaN after NAN_AFTER steps (a stand-in for a diverging task)."""

    def reset(self, **kwargs):
        self._t = getattr(self, "_t", 0)
        return super().reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self._t += 1
        return obs, (np.nan if self._t > NAN_AFTER else reward), terminated, truncated, info


gym.register("NaNRewardPendulum-v0", entry_point=NaNRewardPendulum, max_episode_steps=200)

RUNS = {
    "acer": (
        "algo=acer",
        "algo.num_workers=1",
        "algo.envs_per_worker=2",
        "algo.segment_length=50",
        "algo.replay_start_frames=0",
        "total_frames=2000",
    ),
    "trpo": (
        "algo=trpo",
        "algo.num_workers=1",
        "algo.envs_per_worker=2",
        "algo.frames_per_batch=100",
        "total_frames=2000",
    ),
    "ac": ("algo=ac", "algo.num_envs=2", "total_frames=2000"),
}


@pytest.mark.parametrize("algo", sorted(RUNS))
def test_a_nan_stops_the_run_naming_the_iteration_and_the_last_good_checkpoint(tmp_path, algo):
    cfg = compose_config(
        *RUNS[algo],
        "env.id=NaNRewardPendulum-v0",
        "logger=csv",
        "eval.episodes=1",
        "checkpoint.every_iterations=1",
        "eval.interval_frames=100000",
    )
    with pytest.raises(TrainingDiverged, match=r"iteration \d+: .* is not finite") as err:
        train(cfg, tmp_path)
    message = str(err.value)
    assert "\n" not in message
    ckpt = tmp_path / "checkpoints" / "last.pt"
    if algo == "ac":  # the §4.1 actor-critic keeps no checkpoints
        assert "no checkpoint had been written yet" in message
        return
    assert str(ckpt) in message
    state = load_checkpoint(ckpt)  # intact, and from before the first NaN reward
    assert 0 < state["frames"] <= 2 * NAN_AFTER + 100


def test_the_cli_reports_divergence_in_one_line_with_exit_code_3(tmp_path):
    """The real command line (its process registers the NaN task first, then runs cli.main)."""
    args = [
        "algo=ac",
        "env.id=NaNRewardPendulum-v0",
        "algo.num_envs=2",
        "total_frames=2000",
        "logger=none",
        "eval.episodes=1",
        f"hydra.run.dir={tmp_path / 'run'}",
    ]
    code = (
        "import sys; import tests.test_reliability; import cli; "
        f"sys.argv = ['beta-rl', *{args!r}]; cli.main()"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 3, result.stderr[-2000:]
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("beta-rl: error: iteration ") and "is not finite" in last
    assert "Traceback" not in result.stderr


DETERMINISM = {
    "ac": ("algo=ac", "algo.num_envs=4", "total_frames=400", "log_interval_frames=100"),
    "trpo": (
        "algo=trpo",
        "algo.num_workers=1",
        "algo.envs_per_worker=4",
        "algo.frames_per_batch=200",
        "total_frames=600",
    ),
    "acer": (
        "algo=acer",
        "algo.num_workers=1",
        "algo.envs_per_worker=4",
        "algo.segment_length=25",
        "algo.replay_start_frames=0",
        "replay_ratio=2",
        "total_frames=600",
        "log_interval_frames=100",
    ),
}


@pytest.mark.parametrize("algo", sorted(DETERMINISM))
def test_the_same_seed_gives_identical_metrics(tmp_path, algo):
    """Two runs of one config and seed on CPU log the same values (timings aside); another seed
    does not."""

    def metrics(seed: int, name: str) -> dict:
        cfg = compose_config(
            *DETERMINISM[algo],
            "env=pendulum",
            "logger=csv",
            "eval.episodes=2",
            "eval.interval_frames=200",
            f"seed={seed}",
        )
        train(cfg, tmp_path / name)
        series = read_metrics(tmp_path / name)
        return {k: v for k, v in series.items() if not k.startswith("time/")}

    first, second, other = metrics(3, "a"), metrics(3, "b"), metrics(4, "c")
    assert first.keys() == second.keys() and "eval/return" in first
    for key in first:
        assert [v for _, v in first[key]] == [v for _, v in second[key]], key
    assert first["eval/return"] != other["eval/return"]


KILL = {
    "trpo": (
        "algo=trpo",
        "algo.num_workers=1",
        "algo.envs_per_worker=4",
        "algo.frames_per_batch=200",
        "total_frames=6000",
    ),
    "acer": (
        "algo=acer",
        "algo.num_workers=1",
        "algo.envs_per_worker=4",
        "algo.segment_length=25",
        "algo.replay_start_frames=0",
        "total_frames=4000",
        "log_interval_frames=100",
    ),
}


@pytest.mark.parametrize("algo", sorted(KILL))
def test_a_run_killed_with_sigkill_resumes_to_its_budget(tmp_path, algo):
    """Kill a run mid-training (SIGKILL), rerun the same command with resume=auto: it ends at its
    frame budget; each metric's frames strictly increase (nothing logged twice); numbered
    checkpoints are kept to checkpoint.keep."""
    run_dir = tmp_path / "run"
    args = [
        *KILL[algo],
        "env=pendulum",
        "logger=csv",
        "eval.episodes=1",
        "eval.interval_frames=1000",
        "checkpoint.every_iterations=1",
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
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(last)["frames"]
    budget = int(next(a for a in args if a.startswith("total_frames=")).split("=")[1])
    assert 0 < killed_at < budget
    result = run_cli(*args, cwd=tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resume=auto: continuing from" in result.stderr
    series = read_metrics(run_dir)
    assert series["train/frames"][-1][1] >= budget
    for key, points in series.items():
        frames = [f for f, _ in points]
        assert frames == sorted(set(frames)), key  # strictly increasing: no iteration twice
    assert len(list((run_dir / "checkpoints").glob("frames_*.pt"))) == 2
    assert load_checkpoint(last)["frames"] >= budget


def test_resuming_in_place_drops_the_rows_logged_after_the_checkpoint(tmp_path):
    from omegaconf import OmegaConf

    from beta_rl.loggers import RunLogger

    cfg = OmegaConf.create({"backend": "csv"})
    logger = RunLogger(cfg, tmp_path, "x")
    for frames in (100, 200, 300):
        logger.log({"train/frames": frames, "loss": 1.0}, frames)
    logger.close()
    logger = RunLogger(cfg, tmp_path, "x", resume_frames=200)  # the checkpoint was at 200
    logger.log({"train/frames": 300, "loss": 2.0}, 300)
    logger.close()
    series = read_metrics(tmp_path)
    assert series["train/frames"] == [(100, 100.0), (200, 200.0), (300, 300.0)]
    assert series["loss"] == [(100, 1.0), (200, 1.0), (300, 2.0)]


def test_dashboard_tags_name_algo_dist_env_and_replay_ratio():
    from beta_rl.loggers import run_tags

    cfg = compose_config("algo=acer", "dist=gaussian", "env=atv", "replay_ratio=0.25")
    assert run_tags(cfg, ["paper"]) == [
        "algo=acer",
        "dist=gaussian",
        "env=atv",
        "replay_ratio=0.25",
        "paper",
    ]
    assert run_tags(compose_config("algo=trpo")) == ["algo=trpo", "dist=beta", "env=pendulum"]
