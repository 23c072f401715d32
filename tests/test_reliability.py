"""Numerical safety: a NaN stops a run with one message and leaves the last checkpoint intact."""

from __future__ import annotations

import os
import signal
import subprocess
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
EVAL_EVERY = {"ac": 100, "trpo": 100000, "acer": 100000}  # the actor-critic checkpoints at evals


@pytest.mark.parametrize("algo", sorted(RUNS))
def test_a_nan_stops_the_run_naming_the_iteration_and_the_last_good_checkpoint(tmp_path, algo):
    cfg = compose_config(
        *RUNS[algo],
        "env.id=NaNRewardPendulum-v0",
        "logger=csv",
        "eval.episodes=1",
        "checkpoint.interval_frames=1",
        f"eval.interval_frames={EVAL_EVERY[algo]}",
    )
    with pytest.raises(TrainingDiverged, match=r"iteration \d+: .* is not finite") as err:
        train(cfg, tmp_path)
    message = str(err.value)
    assert "\n" not in message
    ckpt = tmp_path / "checkpoints" / "last.pt"
    assert str(ckpt) in message
    state = load_checkpoint(ckpt)  # intact, and from before the first NaN reward
    assert 0 < state["frames"] <= 2 * NAN_AFTER + 100


def test_the_cli_reports_divergence_in_one_line_with_exit_code_3(tmp_path, main):
    """cli.main, in this process (which registered the NaN task when it imported this module)."""
    result = main(
        "algo=ac",
        "env.id=NaNRewardPendulum-v0",
        "algo.num_envs=2",
        "total_frames=2000",
        "logger=none",
        "eval.episodes=1",
        f"hydra.run.dir={tmp_path / 'run'}",
        cwd=tmp_path,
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
    "ac": ("algo=ac", "algo.num_envs=4", "total_frames=20000"),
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


@pytest.mark.slow  # a real process killed mid-run, then rerun: make test-all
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
    state = load_checkpoint(last)
    assert state["frames"] >= budget
    # TorchRL's own CSV logger continued too: no step written twice in its files.
    scalars = list((run_dir / "csv").rglob("scalars/**/*.csv"))
    assert scalars
    for path in scalars:
        steps = [int(float(row.split(",")[0])) for row in path.read_text().splitlines() if row]
        assert steps == sorted(set(steps)), path
    assert state["logger"]["backend"] == "csv"
    if algo == "acer":  # the replay buffer travels with the checkpoint (it is well below 256 MB)
        from torchrl.data import LazyTensorStorage, ReplayBuffer

        buffer = ReplayBuffer(storage=LazyTensorStorage(1))
        buffer.load_state_dict(state["replay"])
        assert len(buffer) > 0


def test_resuming_in_place_drops_the_rows_logged_after_the_checkpoint(tmp_path):
    from beta_rl.loggers import RunLogger

    logger = RunLogger(tmp_path, "csv", name="x")
    for frames in (100, 200, 300):
        logger.log({"train/frames": frames, "loss": 1.0}, frames)
    logger.close()
    logger = RunLogger(tmp_path, "csv", name="x", resume_frames=200)  # the checkpoint was at 200
    logger.log({"train/frames": 300, "loss": 2.0}, 300)
    logger.close()
    series = read_metrics(tmp_path)
    assert series["train/frames"] == [(100, 100.0), (200, 200.0), (300, 300.0)]
    assert series["loss"] == [(100, 1.0), (200, 1.0), (300, 2.0)]


def test_dashboard_tags_name_algo_dist_env_and_replay_ratio():
    from beta_rl.build import plain
    from beta_rl.loggers import run_tags

    cfg = compose_config("algo=acer", "dist=gaussian", "env=atv", "replay_ratio=0.25")
    assert run_tags(plain(cfg), ["paper"]) == [
        "algo=acer",
        "dist=gaussian",
        "env=atv",
        "replay_ratio=0.25",
        "paper",
    ]
    trpo = plain(compose_config("algo=trpo"))
    assert run_tags(trpo) == ["algo=trpo", "dist=beta", "env=pendulum"]


@pytest.mark.parametrize("backend", ["csv", "tensorboard", "wandb"])
def test_a_resumed_logger_continues_where_its_checkpoint_left_off(tmp_path, backend):
    """Steps 100, 200, 300 logged, a checkpoint at 200, then the run resumed from it logs 300
    again: every backend ends with one value per step, the resumed one at 300 (wandb: the same
    run id, so `wandb sync` puts both processes into one run)."""
    from beta_rl.loggers import RunLogger

    settings = {"mode": "offline", "project": "t"}
    logger = RunLogger(tmp_path, backend, name="x", **settings)
    for frames in (100, 200, 300):
        logger.log({"loss": frames / 100}, frames)
        if frames == 200:
            saved = logger.state_dict()
    logger.close()
    logger = RunLogger(
        tmp_path, backend, name="x", resume_frames=200, resume_state=saved, **settings
    )
    logger.log({"loss": 30.0}, 300)
    if backend == "wandb":
        assert logger.logger.experiment.id == saved["torchrl"]["local"]["id"]
    logger.close()
    expected = [(100, 1.0), (200, 2.0), (300, 30.0)]
    assert read_metrics(tmp_path)["loss"] == expected
    if backend == "csv":
        rows = (tmp_path / "csv" / "x" / "scalars" / "loss.csv").read_text().split()
        assert [tuple(map(float, r.split(","))) for r in rows] == expected
    if backend == "tensorboard":
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        events = EventAccumulator(str(tmp_path / "tensorboard" / "x"))
        events.Reload()
        assert [(e.step, e.value) for e in events.Scalars("loss")] == expected
    if backend == "wandb":
        # offline-run-<date>_<time>-<id>, with "-1" appended when both started in one second
        runs = list((tmp_path / "wandb").glob("offline-run-*"))
        assert len(runs) == 2 and len({r.name.split("-")[3] for r in runs}) == 1


LOGGER_SETTINGS = {
    "csv": {"backend": "csv"},
    "tensorboard": {"backend": "tensorboard"},
    "none": {"backend": "none"},
    "wandb-offline": {"backend": "wandb", "mode": "offline", "project": "t"},
    "wandb-disabled": {"backend": "wandb", "mode": "disabled", "project": "t"},
}


@pytest.fixture
def no_wandb_account(tmp_path, monkeypatch):
    """No API key anywhere: no WANDB_API_KEY, and a home without a ~/.netrc."""
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("NETRC", str(tmp_path / "home" / ".netrc"))


@pytest.mark.parametrize("setting", sorted(LOGGER_SETTINGS))
def test_every_logger_setting_works_without_an_account_or_network(
    tmp_path, setting, no_wandb_account
):
    from beta_rl.loggers import RunLogger

    settings = dict(LOGGER_SETTINGS[setting])
    logger = RunLogger(tmp_path / "run", settings.pop("backend"), name="x", **settings)
    logger.log({"loss": 1.0}, 10)
    logger.close()
    assert read_metrics(tmp_path / "run")["loss"] == [(10, 1.0)]


@pytest.mark.parametrize(
    "key, base, expected",
    [
        (None, None, "logger.mode=online: no wandb API key for https://api.wandb.ai"),
        ("0" * 40, "http://127.0.0.1:9", "logger.mode=online: cannot reach http://127.0.0.1:9"),
    ],
    ids=["no-account", "no-network"],
)
def test_online_wandb_fails_at_once_with_one_line(
    tmp_path, monkeypatch, no_wandb_account, key, base, expected
):
    """logger.mode=online without an account, or without a server that answers, stops before
    wandb is started (which would prompt for a login, or retry for minutes)."""
    from beta_rl.errors import ConfigError
    from beta_rl.loggers import RunLogger

    if key:
        monkeypatch.setenv("WANDB_API_KEY", key)
    if base:
        monkeypatch.setenv("WANDB_BASE_URL", base)
    with pytest.raises(ConfigError) as err:
        RunLogger(tmp_path / "run", "wandb", name="x", mode="online", project="t")
    message = str(err.value)
    assert message.startswith(expected) and "\n" not in message
    assert "allowed" in message and "offline" in message
    assert not (tmp_path / "run" / "wandb").exists()
