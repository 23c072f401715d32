"""The off-road ATV task (thesis §4.3): checkers, dynamics, local map, terrain, files, runs."""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import beta_rl  # noqa: F401  (registers beta_rl/OffRoad-v0)
from beta_rl import build
from beta_rl.envs import make_env
from beta_rl.envs.offroad import GYM_ID, OffRoadEnv, OffRoadSim
from beta_rl.envs.terrain import BUNDLED_MAPS, TerrainConfig, load_map, procedural_maps
from beta_rl.envs.vehicle import VehicleModel
from beta_rl.errors import ConfigError
from beta_rl.loggers import read_metrics
from tests.conftest import compose_config, run_cli

KMH = 1 / 3.6


def map_file(tmp_path, grid: np.ndarray, name: str = "map.npy") -> str:
    """Save ``grid`` (indexed [row from north, col]) as a map file."""
    path = tmp_path / name
    np.save(path, grid.astype(np.float32))
    return str(path)


def place(sim: OffRoadSim, x: float, y: float, heading: float) -> None:
    sim.pos[:] = torch.tensor([x, y])
    sim.heading[:] = heading
    sim.hidden.zero_()
    sim.velocity.zero_()


# -- checkers ------------------------------------------------------------------------------------
def test_torchrl_check_env_specs():
    check_env_specs(OffRoadEnv(batch_size=[4], seed=0))


def test_gymnasium_check_env():
    env = gym.make(GYM_ID)
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (6,) and obs["local_map"].shape == (1, 20, 20)
    assert env.spec.max_episode_steps == 100


def test_gymnasium_make_with_module_prefix_registers_the_task():
    """Other libraries reach the task with gymnasium's "module:id" form, importing nothing."""
    code = (
        "import gymnasium as gym; e = gym.make('beta_rl:beta_rl/OffRoad-v0'); "
        "o, _ = e.reset(seed=0); print(sorted(o))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "['local_map', 'observation']" in out.stdout


# -- dynamics --------------------------------------------------------------------------------------
def test_identified_model_steady_state_gains():
    model = VehicleModel(drift=True)
    gain = model.steady_state_gain()
    assert gain[1, 0] == pytest.approx(0.863, abs=5e-4)
    assert gain[2, 1] == pytest.approx(-0.943, abs=5e-4)
    # ... and by simulation: hold a command for 50 s of sub-steps (model units: cm/s, deg/s).
    u = torch.tensor([[300.0, 20.0]])
    hidden = torch.zeros(1, 4)
    for _ in range(250):
        vel, hidden = model.rollout(hidden, u)
    assert vel[0, -1, 1] * 100 / 300 == pytest.approx(0.863, abs=1e-3)
    # The map-frame yaw rate is −y₃ (rad/s): +0.943 × the command.
    assert vel[0, -1, 2] * (180 / math.pi) / 20 == pytest.approx(0.943, abs=1e-3)


def test_straight_driving_covers_the_distance_the_gain_predicts(tmp_path):
    grid = np.full((40, 40), 0.5)
    sim = OffRoadSim(1, map=map_file(tmp_path, grid), process_noise=0.0)
    sim.reset()
    place(sim, 1.0, 10.0, 0.0)
    v, commands = 6 * KMH, 50
    for _ in range(commands):
        sim.step(torch.tensor([[0.0, v]]))
    n, pole, gain = commands * 8, 0.9519, 0.04152 / (1 - 0.9519)
    expected = gain * v * 0.025 * (n - (1 - pole**n) / (1 - pole))  # first-order lag from rest
    assert sim.pos[0, 0].item() - 1.0 == pytest.approx(expected, rel=1e-4)
    assert sim.pos[0, 1].item() == pytest.approx(10.0, abs=1e-5)
    assert sim.heading[0].item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, math.pi, -math.pi / 2])
def test_positive_steering_turns_counter_clockwise(heading):
    sim = OffRoadSim(1, map="loop", process_noise=0.0)
    sim.reset()
    place(sim, 10.0, 10.0, heading)
    for _ in range(8):
        sim.step(torch.tensor([[math.radians(20), 10 * KMH]]))
    turned = (sim.heading[0].item() - heading + math.pi) % (2 * math.pi) - math.pi
    assert turned > 0.2
    # The vehicle ends up to the left of its initial heading.
    d = sim.pos[0] - torch.tensor([10.0, 10.0])
    left = torch.tensor([-math.sin(heading), math.cos(heading)])
    assert float(d @ left) > 0.05


