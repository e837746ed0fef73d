"""Real cities: a renderable :class:`~sim.scene.City` from a user's city.

* :func:`city_from_raster`: a :class:`common.cityio.CityRaster` (any file :func:`common.cityio.load_city`
  reads: LAS/LAZ, CityJSON, CityGML, GeoTIFF) with its own labels and building instances;
* :func:`city_from_height_map`: a plain height raster without labels, labelled by
  :func:`common.cityio.labels.label_heights` first.

There is no street graph (:mod:`sim.flight` falls back to a lattice of free points).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from common import cityio
from common.cityio.labels import label_heights
from common.cityio.load import load_city
from sim.scene import BUILDING, FACADE_PALETTES, PLAZA, ROAD, TREE, WATER, City

OPEN_GROUND_M = 6.0
"""Ground cells farther than this from every building render as road, the others as paved plaza."""

MIN_SIDE_M = 240.0
"""An imported city narrower than this is set in open ground (flat, 0 m) up to this side, centred, so
that flights keep their 60 m border margin (:func:`sim.flight.fly`) with room for a 64-frame route on
the 40 m lattice inside it (200 m was measured too small: no flight over a 100 m tile); the 100-150 m
LiDAR and 3D-model tiles users often have would host no flight otherwise."""


def city_from_height_map(
    heights: np.ndarray,
    origin: tuple[float, float],
    res: float,
    render_res: float | None = None,
    seed: int = 0,
    style: str = "real",
) -> City:
    """A renderable :class:`~sim.city.City` from a plain height-above-ground map without labels (NaN ->
    0): the cells are labelled by :func:`common.cityio.labels.label_heights` (walls stay buildings),
    then :func:`city_from_raster`."""
    h = np.asarray(heights, dtype=np.float32)
    labels, ids = label_heights(h, res)
    return city_from_raster(
        cityio.CityRaster(hag=h, labels=labels, building_id=ids, origin=origin, res=res),
        render_res=render_res,
        seed=seed,
        style=style,
    )


def _assemble(
    h: np.ndarray,
    sem: np.ndarray,
    lab: np.ndarray,
    n: int,
    origin: tuple[float, float],
    res: float,
    k: int,
    render_res: float,
    seed: int,
    style: str,
) -> City:
    """The :class:`City` of heights ``h`` (H, W) metres, semantic classes ``sem`` and instances ``lab``
    (1..n) at ``res``, repeated ``k`` times onto ``render_res``; a seeded facade colour and material per
    building."""
    rng = np.random.default_rng(seed)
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
    # street graph: none; flights fall back to a lattice of free points (sim.flight)
    return City(
        style=style,
        seed=int(seed),
        res=render_res,
        origin=origin,
        heights=np.ascontiguousarray(up(h)),
        semantic=up(sem),
        instance=up(lab.astype(np.int32)),
        colors=np.stack(colors),
        material=np.array(mats, dtype=np.uint8),
        nav_res=float(res),
        sun=(1, 1, float(np.deg2rad(50))),
    )


def _render_factor(res: float, render_res: float | None) -> tuple[int, float]:
    """``(k, render_res)``: fine cells per map cell (``render_res`` default ``res / 4``, must divide it)."""
    render_res = res / 4 if render_res is None else float(render_res)
    k = int(round(res / render_res))
    if k < 1 or abs(k * render_res - res) > 1e-6 * res:
        raise ValueError(f"render_res must divide res={res}, got {render_res}")
    return k, render_res


def pad_to_side(r: cityio.CityRaster, min_side_m: float) -> cityio.CityRaster:
    """``r`` set in open ground up to ``min_side_m`` metres a side (centred; unchanged if it is as large
    already): heights 0, :data:`common.cityio.GROUND`, no building, the origin moved south-west so that
    the source's cells keep their coordinates."""
    H, W = r.hag.shape
    need = int(np.ceil(min_side_m / r.res - 1e-9))
    ph, pw = max(0, need - H), max(0, need - W)
    if ph == 0 and pw == 0:
        return r
    pad = ((ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2))
    return cityio.CityRaster(
        hag=np.pad(np.nan_to_num(r.hag, nan=0.0), pad),
        labels=np.pad(r.labels, pad, constant_values=cityio.GROUND),
        building_id=np.pad(r.building_id, pad),
        origin=(r.origin[0] - pad[1][0] * r.res, r.origin[1] - pad[0][0] * r.res),
        res=r.res,
        crs=r.crs,
        sources=list(r.sources),
        notes=[
            *r.notes,
            f"set in open ground from {W * r.res:.0f} x {H * r.res:.0f} m to {need * r.res:.0f} m a side",
        ],
    )


