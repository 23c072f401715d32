"""The ATV task's gymnasium side (beta_rl/OffRoad-v0): a map bank shared between instances,
``reset(options=...)``, and one-line errors for a wrongly shaped action."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import beta_rl  # noqa: F401  (registers beta_rl/OffRoad-v0)
from beta_rl.envs import offroad
from beta_rl.envs.offroad import GYM_ID, OffRoadEnv, OffRoadSim
from beta_rl.envs.terrain import load_map
from beta_rl.errors import ConfigError

KMH = 1 / 3.6
STEER, SPEED = math.radians(30), 20 * KMH


def flat_map(tmp_path, value: float) -> str:
    path = tmp_path / f"flat_{value}.npy"
    np.save(path, np.full((40, 40), value, dtype=np.float32))
    return str(path)


def place(sim: OffRoadSim, x: float, y: float, heading: float) -> None:
    """Put every vehicle at (x, y) facing ``heading``, at rest."""
    sim.reset()
    sim.pos[:] = torch.tensor([x, y])
    sim.heading[:] = heading
    sim.hidden.zero_()
    sim.velocity.zero_()


def cruise(sim: OffRoadSim, speed: float) -> None:
    """Put every vehicle at the steady state of driving straight at the command ``speed``."""
    forward = speed * float(sim.model.steady_state_gain()[1, 0])
    velocity = torch.zeros(sim.n, 3)
    velocity[:, 1] = forward
    sim.hidden[:] = sim.model.hidden_from_velocity(velocity)
    sim.velocity[:] = velocity


def circle_fit(xy: np.ndarray) -> tuple[float, np.ndarray]:
    """(radius, centre) of the least-squares circle through points ``[N, 2]`` (Kåsa's fit)."""
    a = np.column_stack([xy, np.ones(len(xy))])
    b, c, d = np.linalg.lstsq(a, -(xy**2).sum(-1), rcond=None)[0]
    centre = -np.array([b, c]) / 2
    return float(np.sqrt(centre @ centre - d)), centre


def test_the_map_bank_is_shared_and_a_seeded_reset_does_not_rebuild_it():
    """One bank per (seed, size, terrain, device), shared by every simulation that uses it, and
    built lazily: a first reset builds only the chunk of maps it draws from."""
    a, b = gym.make(GYM_ID), gym.make(GYM_ID)
    a.reset(seed=917)
    bank = a.unwrapped.sim._bank
    assert bank is not None and int(bank.built.sum()) == 1
    b.reset(seed=917)
    assert b.unwrapped.sim._bank is bank
    a.reset(seed=917)
    assert a.unwrapped.sim._bank is bank
    a.reset(seed=918)
    assert a.unwrapped.sim._bank is not bank  # another seed, another bank ...
    batched = OffRoadEnv(batch_size=[2], seed=917)
    assert batched.sim._bank is bank  # ... the same seed and size, the same bank
    assert OffRoadEnv(batch_size=[2], seed=917, map_bank=16).sim._bank is not bank


def test_a_shared_bank_gives_the_same_episodes_as_a_fresh_one():
    def first_maps(seed: int) -> torch.Tensor:
        env = OffRoadEnv(batch_size=[8], seed=seed, map_bank=256)
        env.reset()
        return env.sim.maps.clone(), env.sim.pos.clone()

    offroad._BANKS.clear()
    fresh = first_maps(11)
    keep = OffRoadEnv(batch_size=[1], seed=12, map_bank=256)  # holds another bank meanwhile
    shared_a = OffRoadEnv(batch_size=[1], seed=11, map_bank=256)  # holds the bank of seed 11
    again = first_maps(11)
    assert shared_a.sim._bank is not keep.sim._bank
    assert torch.equal(fresh[0], again[0]) and torch.equal(fresh[1], again[1])


def test_reset_options_choose_the_map_and_unknown_ones_are_refused(tmp_path):
    env = gym.make(GYM_ID)
    env.reset(seed=0, options={"map": "loop"})
    sim = env.unwrapped.sim
    torch.testing.assert_close(sim.maps[0], load_map("loop"))
    grid = np.full((40, 40), 0.25, dtype=np.float32)
    grid[0] = 1.0
    path = tmp_path / "mine.npy"
    np.save(path, grid)
    obs, _ = env.reset(options={"map": str(path)})
    torch.testing.assert_close(sim.maps[0], load_map(str(path)))
    assert env.observation_space.contains(obs)
    env.reset(options={"map": "crossing"})
    torch.testing.assert_close(sim.maps[0], load_map("crossing"))
    env.reset()  # without the option: the constructor's maps (procedural) again
    assert not any(torch.equal(sim.maps[0], load_map(m)) for m in ("loop", "crossing"))
    fixed = gym.make(GYM_ID, map="forest")
    fixed.reset(seed=0, options={"map": "loop"})
    fixed.reset()
    torch.testing.assert_close(fixed.unwrapped.sim.maps[0], load_map("forest"))

    with pytest.raises(ValueError, match="nope") as err:
        env.reset(options={"nope": 1})
    assert "\n" not in str(err.value) and "map" in str(err.value)
    with pytest.raises(ConfigError, match="nowhere.npy: no such file") as err:
        env.reset(options={"map": "nowhere.npy"})
    assert "\n" not in str(err.value) and "options" in str(err.value)


def test_a_wrongly_shaped_action_gets_one_line_naming_the_shape():
    env = gym.make(GYM_ID, map="loop")
    env.reset(seed=0)
    for bad in (np.zeros(3, np.float32), np.zeros((2, 2), np.float32), np.zeros(1, np.float32)):
        with pytest.raises(ValueError, match=r"expected shape \(2,\)") as err:
            env.step(bad)
        assert "\n" not in str(err.value) and str(bad.shape) in str(err.value)
    sim = OffRoadSim(3, map="loop")
    sim.reset()
    with pytest.raises(ValueError, match=r"expected shape \(3, 2\)") as err:
        sim.step(torch.zeros(2, 2))
    assert "\n" not in str(err.value)
    env.step(np.array([0.1, 3.0], np.float32))  # a right one still works