def test_out_of_bound_actions_are_clipped_and_nan_is_refused():
    a = OffRoadEnv(batch_size=[2], seed=3, process_noise=0.0)
    b = OffRoadEnv(batch_size=[2], seed=3, process_noise=0.0)
    ta, tb = a.reset(), b.reset()
    ta["action"] = torch.tensor([[5.0, 100.0], [-5.0, -3.0]])
    tb["action"] = torch.tensor([[math.radians(30), 40 * KMH], [-math.radians(30), 6 * KMH]])
    ra, rb = a.step(ta), b.step(tb)
    torch.testing.assert_close(ra["next", "observation"], rb["next", "observation"])
    torch.testing.assert_close(ra["next", "reward"], rb["next", "reward"])
    assert torch.equal(ra["action"], ta["action"])  # the stored action stays unclipped
    ta["action"] = torch.tensor([[0.0, float("nan")], [0.0, 2.0]])
    with pytest.raises(ValueError, match="NaN"):
        a.step(ta)
    env = gym.make(GYM_ID)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 2.0], dtype=np.float32))


def test_batched_and_gymnasium_envs_agree():
    """Same seed, same map, same actions: the same rewards in both versions."""
    batched = OffRoadEnv(batch_size=[1], seed=7, map="crossing")
    td = batched.reset()
    single = gym.make(GYM_ID, map="crossing")
    obs, _ = single.reset(seed=7)
    np.testing.assert_allclose(td["observation"][0].numpy(), obs["observation"], atol=1e-6)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        action = torch.rand(1, 2, generator=gen) * torch.tensor([1.0, 10.0]) - torch.tensor(
            [0.5, 0]
        )
        td["action"] = action
        out = batched.step(td)
        obs, reward, terminated, _, _ = single.step(action[0].numpy())
        assert out["next", "reward"].item() == pytest.approx(reward, abs=1e-5)
        np.testing.assert_allclose(out["next", "local_map"][0].numpy(), obs["local_map"], atol=1e-6)
        if terminated:
            break
        td = out["next"].clone()


# -- local map -------------------------------------------------------------------------------------
@pytest.mark.parametrize("degrees", [0, 90, 180, 270])
def test_a_cell_ahead_left_appears_ahead_left(tmp_path, degrees):
    """A marked cell 3.25 m ahead and 2.25 m to the left lands on view pixel (row 13, col 5):
    above the vehicle (bottom centre) and left of the centre line, whatever the heading."""
    grid = np.zeros((40, 40))
    row, col = 20, 24  # cell centre (x, y) = (12.25, 19.75 - 0.5·20) = (12.25, 9.75)
    grid[row, col] = 1.0
    sim = OffRoadSim(1, map=map_file(tmp_path, grid), process_noise=0.0)
    sim.reset()
    mark = torch.tensor([(col + 0.5) * 0.5, (39 - row + 0.5) * 0.5])
    th = math.radians(degrees)
    fwd, left = (
        torch.tensor([math.cos(th), math.sin(th)]),
        torch.tensor([-math.sin(th), math.cos(th)]),
    )
    pos = mark - 3.25 * fwd - 2.25 * left
    place(sim, float(pos[0]), float(pos[1]), th)
    view = sim.local_map()[0, 0]
    expected = torch.zeros(20, 20)
    expected[13, 5] = 1.0
    torch.testing.assert_close(view, expected, atol=1e-4, rtol=0)


def test_local_map_outside_the_map_is_the_worst_value():
    sim = OffRoadSim(1, map="loop")
    sim.reset()
    place(sim, 1.0, 10.0, math.pi)  # 1 m from the west edge, facing west
    view = sim.local_map()[0, 0]
    assert torch.all(view[:17] == -1.0)  # rows more than 1.25 m ahead lie beyond the edge
    assert view[-1].max() > -1.0


# -- terrain, seeds, rewards -----------------------------------------------------------------------
def test_same_seed_same_maps_and_trajectories_other_seed_other_maps():
    def rollout(seed):
        env = OffRoadEnv(batch_size=[3], seed=seed)
        gen = torch.Generator().manual_seed(1)
        td, rewards = env.reset(), []
        maps = env.sim.maps.clone()
        for _ in range(30):
            td["action"] = env.action_spec.space.low + torch.rand(3, 2, generator=gen) * (
                env.action_spec.space.high - env.action_spec.space.low
            )
            out, td = env.step_and_maybe_reset(td)
            rewards.append(out["next", "reward"])
        return maps, torch.cat(rewards)

    m1, r1 = rollout(5)
    m2, r2 = rollout(5)
    m3, r3 = rollout(6)
    assert torch.equal(m1, m2) and torch.equal(r1, r2)
    assert not torch.equal(m1, m3)


