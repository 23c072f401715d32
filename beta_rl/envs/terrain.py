"""Terrain for the off-road task (thesis §4.3): traversability grids, procedural or from files.

A map is a ``[rows, cols]`` grid of traversability values, ``map[i, j]`` being the cell whose
centre is at ``x = (j + 0.5)·cell``, ``y = (i + 0.5)·cell`` (x east, y north). Files (``.npy``
arrays and grey-scale ``.png`` images) are read as pictures: their first row is the map's north
edge.

Procedural maps (:func:`procedural_maps`, a whole batch at once, seeded by a ``torch.Generator``):
rough ground (smooth random values between ``rough_low`` and ``rough_high``), round obstacles
(``obstacle_value``), one closed trail loop around the map's centre and ``crossing_trails`` trails
from edge to edge, all of value ``trail_value`` with a soft edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from beta_rl.errors import ConfigError

__all__ = [
    "BUNDLED_MAPS",
    "TerrainConfig",
    "load_map",
    "map_parameters",
    "procedural_maps",
    "render_maps",
    "padded",
    "sample_grid",
    "sample_points",
    "to_grid_units",
]

#: The maps shipped with the package (``beta_rl/envs/maps/<name>.npy``), usable as ``map=<name>``.
BUNDLED_MAPS = ("loop", "crossing", "forest", "figure_eight")


@dataclass(frozen=True)
class TerrainConfig:
    """The constants of the procedural terrain (documented in ``conf/env/atv.yaml``)."""

    cells: int = 40
    cell_size: float = 0.5
    trail_value: float = 1.0
    rough_low: float = -0.2
    rough_high: float = 0.4
    obstacle_value: float = -1.0
    obstacles: int = 10
    obstacle_radius: tuple[float, float] = (0.4, 1.0)
    trail_width: float = 1.5
    trail_edge: float = 0.5
    loop_radius: tuple[float, float] = (5.0, 6.5)
    loop_wobble: float = 0.6
    crossing_trails: int = 1

    @property
    def size(self) -> float:
        return self.cells * self.cell_size


def _cell_centres(cfg: TerrainConfig, device) -> torch.Tensor:
    c = (torch.arange(cfg.cells, device=device, dtype=torch.float32) + 0.5) * cfg.cell_size
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([xx, yy], -1).reshape(-1, 2)  # [cells², 2], row-major (i = y, j = x)


def _rand(gen: torch.Generator, *shape, low=0.0, high=1.0, device="cpu") -> torch.Tensor:
    return low + (high - low) * torch.rand(*shape, generator=gen, device=device)


def procedural_maps(
    n: int, gen: torch.Generator, cfg: TerrainConfig = TerrainConfig()
) -> torch.Tensor:
    """``n`` random maps, shape ``[n, cells, cells]``, on ``gen``'s device."""
    return render_maps(map_parameters(n, gen, cfg), cfg)


def map_parameters(
    n: int, gen: torch.Generator, cfg: TerrainConfig = TerrainConfig()
) -> dict[str, torch.Tensor]:
    """The random draws of :func:`procedural_maps` for ``n`` maps (small tensors, leading
    dimension ``n``): parameters drawn from several generators can be concatenated along it and
    rendered in one :func:`render_maps` call."""
    device = gen.device
    size = cfg.size
    p = {"coarse": torch.rand(n, 1, 6, 6, generator=gen, device=device)}
    if cfg.obstacles > 0:
        p["obstacle_at"] = _rand(gen, n, cfg.obstacles, 2, high=size, device=device)
        p["obstacle_radius"] = _rand(
            gen,
            n,
            cfg.obstacles,
            low=cfg.obstacle_radius[0],
            high=cfg.obstacle_radius[1],
            device=device,
        )
    p["loop_centre"] = size / 2 + _rand(gen, n, 2, low=-1.0, high=1.0, device=device)
    p["loop_radius"] = _rand(
        gen, n, 1, low=cfg.loop_radius[0], high=cfg.loop_radius[1], device=device
    )
    harmonics = []
    for _ in (2, 3):
        amp = _rand(gen, n, 1, high=cfg.loop_wobble, device=device)
        harmonics.append(torch.cat([amp, _rand(gen, n, 1, high=2 * math.pi, device=device)], -1))
    p["loop_harmonics"] = torch.stack(harmonics, 1)  # [n, 2, (amplitude, phase)]
    trails = []
    for _ in range(cfg.crossing_trails):
        angle = _rand(gen, n, 1, high=math.pi, device=device)
        offset = _rand(gen, n, 1, low=-size / 4, high=size / 4, device=device)
        amp = _rand(gen, n, 1, high=2.0, device=device)
        freq = _rand(gen, n, 1, low=0.1, high=0.3, device=device)
        shift = _rand(gen, n, 1, high=2 * math.pi, device=device)
        trails.append(torch.cat([angle, offset, amp, freq, shift], -1))
    p["trails"] = torch.stack(trails, 1) if trails else torch.zeros(n, 0, 5, device=device)
    return p


