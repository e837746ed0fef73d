"""Procedural cities: seeded height fields with semantic and instance layers.

A :class:`City` is a fine 2.5D height field (the render resolution, 0.5 m outdoors by default) with
a semantic layer (road, building, tree, ...), an instance layer (one id per building, 0 for the rest)
and per-building colours and materials. :meth:`City.height_map` max-pools it to the navigation map
(2.0 m outdoors by default), which is the "true map" the mapper and the planner work on.

Grid convention (docs/CONTRACTS.md): cell ``(r, c)`` has its centre at
``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``; rows grow with y (north). Heights are float32
metres above the ground datum 0.

Styles are modelled on the paper's seven scenes (New York, Chicago, San Francisco, Las Vegas,
Shenzhen, Suzhou, Shanghai), plus an indoor floor plan (walls, furniture) for 2D navigation at 0.5 m.
The split follows the paper: three styles to train on, three others to test on, the rest to validate.
"""

from __future__ import annotations

import hashlib
import os
import re
import zlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import ndimage

from common.geotiff import read_geotiff

# --- semantic classes -------------------------------------------------------------------------------
GROUND = 0  # bare ground / grass verge
ROAD = 1
MARKING = 2  # road markings (lane lines, crosswalks, parking bays)
SIDEWALK = 3
BUILDING = 4
TREE = 5
LIGHT = 6  # street-light pole
WATER = 7
PARK = 8  # lawn
PLAZA = 9  # paved plaza / parking lot
HILL = 10  # grassy mound (an obstacle like any other)
WALL = 11  # indoor wall
FURNITURE = 12
FLOOR = 13  # indoor floor

SEMANTIC_NAMES = {
    GROUND: "ground",
    ROAD: "road",
    MARKING: "marking",
    SIDEWALK: "sidewalk",
    BUILDING: "building",
    TREE: "tree",
    LIGHT: "light",
    WATER: "water",
    PARK: "park",
    PLAZA: "plaza",
    HILL: "hill",
    WALL: "wall",
    FURNITURE: "furniture",
    FLOOR: "floor",
}

# --- building materials (facade look in the renderer) ------------------------------------------------
CONCRETE, GLASS, BRICK, PLASTER = 0, 1, 2, 3

# --- styles and the split -------------------------------------------------------------------------------
OUTDOOR_STYLES = (
    "highrise_grid",  # New York: dense high-rise street grid
    "downtown_mixed",  # Chicago: mixed downtown, tall core, lower fringe, parks
    "sprawl_blocks",  # San Francisco: sprawling large blocks, low/mid buildings, parking
    "midrise_trees",  # Shenzhen: dense mid-rise with many trees
    "lowrise_water",  # Suzhou: low-rise courtyards, canals and a lake
    "skyscraper_cluster",  # Las Vegas: a cluster of very tall towers, wide boulevards, low fringe
    "irregular_hills",  # Shanghai: irregular street layout, grassy hills
)
INDOOR_STYLES = ("indoor",)
STYLES = OUTDOOR_STYLES + INDOOR_STYLES

TRAIN_STYLES = ("highrise_grid", "skyscraper_cluster", "lowrise_water")  # paper: New York, Las Vegas, Suzhou
TEST_STYLES = ("sprawl_blocks", "midrise_trees", "downtown_mixed")  # paper: San Francisco, Shenzhen, Chicago
VAL_STYLES = ("irregular_hills",)  # the remaining outdoor style (paper: Shanghai)
# The indoor style is split by seed instead (see sim/README.md): it has one style only.

OUTDOOR_SIZE_M = 1024.0
OUTDOOR_RENDER_RES = 0.5
OUTDOOR_NAV_RES = 2.0
INDOOR_SIZE_M = 32.0
INDOOR_RENDER_RES = 0.05
INDOOR_NAV_RES = 0.25
INDOOR_CEILING_M = 2.8

BLOCK = 8
"""Fine cells per side of a block of the renderer's per-block max-height map."""
SUPER_BLOCK = 32
"""Fine cells per side of a super block (the numba renderer's coarser skip level); a multiple of BLOCK."""