def test_procedural_maps_have_trails_rough_ground_and_obstacles():
    cfg = TerrainConfig()
    maps = procedural_maps(16, torch.Generator().manual_seed(0), cfg)
    assert maps.shape == (16, 40, 40)
    flat = maps.view(16, -1)
    assert ((flat >= 0.99).float().mean(-1) > 0.1).all()  # a trail in every map
    assert ((flat <= -0.99).any(-1)).all()  # obstacles in every map
    rough = flat[(flat > cfg.rough_low) & (flat < cfg.rough_high)]
    assert rough.numel() > 0.3 * flat.numel()


def test_starts_on_a_trail_heading_along_it():
    env = OffRoadEnv(batch_size=[64], seed=0)
    env.reset()
    sim = env.sim
    from beta_rl.envs.terrain import sample_points

    here = sample_points(sim._grid, sim.pos.view(-1, 1, 2), sim.size)[:, 0]
    ahead = sim.pos + 1.5 * torch.stack([sim.heading.cos(), sim.heading.sin()], -1)
    there = sample_points(sim._grid, ahead.view(-1, 1, 2), sim.size)[:, 0]
    cell = (sim.pos / sim.terrain.cell_size).long()
    start = sim.maps[torch.arange(64), cell[:, 1], cell[:, 0]]
    assert (start >= 0.9).all()  # every start cell is among its map's best (trail: 1.0)
    # Jittered within its cell, a start near a trail's edge reads some rough ground bilinearly.
    assert here.mean() > 0.85
    assert (there > 0.7).float().mean() > 0.9


def test_a_trail_pays_more_per_metre_than_rough_ground(tmp_path):
    rewards = {}
    for name, value in (("trail", 1.0), ("rough", 0.2)):
        sim = OffRoadSim(
            1, map=map_file(tmp_path, np.full((40, 40), value), f"{name}.npy"), process_noise=0.0
        )
        sim.reset()
        place(sim, 2.0, 10.0, 0.0)
        total = sum(float(sim.step(torch.tensor([[0.0, 5.0]]))[0]) for _ in range(10))
        rewards[name] = total / (sim.pos[0, 0].item() - 2.0)
    assert rewards["trail"] > rewards["rough"] + 0.7
    assert rewards["trail"] == pytest.approx(1.0, abs=0.1)


def test_leaving_the_map_terminates_with_the_penalty_and_time_truncates():
    sim = OffRoadSim(1, map="loop", process_noise=0.0, exit_penalty=5.0, max_episode_steps=3)
    sim.reset()
    place(sim, 0.1, 10.0, math.pi)
    reward, terminated, truncated = sim.step(torch.tensor([[0.0, 10.0]]))
    assert terminated.item() and not truncated.item() and reward.item() < -4.5
    sim.reset()
    place(sim, 10.0, 10.0, 0.0)
    flags = [sim.step(torch.tensor([[0.3, 2.0]]))[1:] for _ in range(3)]
    assert [bool(t) for _, t in flags] == [False, False, True]
    assert not any(bool(term) for term, _ in flags)


def test_partial_reset_touches_only_the_reset_vehicles():
    env = OffRoadEnv(batch_size=[4], seed=0)
    td = env.reset()
    td["action"] = env.action_spec.rand()
    td = env.step(td)["next"]
    before = env.sim.maps.clone(), env.sim.pos.clone()
    td["_reset"] = torch.tensor([[True], [False], [False], [True]])
    out = env.reset(td)
    maps, pos = before
    assert torch.equal(env.sim.maps[1:3], maps[1:3]) and torch.equal(env.sim.pos[1:3], pos[1:3])
    assert not torch.equal(env.sim.maps[0], maps[0])
    torch.testing.assert_close(out["observation"][1:3], td["observation"][1:3])
    torch.testing.assert_close(out["observation"][[0, 3]], env.sim.state()[[0, 3]])


# -- map files ---------------------------------------------------------------------------------------
def test_bundled_maps_load():
    for name in BUNDLED_MAPS:
        grid = load_map(name)
        assert grid.shape == (40, 40) and grid.max() == pytest.approx(1.0, abs=1e-3)


