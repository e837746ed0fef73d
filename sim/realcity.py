"""Real cities: a renderable :class:`~sim.scene.City` from a height raster (common.geotiff reads it).

Smooth high cells are buildings (connected parts are instances the disturbances can move), rough
ones trees, the rest paved ground; there is no street graph (:mod:`sim.flight` falls back to a
lattice of free points).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from common.geotiff import read_geotiff
from sim.scene import BUILDING, FACADE_PALETTES, PLAZA, ROAD, TREE, City

BUILDING_MIN_M = 2.5
"""Cells of an imported map at least this high (and smooth) are buildings (connected parts = instances)."""
ROUGH_MAX_M = 1.2
"""Local (3x3) standard deviation of heights above which a high cell is vegetation, not a roof."""


def city_from_height_map(
    heights: np.ndarray,
    origin: tuple[float, float],
    res: float,
    render_res: float | None = None,
    seed: int = 0,
    style: str = "real",
    local_origin: bool = True,
) -> City:
    """A renderable :class:`~sim.city.City` from a height map (NaN -> 0).

    Colours follow a simple rule: cells at least :data:`BUILDING_MIN_M` high whose 3x3 neighbourhood
    is smooth (std below :data:`ROUGH_MAX_M`) are buildings (each connected part one instance with a
    seeded facade colour and material); other cells above 0.3 m are trees; the rest is paved ground,
    road-grey where the open ground is wide.
    ``render_res`` (default ``res / 4``) must divide ``res``; heights are repeated (nearest) onto it.
    ``local_origin`` puts the south-west corner at (0, 0) (recommended: UTM numbers are large).
    """
    h = np.nan_to_num(np.asarray(heights, dtype=np.float32), nan=0.0)
    h = np.maximum(h, 0.0)
    render_res = res / 4 if render_res is None else float(render_res)
    k = int(round(res / render_res))
    if k < 1 or abs(k * render_res - res) > 1e-6 * res:
        raise ValueError(f"render_res must divide res={res}, got {render_res}")
    rng = np.random.default_rng(seed)
    # Buildings are high and locally flat; trees are rough. Opening removes thin bridges between parts.
    mean = ndimage.uniform_filter(h, 3)
    rough = np.sqrt(np.maximum(ndimage.uniform_filter(h * h, 3) - mean * mean, 0.0))
    bld = ndimage.binary_opening((h >= BUILDING_MIN_M) & (rough < ROUGH_MAX_M), iterations=1)
    lab, n = ndimage.label(bld)
    veg = (h > 0.3) & ~bld
    open_ground = ndimage.distance_transform_edt(~bld) * res > 6.0
    sem = np.full(h.shape, PLAZA, dtype=np.uint8)
    sem[open_ground & ~veg] = ROAD
    sem[veg] = TREE
    sem[bld] = BUILDING
    colors = [np.zeros(3, dtype=np.uint8)]
    mats = [0]
    for _ in range(n):
        m = int(rng.choice(4, p=[0.4, 0.2, 0.2, 0.2]))
        pal = FACADE_PALETTES[m]
        colors.append(
            np.clip(pal[rng.integers(len(pal))] + rng.integers(-15, 16, 3), 0, 255).astype(np.uint8)
        )
        mats.append(m)
    up = lambda a: np.repeat(np.repeat(a, k, axis=0), k, axis=1)  # noqa: E731
    o = (0.0, 0.0) if local_origin else (float(origin[0]), float(origin[1]))
    H, W = h.shape
    # street graph: none; flights fall back to a lattice of free points (sim.flight)
    return City(
        style=style,
        seed=int(seed),
        res=render_res,
        origin=o,
        heights=np.ascontiguousarray(up(h)),
        semantic=up(sem),
        instance=up(lab.astype(np.int32)),
        colors=np.stack(colors),
        material=np.array(mats, dtype=np.uint8),
        nav_res=float(res),
        sun=(1, 1, float(np.deg2rad(50))),
    )


def city_from_geotiff(path: str, render_res: float | None = None, seed: int = 0, style: str = "real") -> City:
    """:func:`read_geotiff` then :func:`city_from_height_map` (for a height-above-ground raster).

    No-data cells become ground (0 m): the true map is NaN-free and renders as paved ground there.
    ``style`` names the city (flights and disturbances are seeded with it).
    """
    g = read_geotiff(path)
    return city_from_height_map(g.heights, g.origin, g.res, render_res=render_res, seed=seed, style=style)
