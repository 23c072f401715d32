"""The off-road ATV driving task (thesis §4.3): a batch of vehicles simulated as tensors.

Each vehicle drives on its own 20 m × 20 m traversability map (a 40 × 40 grid of 0.5 m cells).
An action is (steering angle in rad, forward-speed command in m/s), bounded by [−30°, +30°] and
[6, 40] km/h and held for 0.2 s (5 Hz). Within that control period, 8 sub-steps of 0.025 s:
bicycle kinematics turn the steering into a yaw-rate command with the vehicle's *measured* forward
speed (so a vehicle at rest does not turn), the identified linear model of a real ATV
(:mod:`beta_rl.envs.vehicle`) turns the commands into body velocities, and a unicycle model
integrates the pose. As in the published simulator (``gym_offroad_nav``), the process noise is
multiplicative, N(1, ``process_noise``) drawn per sub-step on each map-frame velocity component
(ẋ, ẏ) that moves the vehicle; the yaw rate and the model's state are not perturbed. Actions
outside the bounds are clipped to the physical limits (so a policy's stored action may lie outside
them, §3.2's approach 1); a NaN action or one of the wrong shape raises a one-line ``ValueError``.

Observation:

* ``observation``: 6 numbers of order 1, (x / 10 m − 1, y / 10 m − 1, θ / π, v_slide / v_max,
  v_forward / v_max, ω / π rad/s), with v_max the speed bound (40 km/h);
* ``local_map``: ``[1, 20, 20]``, the terrain in front of the vehicle rotated into its frame (0.5 m
  pixels, 10 m ahead and 5 m to either side; the vehicle at the bottom centre facing up, its left
  on the image's left), sampled bilinearly; the worst traversability outside the map.

Reward, per sub-step: the distance travelled × the traversability at the sub-step's midpoint
(bilinear), minus ``low_speed_penalty · exp(−low_speed_decay · speed)`` and
``accel_penalty · |Δv| / dt``, v the velocity vector in the map frame (so turning costs too,
through the centripetal part: v·ω on a steady circle), as in the published simulator. Leaving
the map terminates the episode and costs ``exit_penalty``; ``max_episode_steps`` commands (100:
20 s) truncate it.

:class:`OffRoadEnv` is the batched TorchRL environment (``batch_size=[B]``, any device, per-vehicle
resets); :class:`OffRoadGymEnv` is the one-vehicle gymnasium version, registered as
``beta_rl/OffRoad-v0`` once both :mod:`beta_rl` and gymnasium are imported
(``gymnasium.make("beta_rl:beta_rl/OffRoad-v0")`` imports beta_rl first). Both run the same
:class:`OffRoadSim`.
"""

from __future__ import annotations

import contextlib
import math
import os
import weakref
from collections.abc import Mapping
from dataclasses import fields
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from beta_rl.arguments import OFFROAD_ID
from beta_rl.envs.terrain import (
    TerrainConfig,
    load_map,
    map_parameters,
    padded,
    procedural_maps,
    render_maps,
    sample_grid,
    sample_points,
)
from beta_rl.envs.vehicle import VehicleModel
from beta_rl.errors import ConfigError
from beta_rl.threads import one_thread

__all__ = ["GYM_ID", "MapBank", "OffRoadEnv", "OffRoadGymEnv", "OffRoadSim", "render_frame"]

GYM_ID = OFFROAD_ID
_KMH = 1 / 3.6


def _padded_symmetries(cells: int, device: torch.device) -> torch.Tensor:
    """[8, (cells+2)²]: flat-index permutations of the 8 symmetries of a padded square grid."""
    grid = torch.arange((cells + 2) ** 2, device=device).view(cells + 2, cells + 2)
    return torch.stack([torch.rot90(g, r).reshape(-1) for g in (grid, grid.T) for r in range(4)])


def _start_cells(terrain: TerrainConfig, margin: float, device: torch.device) -> torch.Tensor:
    """[cells²]: the cells whose centre is at least ``margin`` from the map's edges."""
    centres = (torch.arange(terrain.cells, device=device) + 0.5) * terrain.cell_size
    inner = (centres >= margin) & (centres <= terrain.size - margin)
    return (inner.view(-1, 1) & inner.view(1, -1)).reshape(-1)


