"""TRPO end to end on real MuJoCo tasks (tiny budgets), checkpoints and resume."""

from __future__ import annotations

import pytest

from beta_rl.checkpoint import load_checkpoint
from beta_rl.errors import ConfigError
from beta_rl.loggers import read_metrics
from beta_rl.train import train
from tests.conftest import compose_config, run_cli

TINY = (
    "algo=trpo",
    "logger=none",
    "algo.num_workers=1",
    "algo.envs_per_worker=2",
    "algo.frames_per_batch=64",
    "total_frames=128",
    "eval.episodes=1",
    "algo.critic_epochs=1",
    "log_interval_frames=64",  # a log line per batch
)
MUJOCO = [
    "inverted_pendulum",
    "inverted_double_pendulum",
    "humanoid",
    "hopper",
    "halfcheetah",
    "walker2d",
    "ant",
]


@pytest.mark.parametrize("dist", ["beta", "gaussian"])
@pytest.mark.parametrize("env", MUJOCO)
def test_trpo_smoke(tmp_path, env, dist):
    cfg = compose_config(*TINY, f"env={env}", f"dist={dist}", "+env.kwargs={max_episode_steps: 50}")
    summary = train(cfg, tmp_path)
    assert summary["frames"] == 128
    series = read_metrics(tmp_path)
    kls = [v for _, v in series["trpo/kl"]]
    accepted = [v for _, v in series["trpo/accepted"]]
    assert all(kl <= 1.5 * 0.01 + 1e-6 for kl, ok in zip(kls, accepted, strict=True) if ok)
    assert (tmp_path / "checkpoints" / "last.pt").exists()


def test_trpo_resume_reaches_the_same_frame_count(tmp_path):
    base = (*TINY, "env=pendulum", "total_frames=256", "checkpoint.interval_frames=1")
    full = train(compose_config(*base), tmp_path / "full")
    first = train(
        compose_config(*base[:-2], "total_frames=128", "checkpoint.interval_frames=1"),
        tmp_path / "a",
    )
    assert first["frames"] == 128
    ckpt = tmp_path / "a" / "checkpoints" / "last.pt"
    assert load_checkpoint(ckpt)["iteration"] == 2
    resumed = train(compose_config(*base, f"resume={ckpt}"), tmp_path / "b")
    assert resumed["frames"] == full["frames"] == 256
    frames = [f for f, _ in read_metrics(tmp_path / "b")["train/frames"]]
    assert frames == [192, 256]  # continues after the checkpoint, no iteration twice


def test_resume_errors_are_one_line(tmp_path):
    with pytest.raises(ConfigError, match="no such checkpoint file"):
        train(compose_config(*TINY, "env=pendulum", f"resume={tmp_path}/nope.pt"), tmp_path)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a readable checkpoint"):
        train(compose_config(*TINY, "env=pendulum", f"resume={bad}"), tmp_path / "r")


def test_eval_video_is_saved(tmp_path):
    cfg = compose_config(
        *TINY, "env=inverted_pendulum", "eval.video=true", "+env.kwargs={max_episode_steps: 20}"
    )
    train(cfg, tmp_path)
    gif = tmp_path / "eval.gif"
    assert gif.stat().st_size > 1000 and gif.read_bytes()[:3] == b"GIF"


def test_eval_video_without_a_renderer_fails_at_once(tmp_path):
    result = run_cli(
        *TINY,
        "env=inverted_pendulum",
        "eval.video=true",
        f"hydra.run.dir={tmp_path}/run",
        cwd=tmp_path,
        env={"MUJOCO_GL": "glfw", "DISPLAY": ""},
    )
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert (
        len(lines) == 1
        and "eval.video=true: env.id=InvertedPendulum-v5 cannot render here" in lines[0]
    )