def city_from_raster(
    r: cityio.CityRaster,
    render_res: float | None = None,
    seed: int = 0,
    style: str = "real",
    min_side_m: float = 0.0,
) -> City:
    """A renderable :class:`~sim.city.City` from an imported city, with its own labels and buildings.

    ``r.hag`` float32 (H, W) metres (NaN -> 0 m, negative -> 0) at ``r.res`` becomes the navigation
    map; ``BUILDING`` cells render as buildings, one instance per ``r.building_id`` (building cells
    without an id: one instance per connected part), each with a seeded facade colour and material;
    ``VEGETATION`` as trees, ``WATER`` as water, ``GROUND`` as paved ground (road-grey farther than
    :data:`OPEN_GROUND_M` from buildings), as :func:`city_from_height_map` does. The south-west corner
    is (0, 0) (the source's origin and CRS stay in ``r``). ``render_res`` (default ``r.res / 4``) must
    divide ``r.res``; ``style`` names the city (flights and disturbances are seeded with it). A city
    narrower than ``min_side_m`` is first set in open ground (:func:`pad_to_side`).
    """
    r = pad_to_side(r, min_side_m)
    k, render_res = _render_factor(r.res, render_res)
    h = np.maximum(np.nan_to_num(r.hag, nan=0.0), 0.0).astype(np.float32)
    bld = r.labels == cityio.BUILDING
    ids = np.where(bld, r.building_id, 0)
    # instances 1..n in the order of the source's ids; unnamed building parts get their own
    uniq = np.unique(ids[ids > 0])
    lab = np.zeros(h.shape, np.int32)
    lab[ids > 0] = np.searchsorted(uniq, ids[ids > 0]) + 1
    parts, n_parts = ndimage.label(bld & (ids == 0))
    lab[parts > 0] = parts[parts > 0] + len(uniq)
    n = len(uniq) + n_parts
    veg = r.labels == cityio.VEGETATION
    water = r.labels == cityio.WATER
    open_ground = ndimage.distance_transform_edt(~bld) * r.res > OPEN_GROUND_M
    sem = np.full(h.shape, PLAZA, dtype=np.uint8)
    sem[open_ground] = ROAD
    sem[veg] = TREE
    sem[water] = WATER
    sem[bld] = BUILDING
    return _assemble(h, sem, lab, n, (0.0, 0.0), r.res, k, render_res, seed, style)


def read_city(
    path: str,
    *,
    res: float | None = None,
    dtm: str | None = None,
    footprints: str | None = None,
    allow_no_crs: bool = False,
) -> cityio.CityRaster:
    """The city in ``path`` (:func:`common.cityio.load_city`, options as there). What the importer
    refuses (a DSM given as a height above ground, a CRS in feet or none) is refused here too: a
    refusal is the user's to read, not to be papered over with a plain raster read."""
    return load_city(path, res=res, dtm=dtm, footprints=footprints, allow_no_crs=allow_no_crs)


def city_from_geotiff(path: str, render_res: float | None = None, seed: int = 0, style: str = "real") -> City:
    """The city of a height-above-ground GeoTIFF: :func:`read_city` (a source without a CRS is
    accepted) then :func:`city_from_raster`.

    No-data cells become ground (0 m): the true map is NaN-free and renders as paved ground there.
    ``style`` names the city (flights and disturbances are seeded with it).
    """
    return city_from_raster(read_city(path, allow_no_crs=True), render_res=render_res, seed=seed, style=style)
