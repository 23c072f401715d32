"""Regenerate the bundled maps (``python -m beta_rl.envs.maps.make``): fixed procedural maps.

Each ``<name>.npy`` is a 40 × 40 float32 grid of traversability, first row north, as
:func:`beta_rl.envs.terrain.load_map` reads them.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from beta_rl.envs.terrain import TerrainConfig, procedural_maps


def _figure_eight(cfg: TerrainConfig) -> torch.Tensor:
    """Two tangent loops of radius 4.5 m on rough ground, with a few obstacles."""
    no_trails = replace(cfg, crossing_trails=0, loop_radius=(40.0, 40.0), loop_wobble=0.0)
    rough = procedural_maps(1, torch.Generator().manual_seed(3), no_trails)[0]
    c = (torch.arange(cfg.cells) + 0.5) * cfg.cell_size
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    dist = torch.minimum(
        (torch.hypot(xx - 10 + 4.5, yy - 10) - 4.5).abs(),
        (torch.hypot(xx - 10 - 4.5, yy - 10) - 4.5).abs(),
    )
    w = ((cfg.trail_width / 2 + cfg.trail_edge - dist) / cfg.trail_edge).clamp(0, 1)
    return w * cfg.trail_value + (1 - w) * rough


def main() -> None:
    cfg = TerrainConfig()
    maps = {
        "loop": procedural_maps(
            1, torch.Generator().manual_seed(0), replace(cfg, crossing_trails=0)
        )[0],
        "crossing": procedural_maps(1, torch.Generator().manual_seed(1), cfg)[0],
        "forest": procedural_maps(1, torch.Generator().manual_seed(2), replace(cfg, obstacles=40))[
            0
        ],
        "figure_eight": _figure_eight(cfg),
    }
    out = Path(__file__).parent
    for name, grid in maps.items():
        np.save(out / f"{name}.npy", grid.numpy()[::-1].astype(np.float32))  # first row north
        print(f"{name}: mean traversability {grid.mean():.3f}")
    assert math.isfinite(sum(float(g.sum()) for g in maps.values()))


if __name__ == "__main__":
    main()
