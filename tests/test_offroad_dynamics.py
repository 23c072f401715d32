"""The ATV task's dynamics as in the author's simulator: steering through the measured forward
speed, the acceleration penalty on the map-frame velocity vector, and per-sub-step process noise
(thesis §4.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import beta_rl  # noqa: F401  (registers beta_rl/OffRoad-v0)
from beta_rl.envs.offroad import OffRoadSim
from beta_rl.envs.vehicle import VehicleModel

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


# -- steering → yaw-rate command through the measured forward speed --------------------------------
def test_full_steering_at_20_kmh_drives_the_authors_circle(tmp_path):
    """30° at 20 km/h settles at 0.863 · 5.56 = 4.79 m/s and 0.943 · 4.79 · tan 30° / 2 = 1.305
    rad/s: a circle of 3.67 m (with the commanded speed it was 1.512 rad/s and 3.17 m)."""
    sim = OffRoadSim(1, map=flat_map(tmp_path, 0.5), process_noise=0.0)
    place(sim, 10.0, 10.0 - 3.67, 0.0)
    action = torch.tensor([[STEER, SPEED]])
    for _ in range(40):  # 8 s: both channels settle (poles 0.952 per sub-step)
        sim.step(action)
    points = []
    for _ in range(48):  # two turns (4.8 s each)
        sim.step(action)
        points.append(sim.pos[0].numpy().astype(np.float64))
    radius, _ = circle_fit(np.array(points))
    assert radius == pytest.approx(3.67, rel=0.05)
    forward, yaw_rate = float(sim.velocity[0, 1]), float(sim.velocity[0, 2])
    assert forward == pytest.approx(0.863 * SPEED, rel=2e-3)
    assert yaw_rate == pytest.approx(0.943 * forward * math.tan(STEER) / 2.0, rel=2e-3)
    assert yaw_rate == pytest.approx(1.305, abs=0.005)
    assert forward / yaw_rate == pytest.approx(radius, rel=0.01)


@pytest.mark.parametrize("drift", [False, True])
def test_the_closed_form_matches_a_sub_step_loop_on_the_measured_speed(drift):
    """VehicleModel.drive against the plain recursion of the published simulator: at each
    sub-step the yaw-rate command is the current output's forward speed × tan δ / wheelbase."""
    from beta_rl.envs.vehicle import A, B, C, D

    model = VehicleModel(drift=drift)
    gen = torch.Generator().manual_seed(0)
    hidden = torch.randn(16, 4, generator=gen) * torch.tensor([20.0, 3000.0, 300.0, 300.0])
    steer = (torch.rand(16, generator=gen) - 0.5) * 1.0
    speed = 2 + 9 * torch.rand(16, generator=gen)
    vel, after = model.drive(hidden, steer, speed)
    a, b, c, d = (torch.tensor(m, dtype=torch.float64) for m in (A, B, C, D))
    if not drift:
        a[0, 0], c[0, 0], d[0, 1] = 0.0, 0.0, 0.0
    x = hidden.double()
    for k in range(9):
        forward = x @ c[1]  # cm/s: D has no forward entry, so the output is C x
        u = torch.stack([speed.double() * 100, forward / 100 * torch.tan(steer.double()) / 2.0], -1)
        u[:, 1] *= 180 / math.pi
        y = x @ c.T + u @ d.T
        expected = torch.stack([y[:, 0] / 100, y[:, 1] / 100, -y[:, 2] * math.pi / 180], -1)
        torch.testing.assert_close(vel[:, k].double(), expected, rtol=1e-4, atol=1e-4)
        if k < 8:
            x = x @ a.T + u @ b.T
    torch.testing.assert_close(after.double(), x, rtol=1e-4, atol=1e-2)


def test_a_vehicle_at_rest_does_not_turn_before_it_moves():
    """One sub-step per command: during the first sub-step the vehicle is at rest, so its
    yaw-rate command is 0 and it leaves the sub-step with no yaw rate (it had 1.4e-3 rad/s from
    the commanded speed); once moving, it turns."""
    sim = OffRoadSim(1, map="loop", process_noise=0.0, substeps=1)
    place(sim, 10.0, 10.0, 0.0)
    sim.step(torch.tensor([[STEER, SPEED]]))
    assert float(sim.velocity[0, 1]) > 0.2  # it moves forward ...
    assert float(sim.velocity[0, 2]) == 0.0  # ... but has not started to turn
    assert float(sim.heading[0]) == 0.0
    sim.step(torch.tensor([[STEER, SPEED]]))
    assert float(sim.velocity[0, 2]) > 0.0


# -- the acceleration penalty on the map-frame velocity vector -------------------------------------
def test_acceleration_penalty_counts_the_centripetal_part(tmp_path):
    """On a map of traversability 0 and without the low-speed penalty the reward is minus the
    acceleration penalty c · Σ |Δv| / dt: on a steady circle |Δv| / dt = v · ω per sub-step
    (centripetal), on a straight line at constant speed 0."""
    c = 0.0005
    sim = OffRoadSim(
        1,
        map=flat_map(tmp_path, 0.0),
        process_noise=0.0,
        low_speed_penalty=0.0,
        accel_penalty=c,
    )
    place(sim, 10.0, 10.0 - 3.67, 0.0)
    action = torch.tensor([[STEER, SPEED]])
    for _ in range(40):
        sim.step(action)
    forward, yaw_rate = float(sim.velocity[0, 1]), float(sim.velocity[0, 2])
    reward = float(sim.step(action)[0][0])
    dv = 2 * forward * math.sin(yaw_rate * 0.025 / 2)  # the chord between sub-step velocities
    assert reward == pytest.approx(-8 * c * dv / 0.025, rel=1e-3)
    assert reward == pytest.approx(-8 * c * 4.794 * 1.305, rel=0.01)  # -0.025 per command

    place(sim, 2.0, 10.0, 0.3)
    cruise(sim, 10 * KMH)
    rewards = [float(sim.step(torch.tensor([[0.0, 10 * KMH]]))[0][0]) for _ in range(3)]
    assert max(abs(r) for r in rewards) < 1e-6