def render_maps(
    params: dict[str, torch.Tensor], cfg: TerrainConfig = TerrainConfig()
) -> torch.Tensor:
    """The maps ``[n, cells, cells]`` of :func:`map_parameters`' draws (no randomness here)."""
    coarse = params["coarse"]
    n, device = coarse.shape[0], coarse.device
    cells, size = cfg.cells, cfg.size
    # Rough ground: bicubic upsampling of a coarse random grid, rescaled to [rough_low, rough_high].
    noise = F.interpolate(coarse, size=(cells, cells), mode="bicubic", align_corners=True)
    noise = noise.clamp(0.0, 1.0).view(n, cells * cells)
    value = cfg.rough_low + (cfg.rough_high - cfg.rough_low) * noise
    centres = _cell_centres(cfg, device)  # [P, 2]

    if cfg.obstacles > 0:
        dist = torch.cdist(centres.expand(n, -1, -1), params["obstacle_at"])  # [n, P, k]
        hit = (dist < params["obstacle_radius"].unsqueeze(1)).any(-1)
        value = torch.where(hit, torch.full_like(value, cfg.obstacle_value), value)

    # Trails as implicit curves g(p) = 0, the distance to them taken to first order, |g| / |∇g|
    # (a few operations per cell, whatever the curve's length): a closed loop
    # ρ = R + Σ_m a_m cos(mφ + p_m) in polar coordinates about a jittered centre, and trails from
    # edge to edge, w = A sin(k u + p) across a line through the map at a random angle.
    x, y = centres[:, 0], centres[:, 1]  # [P]
    centre = params["loop_centre"]
    dx, dy = x - centre[:, :1], y - centre[:, 1:]  # [n, P]
    rho, phi = torch.hypot(dx, dy).clamp_min(1e-3), torch.atan2(dy, dx)
    radius = params["loop_radius"]
    slope = torch.zeros_like(rho)
    for i, m in enumerate((2, 3)):
        amp, shift = params["loop_harmonics"][:, i, 0:1], params["loop_harmonics"][:, i, 1:2]
        radius = radius + amp * torch.cos(m * phi + shift)
        slope = slope - amp * m * torch.sin(m * phi + shift)
    dist = (rho - radius).abs() / torch.sqrt(1 + (slope / rho) ** 2)
    for trail in params["trails"].unbind(1):
        angle, offset, amp, freq, shift = trail.split(1, -1)
        u = (x - size / 2) * torch.cos(angle) + (y - size / 2) * torch.sin(angle)
        w = -(x - size / 2) * torch.sin(angle) + (y - size / 2) * torch.cos(angle) - offset
        across = w - amp * torch.sin(freq * u + shift)
        grad = amp * freq * torch.cos(freq * u + shift)
        dist = torch.minimum(dist, across.abs() / torch.sqrt(1 + grad**2))
    weight = ((cfg.trail_width / 2 + cfg.trail_edge - dist) / cfg.trail_edge).clamp(0.0, 1.0)
    value = weight * cfg.trail_value + (1 - weight) * value
    return value.view(n, cells, cells)


def padded(maps: torch.Tensor, outside: float) -> torch.Tensor:
    """The input :func:`sample_points` reads: the maps with a one-cell border of ``outside``, as
    ``[N, 1, rows + 2, cols + 2]`` (``grid_sample``'s ``border`` padding then extends that value
    beyond the map). Keep it with the maps rather than rebuilding it per call."""
    return F.pad(maps, (1, 1, 1, 1), value=outside).unsqueeze(1).contiguous()


def to_grid_units(xy: torch.Tensor, size: float, cells: int) -> torch.Tensor:
    """Map-frame metres → ``grid_sample``'s units over a :func:`padded` map ([−1, 1] across the
    map and its border)."""
    cell = size / cells
    return (xy + cell) * (2.0 / (size + 2 * cell)) - 1.0


