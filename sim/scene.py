"""The :class:`City` type and its constants: semantic classes, facade materials, resolutions.

A :class:`City` is a fine 2.5D height field (the render resolution, 0.5 m outdoors by default) with
a semantic layer (road, building, tree, ...), an instance layer (one id per building, 0 for the rest)
and per-building colours and materials. :meth:`City.height_map` max-pools it to the navigation map
(2.0 m outdoors by default), which is the "true map" the mapper and the planner work on.

Grid convention (docs/CONTRACTS.md): cell ``(r, c)`` has its centre at
``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``; rows grow with y (north). Heights are float32
metres above the ground datum 0.

The public entry is :mod:`sim.city`, which re-exports everything here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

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


FACADE_PALETTES = {
    CONCRETE: np.array([[180, 178, 170], [160, 158, 152], [200, 195, 185], [140, 140, 138], [190, 184, 168]]),
    GLASS: np.array([[90, 120, 140], [70, 100, 125], [110, 135, 150], [60, 85, 100], [120, 140, 130]]),
    BRICK: np.array([[150, 80, 60], [170, 100, 70], [130, 70, 55], [160, 110, 85], [120, 60, 45]]),
    PLASTER: np.array([[225, 210, 180], [215, 190, 160], [230, 220, 200], [200, 175, 140], [235, 200, 170]]),
}
"""Base facade colours (uint8-valued RGB rows) per material; a building picks one and jitters it."""

# --- scene sizes and resolutions ------------------------------------------------------------------------
OUTDOOR_SIZE_M = 1024.0  # side of the default outdoor scene (metres)
OUTDOOR_RENDER_RES = 0.5  # fine cell (metres)
OUTDOOR_NAV_RES = 2.0  # navigation map cell (metres)
INDOOR_SIZE_M = 32.0
INDOOR_RENDER_RES = 0.05
INDOOR_NAV_RES = 0.25
INDOOR_CEILING_M = 2.8

BLOCK = 8
"""Fine cells per side of a block of the renderer's per-block max-height map."""
SUPER_BLOCK = 32
"""Fine cells per side of a super block (the renderer's coarser skip level); a multiple of BLOCK."""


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