def test_png_map_is_read_north_up(tmp_path):
    image = np.zeros((40, 40), dtype=np.uint8)
    image[0, :] = 255  # the picture's top row: the map's north edge
    path = tmp_path / "north.png"
    imageio.imwrite(path, image)
    grid = load_map(str(path))
    assert torch.all(grid[39] == 1.0) and torch.all(grid[:39] == -1.0)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: np.save(p / "m.npy", np.zeros((30, 40))), "shape"),
        (lambda p: np.save(p / "m.npy", np.full((40, 40), np.nan)), "NaN"),
        (lambda p: np.save(p / "m.npy", np.full((40, 40), 3.0)), "allowed: finite values"),
        (lambda p: (p / "m.npy").write_bytes(b"not a numpy file"), "cannot be read"),
        (
            lambda p: imageio.imwrite(
                p / "m.png",
                np.dstack([np.zeros((40, 40), np.uint8)] * 2 + [np.full((40, 40), 9, np.uint8)]),
            ),
            "colour",
        ),
        (lambda p: (p / "m.txt").write_text("1 2 3"), "not a bundled map"),
        (lambda p: None, "no such file"),
    ],
)
def test_bad_map_files_get_one_line_errors(tmp_path, make, match):
    make(tmp_path)
    files = [f for f in tmp_path.iterdir() if f.name.startswith("m.")]
    spec = str(files[0]) if files else str(tmp_path / "missing.npy")
    with pytest.raises(ConfigError, match=match) as err:
        load_map(spec)
    assert "\n" not in str(err.value) and "env.kwargs.map=" in str(err.value)


# -- rendering -------------------------------------------------------------------------------------
def test_rgb_array_frames_show_the_vehicle_and_its_path():
    env = gym.make(GYM_ID, render_mode="rgb_array", map="loop")
    env.reset(seed=0)
    first = env.render()
    for _ in range(5):
        env.step(np.array([0.2, 3.0], dtype=np.float32))
    later = env.render()
    assert first.shape == later.shape == (320, 320, 3) and first.dtype == np.uint8
    red = (later[..., 0] > 200) & (later[..., 1] < 60)
    blue = (later[..., 2] > 200) & (later[..., 0] < 60)
    assert red.sum() > 20 and blue.sum() > 10 and not np.array_equal(first, later)


# -- the task in the training stack ---------------------------------------------------------------
def test_make_env_builds_the_batched_task_and_checks_its_kwargs():
    env = build.env_factory(compose_config("env=atv"))(5, seed=0)
    assert isinstance(env.base_env, OffRoadEnv) and env.batch_size == torch.Size([5])
    td = env.rollout(3)
    assert "episode_reward" in td["next"].keys()  # noqa: SIM118
    bad = build.env_factory(compose_config("env=atv", "env.kwargs.max_speed_kmh=3"))
    with pytest.raises(ConfigError, match="env.kwargs"):
        bad(1, seed=0)


@pytest.mark.slow
def test_acer_and_trpo_run_end_to_end_on_atv(tmp_path):
    """`beta-rl algo=acer dist=beta env=atv replay_ratio=4` and `beta-rl algo=trpo env=atv`
    (tiny budgets) train, evaluate, checkpoint and save an evaluation GIF."""
    common = ("env=atv", "logger=csv", "eval.episodes=2", "algo.num_workers=1")
    runs = {
        "acer": (
            "algo=acer",
            "dist=beta",
            "replay_ratio=4",
            "total_frames=400",
            "algo.envs_per_worker=4",
            "algo.replay_start_frames=0",
            "eval.video=true",
        ),
        "trpo": (
            "algo=trpo",
            "total_frames=400",
            "algo.frames_per_batch=200",
            "algo.envs_per_worker=4",
            "model=mlp",
        ),
    }
    for name, args in runs.items():
        run_dir = tmp_path / name
        result = run_cli(*common, *args, f"hydra.run.dir={run_dir}", cwd=tmp_path, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        series = read_metrics(run_dir)
        assert series["train/frames"][-1][1] == 400 and "eval/return" in series
        assert (run_dir / "checkpoints" / "last.pt").exists()
    assert (tmp_path / "acer" / "eval.gif").stat().st_size > 1000
    # The rollout picture of trained checkpoints (one row per run).
    from beta_rl.envs.offroad_rollouts import atv_rollouts

    out = atv_rollouts(
        [tmp_path / "acer", tmp_path / "trpo"], tmp_path / "rollouts.png", episodes=1
    )
    assert out.stat().st_size > 10_000


def test_atv_config_errors():
    """What a run checks before it writes anything (preflight), and the networks' own check."""
    from beta_rl.models import Networks
    from beta_rl.train import preflight

    for args, match in (
        (("algo=ac", "env=atv"), "algo=ac with env=atv"),
        (("algo=acer", "env=atv", "env.kwargs.map=nowhere.npy"), "nowhere.npy: no such file"),
    ):
        with pytest.raises(ConfigError, match=match):
            preflight(compose_config(*args, "logger=none"))
    env = make_env("Pendulum-v1", envs=1, seed=0)
    with pytest.raises(ConfigError, match="model=conv needs an image"):
        Networks(env.observation_spec, "conv")
    env.close()