@dataclass
class City:
    """A generated (or imported) scene.

    All layers are ``(H, W)`` at ``res`` metres per cell, indexed ``[row, col]`` with rows growing north.
    """

    style: str
    seed: int
    res: float
    """Render resolution, metres per fine cell."""
    origin: tuple[float, float]
    """``(x0, y0)``: world position of the grid's south-west corner (metres)."""
    heights: np.ndarray
    """float32 (H, W) metres above ground."""
    semantic: np.ndarray
    """uint8 (H, W), one of the module's class constants."""
    instance: np.ndarray
    """int32 (H, W): building id (1..K), 0 for non-buildings."""
    colors: np.ndarray
    """uint8 (K + 1, 3): facade colour of each building id (row 0 unused)."""
    material: np.ndarray
    """uint8 (K + 1,): facade material of each building id (CONCRETE, GLASS, BRICK, PLASTER)."""
    nav_res: float = OUTDOOR_NAV_RES
    """Default resolution of :meth:`height_map`."""
    indoor: bool = False
    ceiling: float | None = None
    """Ceiling height for indoor scenes (rays rising above it hit a ceiling), None outdoors."""
    sun: tuple[int, int, float] = (1, 1, np.deg2rad(50.0))
    """Sun direction as a grid step ``(dcol, drow)`` towards the sun and an elevation (radians)."""
    graph_nodes: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """float64 (N, 2): street (or corridor) graph nodes, world x, y metres."""
    graph_edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    """int64 (E, 2): undirected edges between graph nodes."""

    # ---------------------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the map in metres (x, y)."""
        return self.heights.shape[1] * self.res, self.heights.shape[0] * self.res

    def _factor(self, res: float) -> int:
        k = int(round(res / self.res))
        if k < 1 or abs(k * self.res - res) > 1e-6 * res:
            raise ValueError(
                f"res must be an integer multiple of the render resolution {self.res}, got {res}"
            )
        H, W = self.heights.shape
        if H % k or W % k:
            raise ValueError(f"map of {H}x{W} cells does not divide into {k}x{k} blocks")
        return k

    def height_map(self, res: float | None = None) -> np.ndarray:
        """Navigation map: float32 ``(H/k, W/k)`` metres, max-pooled (conservative), same origin.

        ``res`` defaults to :attr:`nav_res`; it must be an integer multiple of :attr:`res`.
        """
        res = self.nav_res if res is None else float(res)
        key = ("height", res)
        if key not in self._maps:
            k = self._factor(res)
            H, W = self.heights.shape
            self._maps[key] = self.heights.reshape(H // k, k, W // k, k).max(axis=(1, 3)).astype(np.float32)
        return self._maps[key].copy()

    def instance_map(self, res: float | None = None) -> np.ndarray:
        """Building ids at a coarser resolution: int32, the id of the highest fine cell of each block."""
        res = self.nav_res if res is None else float(res)
        mkey = ("instance", res)
        if mkey not in self._maps:
            k = self._factor(res)
            H, W = self.heights.shape
            h = (
                self.heights.reshape(H // k, k, W // k, k)
                .transpose(0, 2, 1, 3)
                .reshape(H // k, W // k, k * k)
            )
            ins = (
                self.instance.reshape(H // k, k, W // k, k)
                .transpose(0, 2, 1, 3)
                .reshape(H // k, W // k, k * k)
            )
            # Prefer building cells: lift them above any non-building cell of the block.
            key = h + np.where(ins > 0, 1e4, 0.0).astype(np.float32)
            a = np.argmax(key, axis=2)
            self._maps[mkey] = np.take_along_axis(ins, a[..., None], axis=2)[..., 0].astype(np.int32)
        return self._maps[mkey].copy()

    def ground_map(self, res: float | None = None) -> np.ndarray:
        """Heights with buildings removed (trees, hills, lights kept): float32 at ``res``.

        The disturbances put this under a deleted or moved building.
        """
        res = self.nav_res if res is None else float(res)
        key = ("ground", res)
        if key not in self._maps:
            k = self._factor(res)
            H, W = self.heights.shape
            # Buildings stand on flat ground (hills are not built on), so the ground under them is 0.
            h = np.where(self.instance > 0, np.float32(0.0), self.heights)
            self._maps[key] = h.reshape(H // k, k, W // k, k).max(axis=(1, 3)).astype(np.float32)
        return self._maps[key].copy()

    @cached_property
    def _maps(self) -> dict:
        return {}

    # --- renderer helpers (cached) ------------------------------------------------------------------
    @cached_property
    def block_max(self) -> np.ndarray:
        """float32 ``(ceil(H/B), ceil(W/B))``: max height of each ``BLOCK x BLOCK`` block of fine cells."""
        H, W = self.heights.shape
        hb, wb = -(-H // BLOCK), -(-W // BLOCK)
        pad = np.zeros((hb * BLOCK, wb * BLOCK), dtype=np.float32)
        pad[:H, :W] = self.heights
        return np.ascontiguousarray(pad.reshape(hb, BLOCK, wb, BLOCK).max(axis=(1, 3)))

    @cached_property
    def super_max(self) -> np.ndarray:
        """float32: max height of each ``SUPER_BLOCK x SUPER_BLOCK`` block of fine cells."""
        H, W = self.heights.shape
        k = SUPER_BLOCK // BLOCK
        bm = self.block_max
        hb, wb = -(-bm.shape[0] // k), -(-bm.shape[1] // k)
        pad = np.zeros((hb * k, wb * k), dtype=np.float32)
        pad[: bm.shape[0], : bm.shape[1]] = bm
        return np.ascontiguousarray(pad.reshape(hb, k, wb, k).max(axis=(1, 3)))

    @cached_property
    def shadow_height(self) -> np.ndarray:
        """float32 (H, W): a point above cell (r, c) at height z is in the sun iff ``z >= shadow_height``.

        ``max_s h(p + s d) - s |d| res tan(elev)`` over the steps ``s >= 1`` along the sun's grid step
        ``d``, computed by doubling (exact on the grid samples of the sun line).
        """
        dc, dr, elev = self.sun
        if self.indoor:
            return np.full(self.heights.shape, -1.0, dtype=np.float32)
        drop = float(np.hypot(dc, dr) * self.res * np.tan(elev))
        m = _shift(self.heights, dr, dc) - drop
        n = 1
        hmax = float(self.heights.max())
        while n * drop < hmax + drop:
            m = np.maximum(m, _shift(m, n * dr, n * dc) - n * drop)
            n *= 2
        return m.astype(np.float32)

    def to_npz(self, path: str) -> None:
        """Save the true navigation map and the city's layers (``vgf-sim city``)."""
        np.savez_compressed(
            path,
            heights=self.height_map(),
            origin=np.array(self.origin, dtype=np.float64),
            res=np.float64(self.nav_res),
            fine_heights=self.heights,
            fine_res=np.float64(self.res),
            semantic=self.semantic,
            instance=self.instance,
            style=np.array(self.style),
            seed=np.int64(self.seed),
            graph_nodes=self.graph_nodes,
            graph_edges=self.graph_edges,
        )


def _shift(a: np.ndarray, dr: int, dc: int, fill: float = -1e9) -> np.ndarray:
    """``out[r, c] = a[r + dr, c + dc]`` (``fill`` outside)."""
    H, W = a.shape
    out = np.full_like(a, fill)
    if abs(dr) >= H or abs(dc) >= W:
        return out
    rs_out = slice(max(0, -dr), min(H, H - dr))
    cs_out = slice(max(0, -dc), min(W, W - dc))
    rs_in = slice(max(0, dr), min(H, H + dr))
    cs_in = slice(max(0, dc), min(W, W + dc))
    out[rs_out, cs_out] = a[rs_in, cs_in]
    return out


# =====================================================================================================
# Generation
# =====================================================================================================

_SUN_STEPS = ((1, 1), (2, 1), (1, 2), (-1, 1), (-2, 1), (-1, 2), (1, -2), (2, -1), (-1, -1), (-2, -1))


@dataclass(frozen=True)
class _StyleParams:
    block_x: tuple[float, float]
    block_y: tuple[float, float]
    street: tuple[float, float]
    lot: tuple[float, float]
    setback: tuple[float, float]
    height_p: tuple[float, float, float]  # share of buildings below 10 m, 10-30 m, above 30 m
    hmax: float
    types: tuple[float, float, float, float]  # box, L, courtyard, tower-on-podium
    park_p: float
    street_trees: float  # probability of a tree at each sidewalk slot
    lot_trees: float  # trees per 100 m^2 of open lot ground
    centre: float = 0.0  # 0: uniform heights; >0: tall core (strength)
    parking_p: float = 0.0
    water: bool = False
    irregular: bool = False
    hills: bool = False
    materials: tuple[float, float, float, float] = (0.4, 0.25, 0.2, 0.15)


_PARAMS = {
    "highrise_grid": _StyleParams(
        (60, 90),
        (45, 70),
        (14, 20),
        (18, 32),
        (0, 1.5),
        (0.14, 0.32, 0.54),
        170,
        (0.35, 0.2, 0.1, 0.35),
        0.04,
        0.25,
        0.3,
        materials=(0.35, 0.3, 0.25, 0.1),
    ),
    "downtown_mixed": _StyleParams(
        (80, 120),
        (80, 120),
        (16, 24),
        (20, 40),
        (0, 3),
        (0.3, 0.36, 0.34),
        200,
        (0.35, 0.2, 0.2, 0.25),
        0.1,
        0.4,
        0.6,
        centre=1.5,
        materials=(0.35, 0.35, 0.15, 0.15),
    ),
    "sprawl_blocks": _StyleParams(
        (130, 210),
        (120, 200),
        (18, 26),
        (35, 65),
        (4, 10),
        (0.5, 0.38, 0.12),
        60,
        (0.5, 0.3, 0.15, 0.05),
        0.12,
        0.35,
        0.5,
        parking_p=0.2,
        materials=(0.45, 0.1, 0.15, 0.3),
    ),
    "midrise_trees": _StyleParams(
        (60, 100),
        (60, 100),
        (12, 18),
        (18, 30),
        (2, 5),
        (0.22, 0.52, 0.26),
        80,
        (0.4, 0.25, 0.25, 0.1),
        0.12,
        0.85,
        2.5,
        materials=(0.4, 0.2, 0.1, 0.3),
    ),
    "lowrise_water": _StyleParams(
        (45, 80),
        (45, 80),
        (8, 14),
        (14, 26),
        (0, 2),
        (0.6, 0.32, 0.08),
        45,
        (0.3, 0.25, 0.45, 0.0),
        0.1,
        0.4,
        1.2,
        water=True,
        materials=(0.15, 0.05, 0.4, 0.4),
    ),
    "skyscraper_cluster": _StyleParams(
        (90, 140),
        (90, 140),
        (20, 34),
        (30, 60),
        (3, 8),
        (0.45, 0.17, 0.38),
        280,
        (0.4, 0.1, 0.0, 0.5),
        0.08,
        0.5,
        0.5,
        centre=2.5,
        parking_p=0.15,
        materials=(0.3, 0.5, 0.05, 0.15),
    ),
    "irregular_hills": _StyleParams(
        (0, 0),
        (0, 0),
        (10, 16),
        (16, 30),
        (1, 3),
        (0.35, 0.42, 0.23),
        90,
        (0.4, 0.25, 0.15, 0.2),
        0.1,
        0.5,
        1.0,
        irregular=True,
        hills=True,
    ),
}

_PALETTES = {
    CONCRETE: np.array([[180, 178, 170], [160, 158, 152], [200, 195, 185], [140, 140, 138], [190, 184, 168]]),
    GLASS: np.array([[90, 120, 140], [70, 100, 125], [110, 135, 150], [60, 85, 100], [120, 140, 130]]),
    BRICK: np.array([[150, 80, 60], [170, 100, 70], [130, 70, 55], [160, 110, 85], [120, 60, 45]]),
    PLASTER: np.array([[225, 210, 180], [215, 190, 160], [230, 220, 200], [200, 175, 140], [235, 200, 170]]),
}


class _Canvas:
    """Layers under construction plus painting helpers (metres in, cells out)."""

    def __init__(self, n_rows: int, n_cols: int, res: float, origin: tuple[float, float]):
        self.res = res
        self.origin = origin
        self.h = np.zeros((n_rows, n_cols), dtype=np.float32)
        self.sem = np.zeros((n_rows, n_cols), dtype=np.uint8)
        self.inst = np.zeros((n_rows, n_cols), dtype=np.int32)
        self.occupied = np.zeros((n_rows, n_cols), dtype=bool)  # roads, water, buildings, reserved
        self.colors: list[np.ndarray] = [np.zeros(3, dtype=np.uint8)]
        self.materials: list[int] = [0]
        self.xs = origin[0] + (np.arange(n_cols) + 0.5) * res
        self.ys = origin[1] + (np.arange(n_rows) + 0.5) * res

    def span(self, a: float, b: float, axis: int) -> slice:
        """Cells whose centre lies in ``[a, b)`` along x (axis 0) or y (axis 1)."""
        o = self.origin[axis]
        n = self.h.shape[1 - axis]
        i0 = int(np.clip(np.ceil((a - o) / self.res - 0.5), 0, n))
        i1 = int(np.clip(np.ceil((b - o) / self.res - 0.5), 0, n))
        return slice(i0, max(i0, i1))

    def rect(self, xa: float, xb: float, ya: float, yb: float) -> tuple[slice, slice]:
        return self.span(ya, yb, 1), self.span(xa, xb, 0)

    def new_building(self, rng: np.random.Generator, mat_p) -> int:
        mat = int(rng.choice(4, p=np.asarray(mat_p) / np.sum(mat_p)))
        pal = _PALETTES[mat]
        col = pal[rng.integers(len(pal))] + rng.integers(-15, 16, size=3)
        self.colors.append(np.clip(col, 0, 255).astype(np.uint8))
        self.materials.append(mat)
        return len(self.colors) - 1

    def put(
        self,
        sl: tuple[slice, slice],
        height: float,
        sem: int,
        inst: int = 0,
        mask: np.ndarray | None = None,
        occupy: bool = True,
    ) -> None:
        h = self.h[sl]
        if mask is None:
            mask = np.ones(h.shape, dtype=bool)
        self.h[sl] = np.where(mask, height, h)
        self.sem[sl] = np.where(mask, sem, self.sem[sl])
        self.inst[sl] = np.where(mask, inst, self.inst[sl])
        if occupy:
            self.occupied[sl] |= mask

    def tree(self, x: float, y: float, radius: float, height: float, rng: np.random.Generator) -> None:
        sl = self.rect(x - radius, x + radius, y - radius, y + radius)
        if sl[0].stop <= sl[0].start or sl[1].stop <= sl[1].start:
            return
        dx = self.xs[sl[1]][None, :] - x
        dy = self.ys[sl[0]][:, None] - y
        d = np.sqrt(dx * dx + dy * dy) / radius
        inside = d < 1.0
        trunk = height * 0.35
        crown = trunk + (height - trunk) * np.sqrt(np.clip(1.0 - d * d, 0.0, 1.0))
        crown = crown * (0.93 + 0.07 * rng.random(crown.shape))
        cur = self.h[sl]
        free = self.inst[sl] == 0
        m = inside & free & (crown > cur) & (self.sem[sl] != WATER)
        self.h[sl] = np.where(m, crown, cur).astype(np.float32)
        self.sem[sl] = np.where(m, TREE, self.sem[sl])

    def finish(
        self, style: str, seed: int, nav_res: float, sun, nodes, edges, indoor=False, ceiling=None
    ) -> City:
        return City(
            style=style,
            seed=int(seed),
            res=self.res,
            origin=(float(self.origin[0]), float(self.origin[1])),
            heights=np.ascontiguousarray(self.h, dtype=np.float32),
            semantic=self.sem,
            instance=self.inst,
            colors=np.stack(self.colors).astype(np.uint8),
            material=np.array(self.materials, dtype=np.uint8),
            nav_res=nav_res,
            indoor=indoor,
            ceiling=ceiling,
            sun=sun,
            graph_nodes=np.asarray(nodes, dtype=np.float64).reshape(-1, 2),
            graph_edges=np.asarray(edges, dtype=np.int64).reshape(-1, 2),
        )


def _rng_for(style: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(style.encode()), int(seed) & 0xFFFFFFFF, int(seed) >> 32])


# --- external styles: imported height maps (GeoTIFF) -----------------------------------------------------
EXTERNAL_STYLES: dict[str, dict] = {}
"""Registered external styles: name -> ``{"kind": "geotiff", "path": absolute path, "sha256": hex}``.

:func:`generate` builds them with :func:`city_from_geotiff` (the seed only picks facade
colours; ``size_m`` is ignored: the scene is the whole raster). Register with :func:`register_external`,
or from a dataset's manifest with :func:`pipeline.dataset.register_from_manifest`."""

_EXTERNAL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def file_sha256(path: str) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def register_external(name: str, path: str, sha256: str | None = None) -> dict:
    """Make ``generate(name, seed)`` build the city of the GeoTIFF height-above-ground raster ``path``.

    ``sha256`` (if given) must match the file's checksum, else :class:`ValueError` (the raster changed
    since a dataset was written over it). A name of a procedural style is refused; registering a name
    again replaces the entry. Returns the entry (see :data:`EXTERNAL_STYLES`).
    """
    if name in STYLES or not _EXTERNAL_NAME.match(name or ""):
        raise ValueError(f"bad external style name {name!r} (a procedural style name, or not [A-Za-z0-9_.-])")
    path = os.path.abspath(os.path.expanduser(str(path)))
    if not os.path.isfile(path):
        raise FileNotFoundError(f"external style {name!r}: no file {path}")
    digest = file_sha256(path)
    if sha256 and digest != sha256.lower():
        raise ValueError(f"external style {name!r}: {path} has sha256 {digest}, expected {sha256}")
    entry = {"kind": "geotiff", "path": path, "sha256": digest}
    EXTERNAL_STYLES[name] = entry
    return dict(entry)


def is_style(name: str) -> bool:
    """A procedural style (:data:`STYLES`) or a registered external one (:data:`EXTERNAL_STYLES`)."""
    return name in STYLES or name in EXTERNAL_STYLES


def generate(style: str, seed: int, size_m: float | None = None, render_res: float | None = None) -> City:
    """Generate a city of ``style`` (one of :data:`STYLES`), deterministic in ``(style, seed)``.

    ``size_m`` is the side of the square scene (default 1024 m outdoors, 32 m indoors) and
    ``render_res`` the fine cell size (default 0.5 m outdoors, 0.05 m indoors). The side is rounded
    to a whole number of navigation cells (2 m outdoors, 0.25 m indoors).
    A registered external style (:func:`register_external`) is its raster, whatever ``size_m``.
    """
    if style in EXTERNAL_STYLES:
        return city_from_geotiff(
            EXTERNAL_STYLES[style]["path"], render_res=render_res, seed=seed, style=style
        )
    if style not in STYLES:
        raise ValueError(f"unknown style {style!r}; choose one of {STYLES} or register an external one")
    if style in INDOOR_STYLES:
        return _generate_indoor(style, seed, size_m or INDOOR_SIZE_M, render_res or INDOOR_RENDER_RES)
    size_m = OUTDOOR_SIZE_M if size_m is None else float(size_m)
    res = OUTDOOR_RENDER_RES if render_res is None else float(render_res)
    k = int(round(OUTDOOR_NAV_RES / res))
    if k < 1 or abs(k * res - OUTDOOR_NAV_RES) > 1e-9:
        raise ValueError(f"render_res must divide {OUTDOOR_NAV_RES} m, got {res}")
    n_nav = max(int(round(size_m / OUTDOOR_NAV_RES)), 8)
    n = n_nav * k
    size = n * res
    rng = _rng_for(style, seed)
    p = _PARAMS[style]
    cv = _Canvas(n, n, res, (0.0, 0.0))
    sun = (*_SUN_STEPS[int(rng.integers(len(_SUN_STEPS)))], float(np.deg2rad(rng.uniform(35, 62))))
    if p.irregular:
        nodes, edges, lots = _irregular_layout(cv, p, size, rng)
    else:
        nodes, edges, lots = _grid_layout(cv, p, size, rng)
    for lot in lots:
        _fill_lot(cv, p, lot, size, rng)
    if p.irregular:  # open ground between the buildings: a few trees
        cells = np.argwhere(~cv.occupied & (cv.sem == GROUND))
        n_t = int(len(cells) * cv.res**2 / 100.0 * p.lot_trees * 0.5)
        for r, c in cells[rng.choice(len(cells), size=min(n_t, len(cells)), replace=False)]:
            cv.tree(cv.xs[c], cv.ys[r], rng.uniform(1.5, 3.5), rng.uniform(5, 13), rng)
    if p.hills:
        _hills(cv, size, rng)
    return cv.finish(style, seed, OUTDOOR_NAV_RES, sun, nodes, edges)


# --- street layouts -------------------------------------------------------------------------------------


def _intervals(
    size: float, block: tuple[float, float], street: tuple[float, float], rng
) -> tuple[list, list]:
    """Alternate streets and blocks along one axis: (streets [(a, b)], blocks [(a, b)])."""
    streets, blocks = [], []
    x = -rng.uniform(0.2, 0.8) * block[1]
    while x < size:
        w = rng.uniform(*street)
        streets.append((x, x + w))
        x += w
        b = rng.uniform(*block)
        blocks.append((x, x + b))
        x += b
    return streets, blocks


def _grid_layout(cv: _Canvas, p: _StyleParams, size: float, rng):
    sx, bx = _intervals(size, p.block_x, p.street, rng)
    sy, by = _intervals(size, p.block_y, p.street, rng)
    if p.centre > 2.0:  # boulevards: every third street is wider
        sx = [(a, b + (8.0 if i % 3 == 1 else 0.0)) for i, (a, b) in enumerate(sx)]
        sy = [(a, b + (8.0 if i % 3 == 1 else 0.0)) for i, (a, b) in enumerate(sy)]
        bx = [(sx[i][1], sx[i + 1][0]) for i in range(len(sx) - 1)]
        by = [(sy[i][1], sy[i + 1][0]) for i in range(len(sy) - 1)]
    canals_x = {i for i in range(len(sx)) if p.water and rng.random() < 0.25}
    canals_y = {i for i in range(len(sy)) if p.water and rng.random() < 0.25}
    X, Y = cv.xs, cv.ys
    road_c = np.zeros(X.shape, dtype=bool)
    road_r = np.zeros(Y.shape, dtype=bool)
    canal_c = np.zeros(X.shape, dtype=bool)
    canal_r = np.zeros(Y.shape, dtype=bool)
    mark_c = np.zeros(X.shape, dtype=bool)
    mark_r = np.zeros(Y.shape, dtype=bool)
    for i, (a, b) in enumerate(sx):
        road_c |= (X >= a) & (X < b)
        if i in canals_x:
            canal_c |= (X >= a + 2) & (X < b - 2)
        mark_c |= np.abs(X - 0.5 * (a + b)) < 0.3
    for i, (a, b) in enumerate(sy):
        road_r |= (Y >= a) & (Y < b)
        if i in canals_y:
            canal_r |= (Y >= a + 2) & (Y < b - 2)
        mark_r |= np.abs(Y - 0.5 * (a + b)) < 0.3
    road = road_c[None, :] | road_r[:, None]
    inter = road_c[None, :] & road_r[:, None]
    cv.sem[road] = ROAD
    cv.occupied[road] = True
    dash_y = (np.floor(Y / 3.0) % 2 == 0)[:, None]
    dash_x = (np.floor(X / 3.0) % 2 == 0)[None, :]
    cv.sem[(mark_c[None, :] & dash_y & ~inter)] = MARKING
    cv.sem[(mark_r[:, None] & dash_x & ~inter)] = MARKING
    # crosswalk stripes just outside each intersection
    near_c = np.zeros(X.shape, dtype=bool)
    near_r = np.zeros(Y.shape, dtype=bool)
    for a, b in sx:
        near_c |= ((X >= a - 4) & (X < a - 1)) | ((X >= b + 1) & (X < b + 4))
    for a, b in sy:
        near_r |= ((Y >= a - 4) & (Y < a - 1)) | ((Y >= b + 1) & (Y < b + 4))
    stripes_y = (np.floor(Y / 1.0) % 2 == 0)[:, None]
    stripes_x = (np.floor(X / 1.0) % 2 == 0)[None, :]
    cv.sem[road_c[None, :] & near_r[:, None] & stripes_x & ~inter] = MARKING
    cv.sem[road_r[:, None] & near_c[None, :] & stripes_y & ~inter] = MARKING
    canal = (canal_c[None, :] & ~road_r[:, None]) | (canal_r[:, None] & ~road_c[None, :])
    cv.sem[canal] = WATER
    # street graph: intersections of street centre lines
    xc = [0.5 * (a + b) for a, b in sx]
    yc = [0.5 * (a + b) for a, b in sy]
    nodes, index = [], {}
    for i, x in enumerate(xc):
        for j, y in enumerate(yc):
            if 0 < x < size and 0 < y < size:
                index[(i, j)] = len(nodes)
                nodes.append((x, y))
    edges = []
    for (i, j), k in index.items():
        for di, dj in ((1, 0), (0, 1)):
            m = index.get((i + di, j + dj))
            if m is not None and not ((di == 1 and j in canals_y) or (dj == 1 and i in canals_x)):
                edges.append((k, m))
    # blocks -> sidewalk ring + lots
    lots = []
    for xa, xb in bx:
        for ya, yb in by:
            if xb <= 0 or ya >= size or xa >= size or yb <= 0:
                continue
            _sidewalk_block(cv, p, (xa, xb, ya, yb), rng)
            if p.water and rng.random() < 0.06:
                _pond(cv, (xa + 3, xb - 3, ya + 3, yb - 3), rng)
                continue
            lots.extend(_split_lots(xa + 3, xb - 3, ya + 3, yb - 3, p.lot, rng))
    return nodes, edges, lots


def _sidewalk_block(cv: _Canvas, p: _StyleParams, blk, rng) -> None:
    xa, xb, ya, yb = blk
    outer = cv.rect(xa, xb, ya, yb)
    inner = cv.rect(xa + 3, xb - 3, ya + 3, yb - 3)
    cv.sem[outer] = SIDEWALK
    cv.occupied[outer] = True
    cv.sem[inner] = GROUND
    cv.occupied[inner] = False
    # trees and street lights along the sidewalk, 1.5 m from the kerb
    per = []
    for x in np.arange(xa + 4, xb - 4, 9.0):
        per += [(x, ya + 1.5), (x, yb - 1.5)]
    for y in np.arange(ya + 4, yb - 4, 9.0):
        per += [(xa + 1.5, y), (xb - 1.5, y)]
    for k, (x, y) in enumerate(per):
        if rng.random() < p.street_trees:
            cv.tree(x, y, rng.uniform(1.5, 3.2), rng.uniform(5.0, 13.0), rng)
        elif k % 3 == 0:
            sl = cv.rect(x - 0.25, x + 0.25, y - 0.25, y + 0.25)
            cv.put(sl, rng.uniform(6.0, 9.0), LIGHT)


def _pond(cv: _Canvas, rect, rng) -> None:
    xa, xb, ya, yb = rect
    sl = cv.rect(xa, xb, ya, yb)
    cx, cy = 0.5 * (xa + xb), 0.5 * (ya + yb)
    rx, ry = 0.5 * (xb - xa), 0.5 * (yb - ya)
    dx = (cv.xs[sl[1]][None, :] - cx) / rx
    dy = (cv.ys[sl[0]][:, None] - cy) / ry
    m = dx * dx + dy * dy < 0.85
    cv.sem[sl] = np.where(m, WATER, PARK)
    cv.occupied[sl] = True


def _split_lots(xa, xb, ya, yb, lot, rng, depth=0) -> list:
    w, h = xb - xa, yb - ya
    if w < 6 or h < 6:
        return []
    if (max(w, h) <= lot[1] and rng.random() < 0.7) or max(w, h) < lot[0] * 1.6 or depth > 8:
        return [(xa, xb, ya, yb)]
    f = rng.uniform(0.35, 0.65)
    if w >= h:
        xm = xa + f * w
        return _split_lots(xa, xm, ya, yb, lot, rng, depth + 1) + _split_lots(
            xm, xb, ya, yb, lot, rng, depth + 1
        )
    ym = ya + f * h
    return _split_lots(xa, xb, ya, ym, lot, rng, depth + 1) + _split_lots(xa, xb, ym, yb, lot, rng, depth + 1)


def _irregular_layout(cv: _Canvas, p: _StyleParams, size: float, rng):
    """Voronoi blocks: streets along the bisectors of random seed points; buildings rotated per block."""
    from scipy.spatial import Voronoi, cKDTree

    n_seeds = max(int((size / 85.0) ** 2), 6)
    pts = rng.uniform(-0.05 * size, 1.05 * size, size=(n_seeds, 2))
    tree = cKDTree(pts)
    step = 1.0 if cv.res <= 1.0 else cv.res
    k = max(int(round(step / cv.res)), 1)
    n_c = cv.h.shape[0] // k
    g = (np.arange(n_c) + 0.5) * (k * cv.res)
    gx, gy = np.meshgrid(g, g)
    q = np.stack([gx.ravel(), gy.ravel()], axis=1)
    d, idx = tree.query(q, k=2)
    p1, p2 = pts[idx[:, 0]], pts[idx[:, 1]]
    bis = (d[:, 1] ** 2 - d[:, 0] ** 2) / (2.0 * np.linalg.norm(p2 - p1, axis=1))
    widths = rng.uniform(*p.street, size=n_seeds)
    w = 0.5 * (widths[idx[:, 0]] + widths[idx[:, 1]])
    dist = np.repeat(np.repeat(bis.reshape(n_c, n_c), k, 0), k, 1)
    wfull = np.repeat(np.repeat(w.reshape(n_c, n_c), k, 0), k, 1)
    region = np.repeat(np.repeat(idx[:, 0].reshape(n_c, n_c), k, 0), k, 1)
    road = dist < wfull / 2
    side = (dist >= wfull / 2) & (dist < wfull / 2 + 3.0)
    cv.sem[road] = ROAD
    cv.sem[np.abs(dist) < 0.3] = MARKING
    cv.sem[side] = SIDEWALK
    cv.occupied[road | side] = True
    # graph from the Voronoi diagram's finite ridges inside the map
    vor = Voronoi(pts)
    verts = vor.vertices
    inside = np.all((verts > 20) & (verts < size - 20), axis=1)
    remap = -np.ones(len(verts), dtype=np.int64)
    nodes = []
    for i in np.nonzero(inside)[0]:
        remap[i] = len(nodes)
        nodes.append(tuple(verts[i]))
    edges = [
        (remap[a], remap[b]) for a, b in vor.ridge_vertices if a >= 0 and b >= 0 and inside[a] and inside[b]
    ]
    # sidewalk trees: sample points in the sidewalk band
    cand = np.argwhere(side)
    n_trees = int(len(cand) * (cv.res**2) / 60.0 * p.street_trees)
    for r, c in cand[rng.choice(len(cand), size=min(n_trees, len(cand)), replace=False)] if len(cand) else []:
        cv.tree(cv.xs[c], cv.ys[r], rng.uniform(1.5, 3.0), rng.uniform(5.0, 12.0), rng)
    lots = []
    angles = rng.uniform(0, np.pi / 2, size=n_seeds)
    for s in range(n_seeds):
        lots.append(("region", s, angles[s], region, pts[s]))
    return nodes, edges, lots


def _hills(cv: _Canvas, size: float, rng) -> None:
    """Grassy mounds in open ground (not on streets or buildings), up to ~14 m."""
    n = int(rng.integers(3, 6))
    X, Y = np.meshgrid(cv.xs, cv.ys)
    bump = np.zeros_like(cv.h)
    for _ in range(n):
        cx, cy = rng.uniform(0.1, 0.9, size=2) * size
        s = rng.uniform(30, 70)
        bump = np.maximum(bump, rng.uniform(6, 14) * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s * s)))
    m = (bump > 1.0) & (cv.inst == 0) & (cv.sem != ROAD) & (cv.sem != MARKING) & (cv.sem != SIDEWALK)
    m &= cv.sem != WATER
    top = np.maximum(cv.h, bump)
    cv.sem[m & (cv.sem != TREE)] = HILL
    cv.h[m] = np.where(cv.sem[m] == TREE, cv.h[m] + bump[m], top[m])


# --- buildings ------------------------------------------------------------------------------------------


def _sample_height(p: _StyleParams, rng, centre_w: float) -> float:
    lo, mid, hi = p.height_p
    if p.centre > 0:
        f = np.exp(p.centre * (centre_w - 0.5))
        hi, lo = hi * f, lo / f
    s = lo + mid + hi
    u = rng.random() * s
    if u < lo:
        return float(rng.uniform(3.5, 9.5))
    if u < lo + mid:
        return float(rng.uniform(11.0, 29.0))
    return float(np.exp(rng.uniform(np.log(32.0), np.log(p.hmax))))


def _fill_lot(cv: _Canvas, p: _StyleParams, lot, size: float, rng) -> None:
    if lot[0] == "region":
        _fill_region(cv, p, lot, size, rng)
        return
    xa, xb, ya, yb = lot
    cx, cy = 0.5 * (xa + xb) / size - 0.5, 0.5 * (ya + yb) / size - 0.5
    cw = float(np.exp(-(cx * cx + cy * cy) / (2 * 0.18**2)))
    u = rng.random()
    if u < p.park_p:
        sl = cv.rect(xa, xb, ya, yb)
        cv.sem[sl] = PARK
        n_t = int((xb - xa) * (yb - ya) / 100.0 * max(p.lot_trees, 0.4))
        for _ in range(n_t):
            cv.tree(
                rng.uniform(xa, xb), rng.uniform(ya, yb), rng.uniform(2.0, 4.5), rng.uniform(6.0, 16.0), rng
            )
        return
    if u < p.park_p + p.parking_p:
        sl = cv.rect(xa, xb, ya, yb)
        cv.sem[sl] = PLAZA
        bays = (np.mod(cv.xs[sl[1]], 2.6) < 0.3)[None, :] & (np.mod(cv.ys[sl[0]], 12.0) < 5.0)[:, None]
        cv.sem[sl] = np.where(bays, MARKING, PLAZA)
        return
    sb = rng.uniform(*p.setback)
    xa2, xb2, ya2, yb2 = xa + sb, xb - sb, ya + sb, yb - sb
    if xb2 - xa2 < 5 or yb2 - ya2 < 5:
        return
    h = _sample_height(p, rng, cw)
    t = int(rng.choice(4, p=np.asarray(p.types) / np.sum(p.types)))
    bid = cv.new_building(rng, p.materials)
    w, d = xb2 - xa2, yb2 - ya2
    outer = cv.rect(xa2, xb2, ya2, yb2)
    if t == 2 and min(w, d) >= 20:  # courtyard
        ring = rng.uniform(6.0, min(12.0, min(w, d) / 3))
        cv.put(outer, h, BUILDING, bid)
        inner = cv.rect(xa2 + ring, xb2 - ring, ya2 + ring, yb2 - ring)
        cv.put(inner, 0.0, GROUND if rng.random() < 0.5 else PLAZA, 0)
        if rng.random() < 0.6:
            cv.tree(0.5 * (xa2 + xb2), 0.5 * (ya2 + yb2), 2.5, min(rng.uniform(5, 10), h), rng)
    elif t == 1 and min(w, d) >= 10:  # L-shape: remove one corner quadrant
        cv.put(outer, h, BUILDING, bid)
        fx, fy = rng.uniform(0.4, 0.65), rng.uniform(0.4, 0.65)
        corner = int(rng.integers(4))
        x_cut = (xa2 + fx * w, xb2) if corner in (0, 1) else (xa2, xa2 + (1 - fx) * w)
        y_cut = (ya2 + fy * d, yb2) if corner in (0, 2) else (ya2, ya2 + (1 - fy) * d)
        cut = cv.rect(x_cut[0], x_cut[1], y_cut[0], y_cut[1])
        cv.put(cut, 0.0, GROUND, 0)
        cv.occupied[cut] = False
        # the other wing at a different height
        if rng.random() < 0.5:
            wing = (
                cv.rect(xa2, xb2, y_cut[0], y_cut[1])
                if rng.random() < 0.5
                else cv.rect(x_cut[0], x_cut[1], ya2, yb2)
            )
            m = cv.inst[wing] == bid
            cv.put(wing, max(3.5, h * rng.uniform(0.5, 0.9)), BUILDING, bid, mask=m)
    elif t == 3 and min(w, d) >= 14:  # tower on podium
        hp = rng.uniform(5.0, 14.0)
        cv.put(outer, hp, BUILDING, bid)
        h = max(h, hp + rng.uniform(15, 40))
        tw, td = w * rng.uniform(0.35, 0.7), d * rng.uniform(0.35, 0.7)
        tx, ty = xa2 + rng.uniform(0.1, 0.9) * (w - tw), ya2 + rng.uniform(0.1, 0.9) * (d - td)
        cv.put(cv.rect(tx, tx + tw, ty, ty + td), h, BUILDING, bid)
    else:
        cv.put(outer, h, BUILDING, bid)
    # rooftop detail (plant room, water tank)
    if rng.random() < 0.45 and min(w, d) > 10:
        rw = rng.uniform(3, 6)
        rx, ry = rng.uniform(xa2 + 1, xb2 - rw - 1), rng.uniform(ya2 + 1, yb2 - rw - 1)
        sl = cv.rect(rx, rx + rw, ry, ry + rw)
        m = cv.inst[sl] == bid
        if m.size and m.all():
            cv.put(sl, float(cv.h[sl].max()) + rng.uniform(2, 4.5), BUILDING, bid)
    # lot trees on open ground
    n_t = int(max(w * d * 0.0, (xb - xa) * (yb - ya) - w * d) / 100.0 * p.lot_trees)
    for _ in range(n_t):
        x, y = rng.uniform(xa + 1, xb - 1), rng.uniform(ya + 1, yb - 1)
        r_, c_ = int((y - cv.origin[1]) / cv.res), int((x - cv.origin[0]) / cv.res)
        if 0 <= r_ < cv.h.shape[0] and 0 <= c_ < cv.h.shape[1] and cv.inst[r_, c_] == 0:
            cv.tree(x, y, rng.uniform(1.5, 3.5), rng.uniform(5.0, 14.0), rng)


def _rot_rect_mask(cv: _Canvas, cx, cy, hw, hd, ang):
    e = abs(hw * np.cos(ang)) + abs(hd * np.sin(ang)), abs(hw * np.sin(ang)) + abs(hd * np.cos(ang))
    sl = cv.rect(cx - e[0], cx + e[0], cy - e[1], cy + e[1])
    dx = cv.xs[sl[1]][None, :] - cx
    dy = cv.ys[sl[0]][:, None] - cy
    u = dx * np.cos(ang) + dy * np.sin(ang)
    v = -dx * np.sin(ang) + dy * np.cos(ang)
    return sl, (np.abs(u) < hw) & (np.abs(v) < hd)


def _fill_region(cv: _Canvas, p: _StyleParams, lot, size: float, rng) -> None:
    _, s, ang, region, centre = lot
    ca, sa = np.cos(ang), np.sin(ang)
    span = 140.0
    step = rng.uniform(*p.lot)
    for a in np.arange(-span, span, step):
        for b in np.arange(-span, span, step):
            x = centre[0] + a * ca - b * sa
            y = centre[1] + a * sa + b * ca
            if not (8 < x < size - 8 and 8 < y < size - 8):
                continue
            hw = 0.5 * step * rng.uniform(0.55, 0.85)
            hd = 0.5 * step * rng.uniform(0.55, 0.85)
            sl, m = _rot_rect_mask(cv, x, y, hw, hd, ang)
            if not m.any():
                continue
            if (region[sl][m] != s).any() or cv.occupied[sl][m].any():
                continue
            if rng.random() < p.park_p:
                cv.sem[sl] = np.where(m, PARK, cv.sem[sl])
                cv.tree(x, y, rng.uniform(2, 4), rng.uniform(6, 14), rng)
                continue
            h = _sample_height(p, rng, 0.5)
            bid = cv.new_building(rng, p.materials)
            cv.put(sl, h, BUILDING, bid, mask=m)
            t = int(rng.choice(4, p=np.asarray(p.types) / np.sum(p.types)))
            if t == 3:  # tower on a podium: the podium is the whole footprint, the tower a smaller one
                hp = rng.uniform(5.0, 12.0)
                cv.put(sl, hp, BUILDING, bid, mask=m)
                sl2, m2 = _rot_rect_mask(cv, x, y, hw * 0.55, hd * 0.55, ang)
                cv.put(sl2, max(h, hp + 20.0), BUILDING, bid, mask=m2)
            elif t == 2 and min(hw, hd) > 9:
                sl2, m2 = _rot_rect_mask(cv, x, y, hw - 6, hd - 6, ang)
                cv.put(sl2, 0.0, GROUND, 0, mask=m2)
            elif t == 1:
                sl2, m2 = _rot_rect_mask(cv, x + 0.5 * hw * ca, y + 0.5 * hw * sa, hw * 0.5, hd * 0.5, ang)
                cv.put(sl2, max(3.5, h * 0.6), BUILDING, bid, mask=m2 & (cv.inst[sl2] == bid))


# --- indoor ---------------------------------------------------------------------------------------------


def _generate_indoor(style: str, seed: int, size_m: float, res: float) -> City:
    """A floor plan: rooms from a binary space partition, doors, furniture along the walls."""
    k = int(round(INDOOR_NAV_RES / res))
    if k < 1 or abs(k * res - INDOOR_NAV_RES) > 1e-9:
        raise ValueError(f"indoor render_res must divide {INDOOR_NAV_RES} m, got {res}")
    n = max(int(round(size_m / INDOOR_NAV_RES)), 16) * k
    size = n * res
    rng = _rng_for(style, seed)
    cv = _Canvas(n, n, res, (0.0, 0.0))
    cv.sem[:] = FLOOR
    wall_t = 0.2
    H = INDOOR_CEILING_M
    wall_rgb = np.clip(np.array([225, 222, 212]) + rng.integers(-20, 10, size=3), 0, 255).astype(np.uint8)

    def wall_id() -> int:  # one instance per wall segment, all in the same paint
        i = cv.new_building(rng, (1, 0, 0, 1))
        cv.colors[i] = wall_rgb
        return i

    # outer walls
    m = 0.4
    for sl in (
        cv.rect(0, size, 0, m),
        cv.rect(0, size, size - m, size),
        cv.rect(0, m, 0, size),
        cv.rect(size - m, size, 0, size),
    ):
        cv.put(sl, H, WALL, wall_id())
    rooms = []

    def split(xa, xb, ya, yb, depth):
        w, h = xb - xa, yb - ya
        if depth > 4 or (max(w, h) < 9 and rng.random() < 0.6) or max(w, h) < 6:
            rooms.append((xa, xb, ya, yb))
            return
        vertical = w >= h
        f = rng.uniform(0.35, 0.65)
        if vertical:
            xm = xa + f * w
            split(xa, xm, ya, yb, depth + 1)
            split(xm, xb, ya, yb, depth + 1)
        else:
            ym = ya + f * h
            split(xa, xb, ya, ym, depth + 1)
            split(xa, xb, ym, yb, depth + 1)

    split(m, size - m, m, size - m, 0)
    # interior walls along every room edge that is not the outer wall
    for xa, xb, ya, yb in rooms:
        for sl in (
            cv.rect(xa - wall_t / 2, xb + wall_t / 2, ya - wall_t / 2, ya + wall_t / 2),
            cv.rect(xa - wall_t / 2, xb + wall_t / 2, yb - wall_t / 2, yb + wall_t / 2),
            cv.rect(xa - wall_t / 2, xa + wall_t / 2, ya - wall_t / 2, yb + wall_t / 2),
            cv.rect(xb - wall_t / 2, xb + wall_t / 2, ya - wall_t / 2, yb + wall_t / 2),
        ):
            cv.put(sl, H, WALL, wall_id())
    # doors between adjacent rooms; graph: room centres and door points
    nodes = [(0.5 * (r[0] + r[1]), 0.5 * (r[2] + r[3])) for r in rooms]
    edges = []
    door_w = 1.1
    reserved = np.zeros_like(cv.occupied)
    for i, a in enumerate(rooms):
        for j in range(i + 1, len(rooms)):
            b = rooms[j]
            for ax in (0, 1):
                lo, hi = (2, 3) if ax == 0 else (0, 1)  # overlap axis
                e_a, e_b = (a[1], b[0]) if ax == 0 else (a[3], b[2])
                e_a2, e_b2 = (a[0], b[1]) if ax == 0 else (a[2], b[3])
                for ea, eb in ((e_a, e_b), (e_a2, e_b2)):
                    if abs(ea - eb) > 1e-6:
                        continue
                    o0, o1 = max(a[lo], b[lo]), min(a[hi], b[hi])
                    if o1 - o0 < door_w + 0.8:
                        continue
                    t = rng.uniform(o0 + 0.4 + door_w / 2, o1 - 0.4 - door_w / 2)
                    if ax == 0:
                        sl = cv.rect(ea - 0.3, ea + 0.3, t - door_w / 2, t + door_w / 2)
                        door = (ea, t)
                    else:
                        sl = cv.rect(t - door_w / 2, t + door_w / 2, ea - 0.3, ea + 0.3)
                        door = (t, ea)
                    cv.put(sl, 0.0, FLOOR, 0)
                    d = len(nodes)
                    nodes.append(door)
                    edges += [(i, d), (j, d)]
                    for c0 in (nodes[i], nodes[j]):
                        _reserve_line(cv, reserved, c0, door, 0.75)
    for i in range(len(rooms)):
        sl = cv.rect(nodes[i][0] - 0.8, nodes[i][0] + 0.8, nodes[i][1] - 0.8, nodes[i][1] + 0.8)
        reserved[sl] = True
    # furniture: boxes along walls and a few free-standing pieces, never on reserved aisles
    kinds = (
        (0.75, 1.2, 0.8),
        (0.45, 0.5, 0.5),
        (0.9, 0.5, 0.5),
        (2.0, 1.6, 0.4),
        (0.85, 2.0, 0.9),
        (0.55, 2.0, 1.5),
        (0.4, 1.0, 0.6),
        (1.1, 1.2, 0.6),
    )
    for xa, xb, ya, yb in rooms:
        for _ in range(int(rng.integers(4, 10))):
            hgt, fw, fd = kinds[int(rng.integers(len(kinds)))]
            if rng.random() < 0.5:
                fw, fd = fd, fw
            if xb - xa < fw + 0.8 or yb - ya < fd + 0.8:
                continue
            if rng.random() < 0.6:  # against a wall
                side = int(rng.integers(4))
                if side == 0:
                    x, y = rng.uniform(xa + 0.2, xb - fw - 0.2), ya + 0.15
                elif side == 1:
                    x, y = rng.uniform(xa + 0.2, xb - fw - 0.2), yb - fd - 0.15
                elif side == 2:
                    x, y = xa + 0.15, rng.uniform(ya + 0.2, yb - fd - 0.2)
                else:
                    x, y = xb - fw - 0.15, rng.uniform(ya + 0.2, yb - fd - 0.2)
            else:
                x, y = rng.uniform(xa + 0.3, xb - fw - 0.3), rng.uniform(ya + 0.3, yb - fd - 0.3)
            sl = cv.rect(x, x + fw, y, y + fd)
            if sl[0].stop <= sl[0].start or sl[1].stop <= sl[1].start:
                continue
            if reserved[sl].any() or (cv.sem[sl] != FLOOR).any():
                continue
            fid = cv.new_building(rng, (0.2, 0.1, 0.4, 0.3))
            cv.put(sl, hgt, FURNITURE, fid)
    sun = (1, 1, float(np.deg2rad(60.0)))
    return cv.finish(style, seed, INDOOR_NAV_RES, sun, nodes, edges, indoor=True, ceiling=H)


def _reserve_line(cv: _Canvas, reserved: np.ndarray, a, b, half: float) -> None:
    xa, xb = min(a[0], b[0]) - half, max(a[0], b[0]) + half
    ya, yb = min(a[1], b[1]) - half, max(a[1], b[1]) + half
    sl = cv.rect(xa, xb, ya, yb)
    X = cv.xs[sl[1]][None, :]
    Y = cv.ys[sl[0]][:, None]
    d = np.array(b, dtype=float) - np.array(a, dtype=float)
    L2 = max(float(d @ d), 1e-9)
    t = np.clip(((X - a[0]) * d[0] + (Y - a[1]) * d[1]) / L2, 0, 1)
    dist = np.hypot(X - a[0] - t * d[0], Y - a[1] - t * d[1])
    reserved[sl] |= dist < half


def height_stats(city: City, band: tuple[float, float] = (10.0, 30.0)) -> dict:
    """Shares of building cells (nav map) below, inside and above a flight-altitude band."""
    hm = city.height_map()
    ins = city.instance_map()
    b = hm[ins > 0]
    if b.size == 0:
        return {"below": 0.0, "inside": 0.0, "above": 0.0, "building_share": 0.0}
    return {
        "below": float(np.mean(b < band[0])),
        "inside": float(np.mean((b >= band[0]) & (b <= band[1]))),
        "above": float(np.mean(b > band[1])),
        "building_share": float(b.size / hm.size),
        "n_buildings": int(len(np.unique(ins[ins > 0]))),
    }


# ===================================================================================================
# Real cities: a renderable City from a height raster (common.geotiff reads it)
# ===================================================================================================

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
        pal = _PALETTES[m]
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
