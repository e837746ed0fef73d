"""Real priors: read a GeoTIFF DSM or height-above-ground raster into a height map, and make it a City.

Reading uses tifffile only. Georeferencing comes from the GeoTIFF tags ``ModelPixelScaleTag``
(33550: metres per pixel) and ``ModelTiepointTag`` (33922: raster point ``(i, j)`` <-> model point
``(X, Y)``), the raster type from the GeoKey ``GTRasterTypeGeoKey`` (1025: 1 = pixel is area, 2 = pixel
is point) and no-data from ``GDAL_NODATA`` (42113). Rotated rasters (``ModelTransformationTag``) are
not supported.

A GeoTIFF's first row is its northern edge; the returned map follows the project's grid convention
(docs/CONTRACTS.md): rows grow with y (north), cell ``(r, c)`` centred at
``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``, so the rows are flipped and ``origin`` is the
south-west corner in the raster's projected coordinates (e.g. UTM metres). No-data becomes NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import city as C


@dataclass
class GeoHeightMap:
    heights: np.ndarray
    """float32 (H, W) metres, NaN where the raster has no data; rows grow north."""
    origin: tuple[float, float]
    """(x0, y0): south-west corner in the raster's coordinates (metres)."""
    res: float
    """Metres per cell (square cells)."""
    crs: str = ""
    """The GeoTIFF's citation (e.g. 'NAD83 / UTM zone 18N'), empty if absent."""
    nodata: float | None = None


def read_geotiff(path: str, subtract_min: bool = False) -> GeoHeightMap:
    """Read band 1 of a GeoTIFF as a height map (see the module doc for the conventions).

    ``subtract_min`` shifts heights so that the lowest valid cell is 0 (for a DSM without a DTM).
    """
    import tifffile

    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        data = page.asarray()
        tags = page.tags
        scale = tags.get("ModelPixelScaleTag")
        tie = tags.get("ModelTiepointTag")
        if scale is None or tie is None:
            raise ValueError(f"{path}: not a GeoTIFF (no ModelPixelScaleTag / ModelTiepointTag)")
        if tags.get("ModelTransformationTag") is not None:
            raise ValueError(f"{path}: rotated rasters (ModelTransformationTag) are not supported")
        sx, sy = float(scale.value[0]), float(scale.value[1])
        i, j, _, X, Y, _ = (float(v) for v in tie.value[:6])
        nd_tag = tags.get("GDAL_NODATA")
        nodata = float(str(nd_tag.value).strip("\x00 ")) if nd_tag is not None else None
        raster_type = 1
        gk = tags.get("GeoKeyDirectoryTag")
        if gk is not None:
            v = list(gk.value)
            for k in range(4, len(v) - 3, 4):
                if v[k] == 1025 and v[k + 1] == 0:
                    raster_type = int(v[k + 3])
        crs = ""
        ga = tags.get("GeoAsciiParamsTag")
        if ga is not None:
            crs = str(ga.value).split("|")[0]
    if abs(sx - sy) > 1e-9 * max(sx, sy):
        raise ValueError(f"{path}: non-square pixels ({sx} x {sy}) are not supported")
    if data.ndim == 3:
        data = data[..., 0] if data.shape[-1] < data.shape[0] else data[0]
    h = data.astype(np.float32)
    if nodata is not None:
        h[h == np.float32(nodata)] = np.nan
    h[~np.isfinite(h)] = np.nan
    if raster_type == 2:  # pixel is point: the tiepoint is a pixel centre
        i, j = i - 0.5, j - 0.5
    n_rows = h.shape[0]
    x0 = X - i * sx
    y_top = Y + j * sy
    y0 = y_top - n_rows * sy
    h = np.ascontiguousarray(h[::-1])
    if subtract_min and np.isfinite(h).any():
        h = h - np.nanmin(h)
    return GeoHeightMap(heights=h, origin=(float(x0), float(y0)), res=sx, crs=crs, nodata=nodata)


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
) -> C.City:
    """A renderable :class:`~sim.city.City` from a height map (NaN -> 0).

    Colours follow a simple rule: cells at least :data:`BUILDING_MIN_M` high whose 3x3 neighbourhood
    is smooth (std below :data:`ROUGH_MAX_M`) are buildings (each connected part one instance with a
    seeded facade colour and material); other cells above 0.3 m are trees; the rest is paved ground,
    road-grey where the open ground is wide.
    ``render_res`` (default ``res / 4``) must divide ``res``; heights are repeated (nearest) onto it.
    ``local_origin`` puts the south-west corner at (0, 0) (recommended: UTM numbers are large).
    """
    from scipy import ndimage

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
    sem = np.full(h.shape, C.PLAZA, dtype=np.uint8)
    sem[open_ground & ~veg] = C.ROAD
    sem[veg] = C.TREE
    sem[bld] = C.BUILDING
    colors = [np.zeros(3, dtype=np.uint8)]
    mats = [0]
    for _ in range(n):
        m = int(rng.choice(4, p=[0.4, 0.2, 0.2, 0.2]))
        pal = C._PALETTES[m]
        colors.append(
            np.clip(pal[rng.integers(len(pal))] + rng.integers(-15, 16, 3), 0, 255).astype(np.uint8)
        )
        mats.append(m)
    up = lambda a: np.repeat(np.repeat(a, k, axis=0), k, axis=1)  # noqa: E731
    o = (0.0, 0.0) if local_origin else (float(origin[0]), float(origin[1]))
    H, W = h.shape
    # street graph: none; flights fall back to a lattice of free points (sim.flight)
    return C.City(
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


def city_from_geotiff(
    path: str, render_res: float | None = None, seed: int = 0, style: str = "real"
) -> C.City:
    """:func:`read_geotiff` then :func:`city_from_height_map` (for a height-above-ground raster).

    No-data cells become ground (0 m): the true map is NaN-free and renders as paved ground there.
    ``style`` names the city (flights and disturbances are seeded with it).
    """
    g = read_geotiff(path)
    return city_from_height_map(g.heights, g.origin, g.res, render_res=render_res, seed=seed, style=style)