def sample_points(padded_maps: torch.Tensor, xy: torch.Tensor, size: float) -> torch.Tensor:
    """Bilinear traversability at map-frame points; the border's value (the worst traversability)
    beyond the map's edges.

    Args:
        padded_maps: :func:`padded` maps, ``[N, 1, rows + 2, cols + 2]``.
        xy: ``[N, ..., 2]`` points in metres.
        size: the map's side in metres.

    Returns:
        ``[N, ...]``.
    """
    n, cells = padded_maps.shape[0], padded_maps.shape[-1] - 2
    grid = to_grid_units(xy.reshape(n, 1, -1, 2), size, cells).to(padded_maps.dtype)
    return sample_grid(padded_maps, grid).view(n, *xy.shape[1:-1])


def sample_grid(padded_maps: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """:func:`sample_points` for points already in grid units (:func:`to_grid_units`), ``grid``
    of shape ``[N, H, W, 2]``; returns ``[N, H, W]``."""
    out = F.grid_sample(
        padded_maps, grid, mode="bilinear", padding_mode="border", align_corners=False
    )
    return out.squeeze(1)


def load_map(
    spec: str, cfg: TerrainConfig = TerrainConfig(), label: str = "env.kwargs.map"
) -> torch.Tensor:
    """A fixed map: a bundled name (:data:`BUNDLED_MAPS`) or a ``.npy`` / grey-scale ``.png`` file.

    ``.npy`` values are traversabilities, finite and within [obstacle_value, trail_value]; a
    ``.png``'s grey levels 0..255 map linearly onto [obstacle_value, trail_value]. Either must be
    ``cells × cells``. The file's first row is the north edge. ``label`` names the setting in
    the error messages (the config key, or a gymnasium reset option).

    Raises:
        ConfigError: a one-line message for a missing, unreadable or malformed file.
    """
    low, high = cfg.obstacle_value, cfg.trail_value
    if spec in BUNDLED_MAPS:
        with resources.as_file(resources.files("beta_rl.envs") / "maps" / f"{spec}.npy") as p:
            array = np.load(p)
    else:
        path = Path(spec).expanduser()
        allowed = f"allowed: {', '.join(BUNDLED_MAPS)}, a .npy file or a grey-scale .png file"
        if path.suffix.lower() not in (".npy", ".png"):
            raise ConfigError(f"{label}={spec}: not a bundled map or a .npy/.png file; {allowed}")
        if not path.is_file():
            raise ConfigError(f"{label}={spec}: no such file; {allowed}")
        try:
            if path.suffix.lower() == ".npy":
                array = np.load(path, allow_pickle=False)
            else:
                import imageio.v2 as imageio

                image = np.asarray(imageio.imread(path))
                if image.ndim == 3 and image.shape[-1] in (3, 4):
                    rgb = image[..., :3].astype(np.int64)
                    if not (rgb == rgb[..., :1]).all():
                        raise ConfigError(
                            f"{label}={spec}: a colour image; allowed: grey-scale .png"
                        )
                    image = image[..., 0]
                if image.dtype != np.uint8:
                    raise ConfigError(
                        f"{label}={spec}: {image.dtype} pixels; allowed: 8-bit grey-scale"
                    )
                array = low + (high - low) * image.astype(np.float64) / 255.0
        except ConfigError:
            raise
        except Exception as err:  # numpy/imageio raise many types for a corrupt file
            raise ConfigError(
                f"{label}={spec}: cannot be read ({type(err).__name__}: {err})"
            ) from None
    array = np.asarray(array)
    if array.shape != (cfg.cells, cfg.cells) or not np.issubdtype(array.dtype, np.number):
        raise ConfigError(
            f"{label}={spec}: a {array.dtype} array of shape {array.shape}; "
            f"allowed: a {cfg.cells} × {cfg.cells} grid of numbers"
        )
    finite = np.isfinite(array).all()
    if not finite or array.min() < low - 1e-6 or array.max() > high + 1e-6:
        shown = array[np.isfinite(array)]
        span = f"[{shown.min():.3g}, {shown.max():.3g}]" if shown.size else "no finite values"
        raise ConfigError(
            f"{label}={spec}: values {span}{'' if finite else ' and NaN/inf'}; allowed: "
            f"finite values in [{low}, {high}]"
        )
    return torch.as_tensor(array[::-1].copy(), dtype=torch.float32)  # row 0 = south