def _start_cdf(
    maps: torch.Tensor, start_cells: torch.Tensor, terrain: TerrainConfig
) -> torch.Tensor:
    """[N, cells²]: the cumulative count of each map's start cells (its best cells among
    ``start_cells``, within 5% of the value range of the best)."""
    flat = maps.reshape(maps.shape[0], -1).masked_fill(~start_cells, -math.inf)
    best = flat.amax(-1, keepdim=True)
    tol = 0.05 * (terrain.trail_value - terrain.obstacle_value)
    return (flat >= best - tol).float().cumsum(-1)


#: The banks alive in this process, by (seed, size, terrain, start margin, device): a bank lives
#: while a simulation holds it, so simulations with the same seed and parameters share one.
_BANKS: weakref.WeakValueDictionary[tuple, MapBank] = weakref.WeakValueDictionary()


class MapBank:
    """A bank of ``size`` procedural maps drawn from a seed, padded and in the square's 8
    orientations (row 8·m + s: map m under symmetry s), with each map's start-cell CDF.

    Shared through :meth:`get` by every simulation with the same (seed, size, terrain, start
    margin, device), and read-only to them. Built lazily, ``CHUNK`` maps at a time, when a reset
    first draws from them; chunk c comes from its own generator seeded by (seed, c), so the bank
    does not depend on the order its chunks were drawn in. A build renders the chunks a reset
    needs, topped up with unbuilt ones to double the bank (1, 2, 4, ... chunks), in one call. A
    one-vehicle environment's first reset builds 64 maps, not 1,024 (0.4–1.3 s and 58 MB on 2
    CPU cores); a batch of 1,024 vehicles builds them all at its first reset.
    """

    CHUNK = 64

    def __init__(
        self,
        seed: int,
        size: int,
        terrain: TerrainConfig,
        start_margin: float,
        device: torch.device,
    ) -> None:
        self.seed, self.size, self.terrain, self.device = int(seed), int(size), terrain, device
        self._symmetries = _padded_symmetries(terrain.cells, device)
        self._start_cells = _start_cells(terrain, start_margin, device)
        self.built = torch.zeros(-(-self.size // self.CHUNK), dtype=torch.bool)  # per chunk
        self.grid: torch.Tensor | None = None  # [8·size, 1, cells+2, cells+2], at the first draw
        self.cdf: torch.Tensor | None = None  # [size, cells²]

    @classmethod
    def get(
        cls,
        seed: int,
        size: int,
        terrain: TerrainConfig,
        start_margin: float,
        device: torch.device,
    ) -> MapBank:
        """The bank of these parameters alive in this process, or a new (empty) one."""
        key = (int(seed), int(size), terrain, float(start_margin), str(device))
        bank = _BANKS.get(key)
        if bank is None:
            bank = cls(seed, size, terrain, start_margin, device)
            _BANKS[key] = bank
        return bank

    def ensure(self, pick: torch.Tensor) -> None:
        """Build the chunks that hold the maps ``pick`` (a device sync until all are built)."""
        if bool(self.built.all()):
            return
        cells, side = self.terrain.cells, self.terrain.cells + 2
        if self.grid is None:
            self.grid = torch.empty(8 * self.size, 1, side, side, device=self.device)
            self.cdf = torch.empty(self.size, cells * cells, device=self.device)
        chunks = [c for c in torch.unique(pick // self.CHUNK).tolist() if not self.built[c]]
        if not chunks:
            return
        # At least as many as are built already (the next unbuilt ones): the bank is complete
        # after about log2(size / CHUNK) builds, each paying the render's fixed cost once.
        spare = [c for c in (~self.built).nonzero().flatten().tolist() if c not in chunks]
        chunks += spare[: max(0, int(self.built.sum()) - len(chunks))]
        # Each chunk's draws from its own generator, then all of them rendered in one call.
        draws, rows = [], []
        for c in chunks:
            lo, hi = c * self.CHUNK, min((c + 1) * self.CHUNK, self.size)
            state = np.random.SeedSequence([self.seed % 2**64, c]).generate_state(1, np.uint64)
            gen = torch.Generator(device=self.device).manual_seed(int(state[0]) >> 1)
            draws.append(map_parameters(hi - lo, gen, self.terrain))
            rows.append(torch.arange(lo, hi, device=self.device))
        params = {k: torch.cat([d[k] for d in draws]) for k in draws[0]}
        # One thread on CPU, whatever the caller set: a build is small work, and intra-op
        # threads on cores that other processes keep busy make it several times slower.
        on_cpu = torch.device(self.device).type == "cpu"
        with one_thread() if on_cpu else contextlib.nullcontext():
            maps = render_maps(params, self.terrain)
            idx = torch.cat(rows)
            flat = padded(maps, self.terrain.obstacle_value).view(len(idx), -1)
            oriented = flat[:, self._symmetries].view(-1, 1, side, side)  # row 8·i + s
            rows_of = (idx.unsqueeze(-1) * 8 + torch.arange(8, device=self.device)).reshape(-1)
            self.grid.index_copy_(0, rows_of, oriented)
            self.cdf.index_copy_(0, idx, _start_cdf(maps, self._start_cells, self.terrain))
        self.built[chunks] = True


class OffRoadSim:
    """The simulation shared by the TorchRL and gymnasium environments.

    Every keyword is a constant of ``conf/env/atv.yaml`` (see the comments there); ``terrain`` holds
    the fields of :class:`~beta_rl.envs.terrain.TerrainConfig`.

    Args:
        num_vehicles: the batch size B.
        device: where every tensor lives.
        map: ``None`` for a new procedural map per episode, or a fixed map (a bundled name or a
            ``.npy`` / ``.png`` path, :func:`~beta_rl.envs.terrain.load_map`).
        map_bank: with procedural maps, draw each episode's map from a bank of this many maps
            (generated from the seed) under one of the square's 8 rotations and reflections;
            0 generates a fresh map at every reset, whose cost at large B (tens of resets per
            step with random actions) would dominate the step. The bank is kept padded and in
            all 8 orientations (``map_bank`` × 8 × 42² floats, 58 MB at 1024), with each map's
            start-cell distribution, so a reset copies whole rows instead of gathering cells.
            The bank is
            a :class:`MapBank`, shared with every simulation of the same seed and parameters in
            the process and built lazily, so neither a new environment nor a seeded reset
            rebuilds it.
    """

    def __init__(
        self,
        num_vehicles: int = 1,
        device: str | torch.device = "cpu",
        seed: int = 0,
        *,
        map: str | None = None,  # noqa: A002 (the config key)
        map_bank: int = 1024,
        max_episode_steps: int = 100,
        substeps: int = 8,
        substep_dt: float = 0.025,
        max_steer_deg: float = 30.0,
        min_speed_kmh: float = 6.0,
        max_speed_kmh: float = 40.0,
        wheelbase: float = 2.0,
        drift: bool = False,
        process_noise: float = 0.02,
        low_speed_penalty: float = 0.02,
        low_speed_decay: float = 1.0,
        accel_penalty: float = 0.0005,
        exit_penalty: float = 5.0,
        start_margin: float = 3.0,
        view_cells: int = 20,
        terrain: Mapping[str, Any] | None = None,
    ) -> None:
        if num_vehicles < 1:
            raise ValueError(f"num_vehicles={num_vehicles}: must be >= 1")
        if not 0 < min_speed_kmh < max_speed_kmh or not 0 < max_steer_deg < 90:
            raise ValueError(
                f"speeds [{min_speed_kmh}, {max_speed_kmh}] km/h, steering {max_steer_deg}°: need "
                "0 < min < max and 0 < steering < 90"
            )
        if map_bank < 0:
            raise ValueError(f"map_bank={map_bank}: must be >= 0")
        if max_episode_steps < 1 or substep_dt <= 0 or process_noise < 0 or view_cells < 1:
            raise ValueError(
                f"max_episode_steps={max_episode_steps}, substep_dt={substep_dt}, "
                f"process_noise={process_noise}, view_cells={view_cells}: need >= 1, > 0, >= 0, >= 1"
            )
        known = {f.name for f in fields(TerrainConfig)}
        unknown = set(terrain or {}) - known
        if unknown:
            raise ValueError(f"terrain keys {sorted(unknown)}; allowed: {', '.join(sorted(known))}")
        tkw = {
            k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in (terrain or {}).items()
        }
        self.terrain = TerrainConfig(**tkw)
        self.n = num_vehicles
        self.device = torch.device(device)
        self.max_episode_steps = int(max_episode_steps)
        self.substeps, self.dt = int(substeps), float(substep_dt)
        self.max_steer = math.radians(max_steer_deg)
        self.min_speed, self.max_speed = min_speed_kmh * _KMH, max_speed_kmh * _KMH
        self.model = VehicleModel(self.substeps, drift, wheelbase, self.device)
        self.noise = float(process_noise)
        self.low_speed_penalty, self.low_speed_decay = (
            float(low_speed_penalty),
            float(low_speed_decay),
        )
        self.accel_penalty, self.exit_penalty = float(accel_penalty), float(exit_penalty)
        self.size = self.terrain.size
        self.worst = self.terrain.obstacle_value
        self.gen = torch.Generator(device=self.device)
        self.map_bank = int(map_bank)
        self.start_margin = float(start_margin)
        self._bank: MapBank | None = None
        # The local map's sample points in the vehicle frame: forward f (rows, top = farthest),
        # left l (columns, left = positive), at the centres of 0.5 m pixels.
        res = self.terrain.cell_size
        idx = torch.arange(view_cells, device=self.device, dtype=torch.float32)
        fwd = (view_cells - 1 - idx + 0.5) * res
        left = ((view_cells - 1) / 2 - idx) * res
        f, lft = torch.meshgrid(fwd, left, indexing="ij")  # [V, V]
        f, lft = f.reshape(-1), lft.reshape(-1)
        one, zero = torch.ones_like(f), torch.zeros_like(f)
        # Rows multiplying (cos θ, sin θ, x, y): a view point (f, l) lies at
        # (x + f·c − l·s, y + f·s + l·c); columns interleave (x, y) per point.
        view = torch.stack(
            [
                torch.stack([f, lft], -1),
                torch.stack([-lft, f], -1),
                torch.stack([one, zero], -1),
                torch.stack([zero, one], -1),
            ]
        )  # [4, P, 2]
        scale = 2.0 / (self.terrain.size + 2 * self.terrain.cell_size)  # grid units per metre
        self._view = view.reshape(4, -1) * scale
        self._view_offset = self.terrain.cell_size * scale - 1.0  # grid units of the origin
        self.view_cells = view_cells
        # Headings tried at a reset (the one with the best traversability ahead is taken).
        self._ray_angles = torch.arange(16, device=self.device) * (2 * math.pi / 16)
        self._ray_dist = torch.linspace(0.5, 3.0, 6, device=self.device)
        cells = self.terrain.cells
        z = torch.zeros
        # Flat-index permutations of the 8 symmetries of a square grid (the dihedral group).
        grid = torch.arange(cells * cells, device=self.device).view(cells, cells)
        perms = [torch.rot90(g, r) for g in (grid, grid.T) for r in range(4)]
        self._symmetries = torch.stack([p.reshape(-1) for p in perms])  # [8, cells²]
        self._start_cells = _start_cells(self.terrain, start_margin, self.device)  # [cells²]
        if not self._start_cells.any():
            raise ValueError(f"start_margin={start_margin} m leaves no cell to start from")
        # Cell c of a map is cell _unsymmetries[s, c] of its symmetry s (the inverse permutation).
        self._unsymmetries = self._symmetries.argsort(-1)
        # What sample_points reads: [B, 1, cells+2, cells+2], each vehicle's map, padded.
        self._grid = torch.full((self.n, 1, cells + 2, cells + 2), self.worst, device=self.device)
        self.set_map(map)
        if self.fixed_map is not None:
            self._grid[:] = self._fixed_padded
        self.pos = z(self.n, 2, device=self.device)
        self.heading = z(self.n, device=self.device)
        self.hidden = z(self.n, 4, device=self.device)
        self.velocity = z(self.n, 3, device=self.device)
        self.steps = z(self.n, dtype=torch.long, device=self.device)
        self.seed(seed)

    # -- bounds ----------------------------------------------------------------------------------
    @property
    def action_low(self) -> torch.Tensor:
        return torch.tensor([-self.max_steer, self.min_speed], device=self.device)

    @property
    def action_high(self) -> torch.Tensor:
        return torch.tensor([self.max_steer, self.max_speed], device=self.device)

    @property
    def maps(self) -> torch.Tensor:
        """Each vehicle's map, [B, cells, cells] (a view of the padded maps the sampling reads)."""
        return self._grid[:, 0, 1:-1, 1:-1]

    def seed(self, seed: int) -> None:
        """Seed the map draws, the starts and the process noise; the procedural map bank is the
        seed's :class:`MapBank` (shared, and built only as far as it is drawn from)."""
        self.gen.manual_seed(int(seed))
        if self.map_bank > 0:
            self._bank = MapBank.get(
                seed, self.map_bank, self.terrain, self.start_margin, self.device
            )

    def set_map(
        self,
        map: str | os.PathLike | None,  # noqa: A002 (the config key)
        label: str = "env.kwargs.map",
    ) -> None:
        """From each vehicle's next reset on, drive on a fixed map (a bundled name or a ``.npy`` /
        ``.png`` path, :func:`~beta_rl.envs.terrain.load_map`) or, with ``None``, on procedural
        maps. ``label`` names the setting in a :class:`~beta_rl.errors.ConfigError`."""
        if map is None:
            self.fixed_map = None
            return
        fixed = load_map(os.fspath(map), self.terrain, label=label).to(self.device)
        self.fixed_map = fixed
        self._fixed_padded = padded(fixed[None], self.worst)  # [1, 1, cells+2, cells+2]
        self._fixed_cdf = _start_cdf(fixed[None], self._start_cells, self.terrain)

    def _new_maps(self, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``k`` new maps: (padded [k, 1, cells+2, cells+2], start CDF [k, cells²] in the
        maps' own cell order, symmetry [k] that maps that order to theirs, or ``None``)."""
        if self.fixed_map is not None:
            return self._fixed_padded.expand(k, -1, -1, -1), self._fixed_cdf.expand(k, -1), None
        if self._bank is None:
            maps = procedural_maps(k, self.gen, self.terrain)
            return padded(maps, self.worst), _start_cdf(maps, self._start_cells, self.terrain), None
        pick = torch.randint(self.map_bank, (k,), generator=self.gen, device=self.device)
        sym = torch.randint(8, (k,), generator=self.gen, device=self.device)
        self._bank.ensure(pick)
        grid = self._bank.grid.index_select(0, pick * 8 + sym)
        return grid, self._bank.cdf.index_select(0, pick), sym

    # -- reset -----------------------------------------------------------------------------------
    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Reset the vehicles where ``mask`` [B] is true (all when ``None``): a new map (unless it
        is fixed), a start on a trail heading along it, at rest."""
        idx = (
            torch.arange(self.n, device=self.device) if mask is None else mask.nonzero().squeeze(-1)
        )
        k = idx.numel()
        if k == 0:
            return
        cells, cell = self.terrain.cells, self.terrain.cell_size
        grid_in, cdf, sym = self._new_maps(k)
        self._grid.index_copy_(0, idx, grid_in)
        # Start: a uniform draw among the map's best cells at least start_margin from the edges.
        u = torch.rand(k, 1, generator=self.gen, device=self.device) * cdf[:, -1:]
        if cdf.stride(0) == 0:  # one fixed map for all: its CDF as 1-D boundaries
            cell_idx = torch.searchsorted(cdf[0], u.squeeze(-1), right=True)
        else:
            cell_idx = torch.searchsorted(cdf, u, right=True).squeeze(-1)
        cell_idx = cell_idx.clamp(max=cdf.shape[-1] - 1)
        if sym is not None:  # the cell of the bank's map → the same cell of its symmetry
            cell_idx = self._unsymmetries[sym, cell_idx]
        jitter = (torch.rand(k, 2, generator=self.gen, device=self.device) - 0.5) * cell
        pos = (torch.stack([cell_idx % cells, cell_idx // cells], -1) + 0.5) * cell + jitter
        # Heading: the direction whose next 3 m is the most traversable (random among ties).
        ang = self._ray_angles
        ray = torch.stack([ang.cos(), ang.sin()], -1)  # [16, 2]
        pts = pos.view(k, 1, 1, 2) + ray.view(1, 16, 1, 2) * self._ray_dist.view(1, 1, -1, 1)
        score = sample_points(grid_in, pts, self.size).mean(-1)
        score = score + 1e-3 * torch.rand(k, 16, generator=self.gen, device=self.device)
        self.pos[idx] = pos
        self.heading[idx] = ang[score.argmax(-1)]
        self.hidden[idx] = 0.0
        self.velocity[idx] = 0.0
        self.steps[idx] = 0

    # -- step ------------------------------------------------------------------------------------
    def step(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Hold each vehicle's action [B, 2] for one control period.

        Returns:
            ``(reward [B], terminated [B], truncated [B])``.
        """
        if torch.isnan(action).any():
            raise ValueError(
                "OffRoad: NaN in the action; allowed: finite (steering rad, speed m/s) pairs"
            )
        action = action.to(self.device, torch.float32)
        if action.shape != (self.n, 2) and not (self.n == 1 and action.shape == (2,)):
            raise ValueError(
                f"OffRoad: an action of shape {tuple(action.shape)}; expected shape "
                f"({self.n}, 2): (steering rad, speed m/s) per vehicle"
            )
        action = action.reshape(self.n, 2)
        steer = action[:, 0].clamp(-self.max_steer, self.max_steer)
        speed = action[:, 1].clamp(self.min_speed, self.max_speed)
        vel, hidden = self.model.drive(self.hidden, steer, speed)  # [B, K+1, 3]
        slide, forward, omega = vel.unbind(-1)  # index k: during sub-step k; K: after the last
        dt = self.dt
        forward0, slide0, omega0 = forward[:, :-1], slide[:, :-1], omega[:, :-1]  # [B, K]
        turned = torch.cumsum(omega0, -1) * dt
        half = omega0 * (dt / 2)  # the turn over half a sub-step
        mid_heading = self.heading.unsqueeze(-1) + turned - half
        cos, sin = mid_heading.cos(), mid_heading.sin()
        # The map-frame velocity that moves the vehicle through each sub-step, [B, K, 2].
        v_map = torch.stack([forward0 * cos - slide0 * sin, forward0 * sin + slide0 * cos], -1)
        if self.noise > 0:  # the published simulator's N(1, σ), per sub-step and map axis
            noise = torch.randn(v_map.shape, generator=self.gen, device=self.device)
            v_map = v_map * (1 + self.noise * noise)
        step_xy = v_map * dt
        ends = self.pos.unsqueeze(1) + torch.cumsum(step_xy, 1)  # [B, K, 2]
        mids = ends - step_xy / 2
        inside = ((ends >= 0) & (ends <= self.size)).all(-1)  # [B, K]
        # A sub-step counts while the vehicle was inside at its start.
        alive = torch.cat([torch.ones_like(inside[:, :1]), inside[:, :-1]], 1).cumprod(-1)
        travel = torch.hypot(*step_xy.unbind(-1)) * sample_points(self._grid, mids, self.size)
        penalty = self.low_speed_penalty * torch.exp(
            -self.low_speed_decay * torch.hypot(forward0, slide0)
        )
        # c·|Δv|/dt, v the state's velocity vector in the map frame (centripetal part included:
        # the published simulator's acceleration penalty), from the start of each sub-step to the
        # next, so that a command's K changes and the next command's chain up. With heading
        # θ_(k+1) = θ_k + 2h: |R(θ_(k+1)) y_(k+1) − R(θ_k) y_k| = |R(h) y_(k+1) − R(−h) y_k|.
        ch, sh = half.cos(), half.sin()
        forward1, slide1 = forward[:, 1:], slide[:, 1:]
        dx, dy = (forward1 - forward0) * ch, (forward1 + forward0) * sh
        if self.model.drift:
            dx, dy = dx - (slide1 + slide0) * sh, dy + (slide1 - slide0) * ch
        penalty = penalty + self.accel_penalty * torch.hypot(dx, dy) / dt
        terminated = ~inside.all(-1)
        reward = ((travel - penalty) * alive).sum(-1) - self.exit_penalty * terminated
        self.pos = ends[:, -1]
        self.heading = (
            torch.remainder(self.heading + turned[:, -1] + math.pi, 2 * math.pi) - math.pi
        )
        self.hidden = hidden
        self.velocity = vel[:, -1]
        self.steps = self.steps + 1
        truncated = (self.steps >= self.max_episode_steps) & ~terminated
        return reward, terminated, truncated

    # -- observation -----------------------------------------------------------------------------
    def state(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """The 6 vehicle-state numbers, scaled to order 1, [B, 6] (or of the vehicles ``idx``)."""
        pos, heading, vel = self.pos, self.heading, self.velocity
        if idx is not None:
            pos, heading, vel = pos[idx], heading[idx], vel[idx]
        half = self.size / 2
        return torch.cat(
            [
                pos / half - 1,
                (heading / math.pi).unsqueeze(-1),
                vel[:, :2] / self.max_speed,
                vel[:, 2:] / math.pi,
            ],
            -1,
        )

    def local_map(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """The terrain ahead in the vehicle frame, [B, 1, V, V] (or of the vehicles ``idx``)."""
        pos, heading, grid_in = self.pos, self.heading, self._grid
        if idx is not None:
            pos, heading, grid_in = pos[idx], heading[idx], grid_in[idx]
        pose = torch.cat([heading.cos().unsqueeze(-1), heading.sin().unsqueeze(-1), pos], -1)
        v = self.view_cells
        grid = (pose @ self._view).add_(self._view_offset).view(-1, v, v, 2)
        return sample_grid(grid_in, grid).unsqueeze(1)


def _sim_kwargs(params: Mapping[str, Any]) -> dict[str, Any]:
    return {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in params.items()}


class OffRoadEnv(EnvBase):
    """The batched off-road task as a TorchRL environment (``batch_size=[B]``, any device).

    Args:
        batch_size: ``[B]``, the number of vehicles.
        device: where the simulation and the TensorDicts live.
        seed: seeds the maps, starts and process noise (``set_seed`` later re-seeds).
        **params: the constants of ``conf/env/atv.yaml``'s ``kwargs`` (:class:`OffRoadSim`).
    """

    batch_locked = True

    def __init__(
        self,
        batch_size: int | tuple[int, ...] | torch.Size = (1,),
        device: str | torch.device = "cpu",
        seed: int | None = None,
        **params: Any,
    ) -> None:
        batch_size = torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
        if len(batch_size) != 1:
            raise ValueError(f"batch_size={list(batch_size)}: OffRoadEnv takes one dimension [B]")
        super().__init__(device=device, batch_size=batch_size)
        self._last: dict[str, torch.Tensor] | None = None
        self.sim = OffRoadSim(
            batch_size[0], self.device, 0 if seed is None else seed, **_sim_kwargs(params)
        )
        sim, bs, v = self.sim, batch_size, self.sim.view_cells
        t = sim.terrain
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, 6), dtype=torch.float32, device=self.device),
            local_map=Bounded(
                low=t.obstacle_value,
                high=t.trail_value,
                shape=(*bs, 1, v, v),
                dtype=torch.float32,
                device=self.device,
            ),
            shape=bs,
            device=self.device,
        )
        self.action_spec = Bounded(
            low=sim.action_low.expand(*bs, 2),
            high=sim.action_high.expand(*bs, 2),
            shape=(*bs, 2),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=self.device)
        flag = dict(n=2, shape=(*bs, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=Categorical(**flag),
            terminated=Categorical(**flag),
            truncated=Categorical(**flag),
            shape=bs,
            device=self.device,
        )

    def _observation(self) -> dict[str, torch.Tensor]:
        self._last = {"observation": self.sim.state(), "local_map": self.sim.local_map()}
        return self._last

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():  # noqa: SIM118 (a TensorDict has no `in`)
            mask = tensordict.get("_reset").reshape(self.batch_size)
        self.sim.reset(mask)
        if mask is None or getattr(self, "_last", None) is None:
            obs = self._observation()
        else:
            # A partial reset: TorchRL keeps the other vehicles' entries from its own tensordict
            # (``_update_during_reset`` takes only the reset rows), so only those are computed.
            idx = mask.nonzero().squeeze(-1)
            obs = {k: torch.empty_like(v) for k, v in self._last.items()}
            obs["observation"][idx] = self.sim.state(idx)
            obs["local_map"][idx] = self.sim.local_map(idx)
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {**obs, "done": false, "terminated": false.clone(), "truncated": false.clone()},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        reward, terminated, truncated = self.sim.step(tensordict.get("action"))
        terminated, truncated = terminated.unsqueeze(-1), truncated.unsqueeze(-1)
        return TensorDict(
            {
                **self._observation(),
                "reward": reward.unsqueeze(-1),
                "done": terminated | truncated,
                "terminated": terminated,
                "truncated": truncated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        self.sim.seed(0 if seed is None else seed)


_COLOURS = np.array([[46, 34, 24], [150, 122, 82], [228, 226, 188]], dtype=np.float64)


def render_frame(
    terrain: np.ndarray,
    size: float,
    low: float,
    high: float,
    path: np.ndarray,
    pose: tuple[float, float, float],
    scale: int = 8,
) -> np.ndarray:
    """An RGB picture (north up): the terrain (dark: obstacles, light: trails), the path driven so
    far (blue) and the vehicle (red, pointing along its heading).

    Args:
        terrain: the map ``[rows, cols]`` (row 0 = south).
        size: the map's side in m.
        low, high: the worst and best traversability (the colour scale).
        path: past positions ``[T, 2]`` in m.
        pose: the vehicle's (x, y, θ).
        scale: pixels per cell.
    """
    from PIL import Image, ImageDraw

    t = np.clip((terrain - low) / (high - low), 0, 1)[::-1]  # north up
    lo = np.clip(t * 2, 0, 1)[..., None]
    hi = np.clip(t * 2 - 1, 0, 1)[..., None]
    rgb = np.where(
        t[..., None] < 0.5,
        _COLOURS[0] + lo * (_COLOURS[1] - _COLOURS[0]),
        _COLOURS[1] + hi * (_COLOURS[2] - _COLOURS[1]),
    )
    rgb = np.kron(rgb, np.ones((scale, scale, 1))).astype(np.uint8)
    image = Image.fromarray(rgb)
    draw = ImageDraw.Draw(image)
    px = rgb.shape[0] / size

    def to_px(x: float, y: float) -> tuple[float, float]:
        return x * px, rgb.shape[0] - y * px

    if len(path) > 1:
        draw.line([to_px(*p) for p in path], fill=(40, 90, 220), width=max(1, scale // 3))
    x, y, th = pose
    length, width = 1.2, 0.8  # a 1.2 m × 0.8 m arrowhead
    tip = (x + length * math.cos(th), y + length * math.sin(th))
    back_l = (
        x - 0.4 * math.cos(th) - width / 2 * math.sin(th),
        y - 0.4 * math.sin(th) + width / 2 * math.cos(th),
    )
    back_r = (
        x - 0.4 * math.cos(th) + width / 2 * math.sin(th),
        y - 0.4 * math.sin(th) - width / 2 * math.cos(th),
    )
    draw.polygon([to_px(*tip), to_px(*back_l), to_px(*back_r)], fill=(220, 30, 30))
    return np.asarray(image)


class OffRoadGymEnv(gym.Env):
    """One vehicle of the off-road task as a gymnasium environment (``beta_rl/OffRoad-v0``).

    Observations are a ``Dict`` of ``observation`` (6,) and ``local_map`` (1, 20, 20), float32;
    actions a ``Box`` of (steering rad, speed m/s). Registered with ``max_episode_steps=100``, so
    gymnasium's ``TimeLimit`` truncates; leaving the map terminates. ``render_mode="rgb_array"``
    draws the map, the path driven in this episode and the vehicle. ``reset(options={"map": ...})``
    picks the map of one episode. Environments of the same seed share one :class:`MapBank`, and a
    seeded reset only re-seeds (it rebuilds no maps).

    Args:
        render_mode: ``None`` or ``"rgb_array"``.
        **params: the constants of ``conf/env/atv.yaml``'s ``kwargs`` (:class:`OffRoadSim`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, render_mode: str | None = None, **params: Any) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}; allowed: None, 'rgb_array'")
        params = _sim_kwargs(params)
        params.setdefault("max_episode_steps", 10**9)  # TimeLimit truncates
        self.sim = OffRoadSim(1, "cpu", **params)
        self.render_mode = render_mode
        t, v = self.sim.terrain, self.sim.view_cells
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
                "local_map": gym.spaces.Box(t.obstacle_value, t.trail_value, (1, v, v), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(
            self.sim.action_low.numpy(), self.sim.action_high.numpy(), dtype=np.float32
        )
        self._path: list[np.ndarray] = []
        self._seeded = False  # the simulation's generator, seeded at the first reset
        self._map = self._active_map = params.get("map")  # the constructor's map, the current one

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self.sim.state()[0].numpy().astype(np.float32),
            "local_map": self.sim.local_map()[0].numpy().astype(np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options={"map": NAME_OR_PATH}`` drives it on that map (a bundled
        name, a ``.npy`` / ``.png`` path, or ``None`` for procedural maps) instead of the
        constructor's ``map``; any other option raises a one-line :class:`ConfigError`."""
        super().reset(seed=seed)
        options = {} if options is None else options
        if not isinstance(options, Mapping) or set(options) - {"map"}:
            bad = sorted(map(str, options)) if isinstance(options, Mapping) else repr(options)
            raise ConfigError(f"OffRoad reset options={bad}; allowed: {{'map': NAME_OR_PATH}}")
        spec = options.get("map", self._map)
        if spec is not None and not isinstance(spec, (str, os.PathLike)):
            raise ConfigError(
                f"options['map']={spec!r}; allowed: a bundled map name, a .npy/.png path or None"
            )
        if spec != self._active_map:
            label = "options['map']" if "map" in options else "map"
            self.sim.set_map(spec, label=label)
            self._active_map = spec
        if seed is not None:
            self.sim.seed(seed)
        elif not self._seeded:
            self.sim.seed(int(self.np_random.integers(2**31)))
        self._seeded = True
        self.sim.reset()
        self._path = [self.sim.pos[0].numpy().copy()]
        return self._obs(), {}

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (2,):
            raise ValueError(
                f"OffRoad: an action of shape {action.shape}; expected shape (2,): "
                "(steering rad, speed m/s)"
            )
        reward, terminated, truncated = self.sim.step(torch.from_numpy(action))
        self._path.append(self.sim.pos[0].numpy().copy())
        return self._obs(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), {}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        sim = self.sim
        pose = (float(sim.pos[0, 0]), float(sim.pos[0, 1]), float(sim.heading[0]))
        return render_frame(
            sim.maps[0].numpy(),
            sim.size,
            sim.worst,
            sim.terrain.trail_value,
            np.array(self._path),
            pose,
        )
