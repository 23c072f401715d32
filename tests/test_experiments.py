"""The paper-reproduction presets (`+experiment=...`): composition, budgets, lr draws, one quick sweep."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import beta_rl.conf as conf
import numpy as np
import pytest
from omegaconf import OmegaConf

from beta_rl.report import report
from beta_rl.train import validate
from tests.conftest import compose_config, group_options

PRESETS = {
    "fig4_1": (
        "ac",
        {"env": "mountaincar,pendulum", "dist": "beta,gaussian", "seed": "0,1,2,3,4,5,6,7,8,9"},
    ),
    "fig4_1_tune": (
        "ac",
        {
            "env": "pendulum,mountaincar",
            "+fig4_1_variant": "beta,gaussian_softplus_050,gaussian_softplus_080,"
            "gaussian_tanh_050,gaussian_tanh_080",
            "algo.lr_actor": "0.001,0.003,0.01,0.03,0.1",
            "algo.lr_critic": "0.3,1.0",
            "seed": "100,101,102",
        },
    ),
    "fig4_2_trpo": ("trpo", {"dist": "beta,gaussian", "seed": "0,1,2,3,4,5,6,7,8,9"}),
    "fig4_2_acer": ("acer", {"dist": "beta,gaussian", "seed": "0,1,2,3,4,5,6,7,8,9"}),
    "fig4_3": ("acer", {"replay_ratio": "0.25,1,4", "dist": "beta,gaussian", "seed": "0,1,2,3,4"}),
    "mujoco_ppo": (
        "ppo",
        {
            "env": "hopper,walker2d,halfcheetah,ant,humanoid,inverted_double_pendulum,"
            "inverted_pendulum,swimmer,reacher",
            "dist": "beta,gaussian",
            "seed": "0,1,2,3,4,5,6,7,8,9",
        },
    ),
}


def test_every_preset_is_listed():
    assert group_options("experiment") == sorted(PRESETS)


@pytest.mark.parametrize("name", sorted(PRESETS))
@pytest.mark.parametrize("scale", ["full", "quick"])
def test_presets_compose_validate_and_state_their_grid(name, scale):
    cfg = compose_config(f"+experiment={name}", f"experiment.scale={scale}")
    OmegaConf.resolve(cfg)
    validate(cfg)
    algo, grid = PRESETS[name]
    assert cfg.algo.name == algo
    preset = OmegaConf.load(Path(conf.__file__).parent / "experiment" / f"{name}.yaml")
    params = dict(preset.hydra.sweeper.params)
    for key, values in grid.items():
        assert params[key] == values
    if scale == "full" and name == "fig4_1_tune":
        assert cfg.total_frames == 200_000  # the selection budget, whatever the env's
    elif scale == "full":
        assert cfg.total_frames == cfg.env.total_frames
    else:
        assert cfg.total_frames <= 2000
    if name == "fig4_3":
        assert cfg.env.name == "atv" and cfg.model.name == "conv"


def test_mujoco_ppo_preset_covers_its_nine_tasks():
    """+experiment=mujoco_ppo: every swept task composes and validates at 1M frames with PPO's
    defaults, has its threshold fixed in the preset, and the locomotion tasks report their
    forward velocity (eval/x_velocity, eval/distance)."""
    preset = OmegaConf.load(Path(conf.__file__).parent / "experiment" / "mujoco_ppo.yaml")
    tasks = str(preset.hydra.sweeper.params.env).split(",")
    assert len(tasks) == 9 and set(preset.experiment.thresholds) == set(tasks)
    for task in tasks:
        cfg = compose_config("+experiment=mujoco_ppo", f"env={task}", "dist=gaussian")
        OmegaConf.resolve(cfg)
        validate(cfg)
        assert cfg.env.id.endswith("-v5") and cfg.total_frames == 1_000_000
        assert (cfg.algo.frames_per_batch, cfg.algo.epochs, cfg.algo.minibatch_size) == (
            2048,
            10,
            64,
        )
        assert cfg.dist.clip == "env" and cfg.algo.compile
        locomotion = task not in ("inverted_double_pendulum", "inverted_pendulum", "reacher")
        assert (cfg.env.get("forward_velocity") == "x_velocity") == locomotion, task


def test_acer_presets_draw_the_learning_rate_log_uniformly_from_the_seed():
    cfg = compose_config("+experiment=fig4_2_acer")
    rates = []
    for seed in range(200):  # the interpolation resolves lazily, from the seed of the moment
        cfg.seed = seed
        rates.append(cfg.algo.lr)
    assert all(1e-4 <= r <= 5e-4 for r in rates)
    again = compose_config("+experiment=fig4_2_acer", "seed=7").algo.lr
    assert again == rates[7]
    logs = [(math.log(r) - math.log(1e-4)) / (math.log(5e-4) - math.log(1e-4)) for r in rates]
    assert abs(sum(logs) / len(logs) - 0.5) < 0.07  # uniform in log space
    assert len(set(rates)) == len(rates)


def test_a_quick_preset_sweep_runs_and_reports(main, tmp_path):
    """fig4_1 at experiment.scale=quick, cut to one task and one seed (2 jobs), then the report."""
    sweep = tmp_path / "sweep"
    result = main(
        "-m",
        "+experiment=fig4_1",
        "experiment.scale=quick",
        "logger=csv",
        "algo.num_envs=4",
        "eval.episodes=2",
        "hydra.sweeper.params.env=pendulum",
        "hydra.sweeper.params.seed=0",
        f"hydra.sweep.dir={sweep}",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    runs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(runs) == 2
    png, md = report(sweep)
    table = md.read_text()
    assert png.exists() and "dist=beta" in table and "dist=gaussian" in table


def test_tuned_defaults_follow_the_algo_env_dist_choice_and_yield_to_overrides():
    tuned = Path(conf.__file__).parent / "tuned"
    files = sorted(tuned.glob("ac_*.yaml"))
    assert files
    # The default job's values are conf/algo/ac.yaml's own, so that an edit there reaches it.
    assert not (tuned / "ac_pendulum_beta.yaml").exists()
    for f in files:
        _, env, dist = f.stem.split("_", 2)
        cfg = compose_config(f"env={env}", f"dist={dist}")
        expected = OmegaConf.load(f)
        for group in ("algo", "dist"):
            for key, value in expected.get(group, {}).items():
                assert cfg[group][key] == value, (f.name, group, key)
    # A command-line value wins over the tuned one; another algorithm reads no ac file.
    assert compose_config("algo.lr_actor=0.123").algo.lr_actor == 0.123
    assert "lr_actor" not in compose_config("algo=trpo").algo
    # The tuning protocol's runs start from the groups' values, not from earlier winners: a key
    # that a tuned file sets and the grid does not (MountainCar Beta's normalize_advantage) keeps
    # its group default there, and so do the settings that beta-rl-report --tuning recomposes.
    tuned_mc = compose_config("env=mountaincar")
    assert tuned_mc.algo.normalize_advantage is True and tuned_mc.algo.lr_critic == 0.3
    grid = compose_config("env=mountaincar", "+fig4_1_variant=beta", "+experiment=fig4_1_tune")
    assert grid.algo.normalize_advantage is False and grid.algo.lr_critic == 1.0
    assert grid.algo.lr_actor == compose_config("env=mountaincar", "~tuned").algo.lr_actor


def test_tuning_table_picks_the_best_mean_final_return(main, tmp_path):
    def sweep(name, seed):
        result = main(
            "-m",
            "algo.lr_actor=0.1,0.000001",
            f"seed={seed}",
            "total_frames=640",
            "logger=csv",
            "algo.num_envs=32",
            "eval.episodes=2",
            "eval.interval_frames=160",
            f"hydra.sweep.dir={tmp_path / name}",
            cwd=tmp_path,
        )
        assert result.returncode == 0, result.stderr[-3000:]
        return tmp_path / name

    first, more = sweep("first", 100), sweep("more", 101)
    from beta_rl.report import export_curves, final_return, tuning

    runs = defaultdict(list)
    for p in [*first.iterdir(), *more.iterdir()]:
        if p.is_dir():
            runs[OmegaConf.load(p / ".hydra" / "config.yaml").algo.lr_actor].append(final_return(p))
    table = tuning([first, more], write=tmp_path / "tuned")
    winner = max(runs, key=lambda lr: np.mean(runs[lr]))
    loser = min(runs, key=lambda lr: np.mean(runs[lr]))
    assert f"| ac | pendulum | beta | **lr_actor={winner} lr_critic=" in table
    assert table.count("**") == 4  # one winner: its settings and its score in bold
    assert table.count("| 100,101 |") == 2
    written = OmegaConf.load(tmp_path / "tuned" / "ac_pendulum_beta.yaml")
    assert written.algo.lr_actor == winner
    # The committed record of a sweep (its curves CSV) stands for it: seeds can be added later.
    csv = export_curves(first, tmp_path / "first.csv")
    assert tuning([csv, more]) == tuning([first, more])
    with pytest.raises(
        KeyError,
        match=r"seed 100 of lr_actor=\S+ lr_critic=1.0 normalize_advantage=False is in two",
    ):
        tuning([first, csv])
    # A setting that lacks a seed the others have (a run that did not finish) cannot win.
    for p in more.iterdir():
        if p.is_dir() and OmegaConf.load(p / ".hydra" / "config.yaml").algo.lr_actor == winner:
            (p / "summary.json").unlink()
            (p / "learning_curve.png").unlink()  # also the marker of runs older than the summary
    table = tuning([csv, more])
    assert f"| **lr_actor={loser} lr_critic=1.0 normalize_advantage=False** | 100,101 |" in table
    assert f"| lr_actor={winner} lr_critic=1.0 normalize_advantage=False | 100 |" in table