def test_acceleration_penalty_counts_every_sub_step_transition(tmp_path):
    """Speeding up from rest in a straight line: Σ |Δv| over the sub-steps telescopes to the
    speed reached after the last one, the changes between one command's last sub-step and the
    next one's first included (each counted once)."""
    c = 0.0005
    sim = OffRoadSim(
        1,
        map=flat_map(tmp_path, 0.0),
        process_noise=0.0,
        low_speed_penalty=0.0,
        accel_penalty=c,
    )
    place(sim, 2.0, 10.0, 0.0)
    total = sum(float(sim.step(torch.tensor([[0.0, 10 * KMH]]))[0][0]) for _ in range(5))
    n, pole, gain = 5 * 8, 0.9519, 0.04152 / (1 - 0.9519)  # first-order lag from rest
    reached = gain * (1 - pole**n) * 10 * KMH
    assert total == pytest.approx(-c * reached / 0.025, rel=1e-4)


@pytest.mark.parametrize("drift", [False, True])
def test_acceleration_penalty_is_the_change_of_the_map_frame_velocity(tmp_path, drift):
    """From arbitrary states (slide velocity included with ``drift``): the penalty is
    c · Σ_k |v_(k+1) − v_k| / dt, v_k the body velocity of sub-step k rotated by its heading."""
    c, n = 0.0005, 6
    sim = OffRoadSim(
        n,
        map=flat_map(tmp_path, 0.0),
        process_noise=0.0,
        low_speed_penalty=0.0,
        accel_penalty=c,
        drift=drift,
    )
    sim.reset()
    gen = torch.Generator().manual_seed(3)
    sim.pos[:] = 10.0
    sim.heading[:] = (torch.rand(n, generator=gen) - 0.5) * 6
    velocity = torch.rand(n, 3, generator=gen) * torch.tensor([0.5, 8.0, 2.0])
    sim.hidden[:] = sim.model.hidden_from_velocity(velocity)
    action = torch.stack([(torch.rand(n, generator=gen) - 0.5), 1.7 + 9 * torch.rand(n)], -1)
    hidden, heading = sim.hidden.clone(), sim.heading.clone()
    reward = sim.step(action)[0]
    vel, _ = sim.model.drive(hidden, action[:, 0], action[:, 1])
    vel = vel.double()
    theta = heading.double().unsqueeze(-1) + torch.cat(
        [torch.zeros(n, 1, dtype=torch.float64), torch.cumsum(vel[:, :-1, 2], -1) * 0.025], -1
    )
    f, s = vel[..., 1], vel[..., 0]
    v = torch.stack([f * theta.cos() - s * theta.sin(), f * theta.sin() + s * theta.cos()], -1)
    expected = -c * (v[:, 1:] - v[:, :-1]).norm(dim=-1).sum(-1) / 0.025
    torch.testing.assert_close(reward.double(), expected, rtol=1e-4, atol=1e-6)


# -- N(1, σ) per sub-step and per map axis ---------------------------------------------------------
@pytest.mark.parametrize("substeps", [1, 8])
def test_process_noise_is_drawn_per_sub_step_on_each_map_axis(tmp_path, substeps):
    """Driving straight at constant speed, 4096 vehicles, one command: the noise on each
    sub-step's displacement along a map axis has relative std σ = 0.02, independent between
    sub-steps (the command's displacement: σ/√K) and between the axes (sideways jitter when the
    heading is not along an axis; none was drawn on the body velocities' sideways part)."""
    sigma, n, speed = 0.02, 4096, 20 * KMH
    sim = OffRoadSim(n, map=flat_map(tmp_path, 0.5), process_noise=sigma, substeps=substeps)
    sim.seed(0)
    expected = sigma / math.sqrt(substeps)

    place(sim, 5.0, 10.0, 0.0)  # heading east: only the x axis carries velocity
    cruise(sim, speed)
    sim.step(torch.tensor([0.0, speed]).expand(n, 2))
    d = (sim.pos - torch.tensor([5.0, 10.0])).double()
    assert (d[:, 0].std() / d[:, 0].mean()).item() == pytest.approx(expected, rel=0.05)
    assert d[:, 1].abs().max().item() < 1e-6
    assert float(sim.heading.abs().max()) == 0.0  # the yaw rate is not perturbed

    place(sim, 5.0, 5.0, math.pi / 4)  # heading north-east: both axes carry velocity
    cruise(sim, speed)
    sim.step(torch.tensor([0.0, speed]).expand(n, 2))
    d = (sim.pos - torch.tensor([5.0, 5.0])).double()
    along = (d[:, 0] + d[:, 1]) / math.sqrt(2)
    left = (d[:, 1] - d[:, 0]) / math.sqrt(2)
    # along = v·dt·Σ(1 + σ(ε_x + ε_y)/2), left = v·dt·Σ σ(ε_y − ε_x)/2: both σ/√(2K) relative.
    assert (along.std() / along.mean()).item() == pytest.approx(expected / math.sqrt(2), rel=0.05)
    assert (left.std() / along.mean()).item() == pytest.approx(expected / math.sqrt(2), rel=0.05)
    assert abs(left.mean().item()) < 4 * left.std().item() / math.sqrt(n)
    assert abs(torch.corrcoef(d.T)[0, 1].item()) < 0.1  # the axes' noises are independent
