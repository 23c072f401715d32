"""ACER end to end on real tasks (tiny budgets): the smoke grid of the issue, config, resume."""

from __future__ import annotations

import math

import pytest

from beta_rl.checkpoint import load_checkpoint
from beta_rl.errors import ConfigError
from beta_rl.loggers import read_metrics
from beta_rl.train import train, validate
from tests.conftest import compose_config, run_cli

TINY = (
    "algo=acer",
    "logger=csv",
    "algo.num_workers=1",
    "algo.envs_per_worker=4",
    "algo.segment_length=10",
    "algo.segments_per_update=2",
    "algo.replay_start_frames=0",
    "total_frames=120",
    "eval.episodes=2",
    "log_interval_frames=40",
    "+env.kwargs={max_episode_steps: 30}",
)


@pytest.mark.slow  # a 12-job sweep: make test-all
def test_acer_smoke_grid(tmp_path):
    """{beta, gaussian} × {pendulum, inverted_pendulum} × replay_ratio {0, 0.25, 4}: one multirun."""
    sweep = tmp_path / "sweep"
    result = run_cli(
        "-m",
        *TINY,
        "dist=beta,gaussian",
        "env=pendulum,inverted_pendulum",
        "replay_ratio=0,0.25,4",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    runs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(runs) == 12
    for run in runs:
        series = read_metrics(run)
        overrides = (run / ".hydra" / "overrides.yaml").read_text()
        ratio = float(overrides.split("replay_ratio=")[1].split()[0])
        assert series["train/frames"][-1][1] == 120
        on_policy = 3 * 2  # 3 batches of 4 segments, 2 segments per update
        updates = series["train/updates"][-1][1]
        replays = sum(v for _, v in series["acer/replay_updates_per_batch"])
        assert updates >= on_policy
        if ratio == 0:
            assert updates == on_policy and replays == 0
        if ratio == 4:
            assert replays > 0
        for key in ("acer/loss_critic", "acer/kl_average", "acer/rho", "eval/return"):
            assert key in series, (run, key)
        assert (run / "checkpoints" / "last.pt").exists()


def test_acer_gaussian_defaults_to_the_tanh_sigma_of_section_4_2():
    assert compose_config("algo=acer", "dist=gaussian").dist.sigma == "tanh"
    assert compose_config("algo=trpo", "dist=gaussian").dist.sigma == "softplus"


@pytest.mark.parametrize(
    "override, message",
    [
        ("replay_ratio=-1", "replay_ratio=-1: must be >= 0.0"),
        ("algo.segment_length=0", "algo.segment_length=0: must be an integer >= 1"),
        ("algo.average_decay=1.5", "algo.average_decay=1.5: must be >= 0.0 and <= 1.0"),
        ("algo.use_opc=maybe", "algo.use_opc=maybe: must be true or false"),
    ],
)
def test_acer_bad_values_raise_one_line_errors(override, message):
    with pytest.raises(ConfigError) as err:
        validate(compose_config("algo=acer", override))
    assert str(err.value) == message


def test_acer_resume_reaches_the_same_frame_count(tmp_path):
    base = (
        *TINY,
        "env=pendulum",
        "logger=none",
        "total_frames=160",
        "checkpoint.interval_frames=1",
    )
    full = train(compose_config(*base), tmp_path / "full")
    first = train(compose_config(*base, "total_frames=80"), tmp_path / "first")
    ckpt = tmp_path / "first" / "checkpoints" / "last.pt"
    assert load_checkpoint(ckpt)["frames"] == 80
    resumed = train(compose_config(*base, f"resume={ckpt}"), tmp_path / "resumed")
    assert first["frames"] == 80
    assert resumed["frames"] == full["frames"] == 160
    assert load_checkpoint(tmp_path / "resumed" / "checkpoints" / "last.pt")["updates"] > 0


@pytest.mark.parametrize(
    "env, dist",
    [("mountaincar", "tanh_normal"), ("humanoid", "beta"), ("hopper", "truncated_normal")],
)
def test_acer_runs_on_other_tasks_and_dists(tmp_path, env, dist):
    cfg = compose_config(*TINY, f"env={env}", f"dist={dist}", "logger=none")
    summary = train(cfg, tmp_path)
    assert summary["frames"] == 120
    assert math.isfinite(summary["final_return"])  # evaluated


def test_acer_refuses_a_trpo_checkpoint_in_one_line(tmp_path):
    trpo = compose_config(
        "algo=trpo",
        "env=pendulum",
        "logger=none",
        "algo.num_workers=1",
        "algo.envs_per_worker=2",
        "algo.frames_per_batch=64",
        "total_frames=64",
        "eval.episodes=1",
    )
    train(trpo, tmp_path / "trpo")
    ckpt = tmp_path / "trpo" / "checkpoints" / "last.pt"
    with pytest.raises(
        ConfigError, match=r"written with algo.name=trpo, this run has algo.name=acer"
    ):
        train(compose_config(*TINY, "env=pendulum", f"resume={ckpt}"), tmp_path / "acer")
