"""The planner's pure logic: map, tiles, pose and goal in; a path in world coordinates out. No Zenoh.

``PlannerCore`` keeps the global height map, its weight grid (``costmap.py``) and one ``DStarLite``
per goal. A tile of new heights becomes a weight change over the tile grown by the inflation margin,
fed to D* Lite incrementally; a pose becomes ``move_start``; a new goal starts a fresh search.

The inputs are plain data shaped like the ``proto`` messages (``HeightMap``: ``x0, y0, res, heights,
version``; ``HeightMapTile``: the same plus ``grid_rows, grid_cols, row0, col0``), so tests need no
transport. Grid convention (docs/CONTRACTS.md, "Units and frames"): cell ``(r, c)`` has its centre at
``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from services.planner.costmap import CostmapConfig, build_weights, inflation_margin, weights_window
from services.planner.dstar import STATUS_NO_PATH, STATUS_OK, DStarLite
from services.planner.grid import BLOCKED, INF, STRAIGHT

RES_RTOL = 1e-9
"""Relative tolerance when comparing a tile's resolution or origin with the map's."""


class MapLike(Protocol):
    """What ``set_map`` reads (``proto.HeightMap`` has it)."""

    @property
    def x0(self) -> float: ...

    @property
    def y0(self) -> float: ...

    @property
    def res(self) -> float: ...

    @property
    def heights(self) -> np.ndarray: ...

    @property
    def version(self) -> int: ...


class TileLike(MapLike, Protocol):
    """What ``apply_tile`` reads (``proto.HeightMapTile`` has it)."""

    @property
    def grid_rows(self) -> int: ...

    @property
    def grid_cols(self) -> int: ...

    @property
    def row0(self) -> int: ...

    @property
    def col0(self) -> int: ...


class TileRejected(ValueError):
    """A map tile that does not fit the current map; the map is left as it was."""


@dataclass(frozen=True)
class PlanResult:
    """One plan. ``waypoints``: float64 (K, 3) world x, y, z metres, drone cell first, goal cell last."""

    status: str
    """``ok`` or ``no-path``."""
    waypoints: NDArray[np.float64]
    cells: NDArray[np.int64]
    """int64 (K, 2) grid (row, col) of each waypoint."""
    cost: float
    """Weighted path length in metres (``inf`` without a path)."""
    replan_ms: float
    """Time of the D* Lite repair and the path extraction, milliseconds."""
    expansions: int
    map_version: int
    reason: str = ""
    """Why there is no path; with ``status == "ok"`` empty, or what the path does about a blocked start
    or goal cell (``escaped``, ``near_goal``)."""
    changed: bool = True
    """Whether this plan differs from the previous one (status, cells or cost)."""
    escaped: bool = False
    """The path begins with an escape from the drone's blocked cell (``CostmapConfig.escape_m``)."""
    near_goal: bool = False
    """The goal cell is blocked: the path ends at the nearest reachable free cell
    (``CostmapConfig.goal_tolerance_m``)."""


@dataclass
class PlannerCounters:
    maps: int = 0
    tiles: int = 0
    tiles_rejected: int = 0
    cells_changed: int = 0
    plans: int = 0
    no_path: int = 0
    goals: int = 0
    extra: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        return {
            "maps": self.maps,
            "tiles": self.tiles,
            "tiles_rejected": self.tiles_rejected,
            "cells_changed": self.cells_changed,
            "plans": self.plans,
            "no_path": self.no_path,
            "goals": self.goals,
            **self.extra,
        }


class PlannerCore:
    """Incremental planning on a height map. Feed ``set_map``, ``apply_tile``, ``set_pose``, ``set_goal``;
    call ``plan()`` for the current path. None of these raises on a plan failure (that is a status);
    ``set_map`` and ``apply_tile`` raise ``ValueError`` / ``TileRejected`` on malformed input."""

    def __init__(self, costmap: CostmapConfig | None = None) -> None:
        self.cfg = costmap or CostmapConfig()
        self.counters = PlannerCounters()
        self._heights: NDArray[np.float32] | None = None
        self._weights: NDArray[np.int32] | None = None
        self._x0 = 0.0
        self._y0 = 0.0
        self._res = 1.0
        self._version = 0
        self._margin = 0
        self._pose: tuple[float, float] | None = None
        self._goal: tuple[float, float] | None = None
        self._dstar: DStarLite | None = None
        self._last: PlanResult | None = None
        self._labels: NDArray[np.int32] | None = None
        """Free components of the current weights (``ndimage.label``), made when a blocked goal needs
        them and dropped on every weight change."""
        self.last_update_ms = 0.0

    # ------------------------------------------------------------------ geometry
    @property
    def has_map(self) -> bool:
        return self._heights is not None

    @property
    def shape(self) -> tuple[int, int] | None:
        return None if self._heights is None else (int(self._heights.shape[0]), int(self._heights.shape[1]))

    @property
    def weights(self) -> NDArray[np.int32] | None:
        """The current weight grid int32 (H, W) (see ``grid.py``)."""
        return self._weights

    @property
    def map_version(self) -> int:
        return self._version

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """Grid cell (row, col) holding world point (x, y), which may lie outside the grid."""
        return (int(math.floor((y - self._y0) / self._res)), int(math.floor((x - self._x0) / self._res)))

    def cells_to_world(self, cells: NDArray[np.integer]) -> NDArray[np.float64]:
        """Cell centres float64 (K, 3): x, y and the flight altitude z, metres."""
        rc = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
        out = np.empty((rc.shape[0], 3), dtype=np.float64)
        out[:, 0] = self._x0 + (rc[:, 1] + 0.5) * self._res
        out[:, 1] = self._y0 + (rc[:, 0] + 0.5) * self._res
        out[:, 2] = self.cfg.altitude
        return out

    def _inside(self, cell: tuple[int, int]) -> bool:
        shape = self.shape
        return shape is not None and 0 <= cell[0] < shape[0] and 0 <= cell[1] < shape[1]

    # ------------------------------------------------------------------ inputs
    def set_map(self, hm: MapLike) -> None:
        """Take a whole height map (a prior, or a full refresh). Same geometry: an incremental update."""
        heights = np.asarray(hm.heights, dtype=np.float32)
        res = float(hm.res)
        if heights.ndim != 2 or heights.shape[0] < 1 or heights.shape[1] < 1:
            raise ValueError(f"map heights must be a non-empty 2D grid, got shape {heights.shape}")
        if not (math.isfinite(res) and res > 0):
            raise ValueError(f"map res must be > 0 metres, got {res}")
        if not (math.isfinite(float(hm.x0)) and math.isfinite(float(hm.y0))):
            raise ValueError(f"map origin must be finite, got ({hm.x0}, {hm.y0})")
        t0 = time.perf_counter()
        weights = build_weights(heights, res, self.cfg)
        same = (
            self._heights is not None
            and heights.shape == self._heights.shape
            and self._close(res, self._res)
            and self._close(float(hm.x0), self._x0)
            and self._close(float(hm.y0), self._y0)
        )
        self._heights = heights.copy()
        self._x0, self._y0, self._res = float(hm.x0), float(hm.y0), res
        self._version = int(hm.version)
        self._margin = inflation_margin(self.cfg, res)
        if same and self._dstar is not None:
            self.counters.cells_changed += self._dstar.update_region(0, 0, weights)
        else:
            self._dstar = None  # new geometry: the next plan starts a fresh search
        self._weights = weights
        self._labels = None
        self.counters.maps += 1
        self.last_update_ms = (time.perf_counter() - t0) * 1e3

    def _close(self, a: float, b: float) -> bool:
        return abs(a - b) <= RES_RTOL * max(1.0, abs(a), abs(b))

    def check_tile(self, tile: TileLike) -> None:
        """Raise ``TileRejected`` (naming the field) unless ``tile`` fits the current map."""
        if self._heights is None:
            raise TileRejected("no map yet: a tile needs a prior map (map/prior) first")
        hh, ww = self._heights.shape
        heights = np.asarray(tile.heights)
        if heights.ndim != 2 or heights.size == 0:
            raise TileRejected(f"heights: must be a non-empty 2D array, got shape {heights.shape}")
        if (int(tile.grid_rows), int(tile.grid_cols)) != (hh, ww):
            raise TileRejected(f"grid shape: tile is for {tile.grid_rows}x{tile.grid_cols}, map is {hh}x{ww}")
        if not self._close(float(tile.res), self._res):
            raise TileRejected(f"res: tile {tile.res} m, map {self._res} m")
        if not (self._close(float(tile.x0), self._x0) and self._close(float(tile.y0), self._y0)):
            raise TileRejected(f"origin: tile ({tile.x0}, {tile.y0}), map ({self._x0}, {self._y0})")
        r0, c0 = int(tile.row0), int(tile.col0)
        th, tw = heights.shape
        if r0 < 0 or c0 < 0 or r0 + th > hh or c0 + tw > ww:
            raise TileRejected(f"row0/col0: tile {th}x{tw} at ({r0}, {c0}) does not fit the {hh}x{ww} map")

    def apply_tile(self, tile: TileLike) -> int:
        """Write a tile of new heights and update the search; returns the number of weights changed.

        A tile that does not fit (shape, origin, resolution, bounds) raises ``TileRejected`` and the map
        stays as it was.
        """
        try:
            self.check_tile(tile)
        except TileRejected:
            self.counters.tiles_rejected += 1
            raise
        assert self._heights is not None and self._weights is not None
        t0 = time.perf_counter()
        heights = np.asarray(tile.heights, dtype=np.float32)
        r0, c0 = int(tile.row0), int(tile.col0)
        r1, c1 = r0 + heights.shape[0], c0 + heights.shape[1]
        self._heights[r0:r1, c0:c1] = heights
        hh, ww = self._heights.shape
        k = self._margin
        wr0, wr1, wc0, wc1 = max(0, r0 - k), min(hh, r1 + k), max(0, c0 - k), min(ww, c1 + k)
        block = weights_window(self._heights, self._res, self.cfg, wr0, wr1, wc0, wc1)
        if self._dstar is not None:
            changed = self._dstar.update_region(wr0, wc0, block)
        else:
            changed = int(np.count_nonzero(self._weights[wr0:wr1, wc0:wc1] != block))
        self._weights[wr0:wr1, wc0:wc1] = block
        if changed:
            self._labels = None
        self._version = max(self._version, int(tile.version))
        self.counters.tiles += 1
        self.counters.cells_changed += changed
        self.last_update_ms = (time.perf_counter() - t0) * 1e3
        return changed

    def set_pose(self, x: float, y: float) -> None:
        """The drone's position in world metres (yaw is not needed to plan)."""
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"pose must be finite, got ({x}, {y})")
        self._pose = (float(x), float(y))

    def set_goal(self, x: float, y: float) -> None:
        """A new goal in world metres: the next plan starts a fresh search."""
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"goal must be finite, got ({x}, {y})")
        self._goal = (float(x), float(y))
        self._dstar = None
        self._last = None
        self.counters.goals += 1

    @property
    def ready(self) -> bool:
        """Map, pose and goal are all known."""
        return self._heights is not None and self._pose is not None and self._goal is not None

    # ------------------------------------------------------------------ planning
    def no_path(self, reason: str, ms: float = 0.0, expansions: int = 0) -> PlanResult:
        """A ``no-path`` result at the current map version (also what the node answers a goal with
        while there is no map or no pose yet)."""
        return PlanResult(
            status=STATUS_NO_PATH,
            waypoints=np.zeros((0, 3), dtype=np.float64),
            cells=np.zeros((0, 2), dtype=np.int64),
            cost=math.inf,
            replan_ms=ms,
            expansions=expansions,
            map_version=self._version,
            reason=reason,
        )

    def plan(self) -> PlanResult | None:
        """The current plan, or None until map, pose and goal are known. Never raises on no path."""
        if not self.ready:
            return None
        assert self._pose is not None and self._goal is not None and self._weights is not None
        start = self.world_to_cell(*self._pose)
        goal = self.world_to_cell(*self._goal)
        t0 = time.perf_counter()
        escape = None
        if not self._inside(start):
            result = self.no_path("start outside the map")
        elif not self._inside(goal):
            result = self.no_path("goal outside the map")
        else:
            if self._weights[start] == BLOCKED:
                out = self._nearest_unblocked(start, self.cfg.escape)
                if out is not None:
                    n = max(abs(out[0] - start[0]), abs(out[1] - start[1]))
                    escape = np.rint(np.linspace(start, out, n + 1)).astype(np.int64)
                    start = out
            target = goal
            if self._weights[goal] == BLOCKED and self._weights[start] != BLOCKED:
                target = self._nearest_unblocked(goal, self.cfg.goal_tolerance, reach_from=start) or goal
            if self._dstar is None or self._dstar.goal != target:
                self._dstar = DStarLite(self._weights, start, target)
            elif self._dstar.start != start:
                self._dstar.move_start(start)
            dstar = self._dstar
            status = dstar.plan()
            cells = dstar.path() if status == STATUS_OK else np.zeros((0, 2), dtype=np.int64)
            ms = (time.perf_counter() - t0) * 1e3
            if status == STATUS_OK and len(cells) > 0:
                cost_int = dstar.cost
                cost = cost_int / STRAIGHT * self._res if cost_int < INF else math.inf
                notes = []
                if escape is not None:
                    steps = np.abs(np.diff(escape, axis=0))
                    cost += float(np.hypot(steps[:, 0], steps[:, 1]).sum()) * self._res
                    cells = np.concatenate([escape[:-1], cells])
                    notes.append(f"start in an obstacle: {len(escape) - 1} cells out to the nearest free one")
                if target != goal:
                    d = math.hypot(target[0] - goal[0], target[1] - goal[1]) * self._res
                    notes.append(f"goal in an obstacle: to the nearest free cell, {d:.1f} m from it")
                note = "; ".join(notes)
                result = PlanResult(
                    status=STATUS_OK,
                    waypoints=self.cells_to_world(cells),
                    cells=cells,
                    cost=cost,
                    replan_ms=ms,
                    expansions=dstar.last_expansions,
                    map_version=self._version,
                    reason=note,
                    escaped=escape is not None,
                    near_goal=target != goal,
                )
            elif self._weights[start] == BLOCKED:
                result = self.no_path("start in an obstacle", ms)
            elif self._weights[target] == BLOCKED:
                result = self.no_path("goal in an obstacle", ms)
            else:
                result = self.no_path("goal unreachable", ms, dstar.last_expansions)
        changed = self._last is None or not (
            self._last.status == result.status
            and self._last.cost == result.cost
            and np.array_equal(self._last.cells, result.cells)
        )
        result = PlanResult(**{**result.__dict__, "changed": changed})
        self._last = result
        self.counters.plans += 1
        if result.status != STATUS_OK:
            self.counters.no_path += 1
        return result

    def _nearest_unblocked(
        self, cell: tuple[int, int], reach_m: float, reach_from: tuple[int, int] | None = None
    ) -> tuple[int, int] | None:
        """The unblocked cell nearest to ``cell`` (Euclidean; the first in row order on ties) at most
        ``k = floor(reach_m / res)`` cells away along each axis, or None when there is none. With
        ``reach_from`` (an unblocked cell), only cells a path from it can reach count."""
        assert self._weights is not None
        k = int(math.floor(reach_m / self._res + 1e-9))
        if k < 1:
            return None
        hh, ww = self._weights.shape
        r, c = cell
        r0, r1, c0, c1 = max(0, r - k), min(hh, r + k + 1), max(0, c - k), min(ww, c + k + 1)
        ok = self._weights[r0:r1, c0:c1] != BLOCKED
        if reach_from is not None and ok.any():
            # without corner cutting, a path exists exactly where the 4-connected free cells connect
            if self._labels is None:
                self._labels = ndimage.label(self._weights != BLOCKED)[0]
            labels = self._labels
            ok &= labels[r0:r1, c0:c1] == labels[reach_from]
        free = np.argwhere(ok) + np.array([r0, c0])
        if free.size == 0:
            return None
        best = free[int(np.argmin(((free - np.array([r, c])) ** 2).sum(axis=1)))]
        return (int(best[0]), int(best[1]))

    @property
    def last_plan(self) -> PlanResult | None:
        return self._last

    def metrics(self) -> dict[str, float]:
        last = self._last
        return {
            "last_replan_ms": 0.0 if last is None else last.replan_ms,
            "last_update_ms": self.last_update_ms,
            "last_cost_m": -1.0 if last is None or not math.isfinite(last.cost) else last.cost,
            "last_expansions": 0.0 if last is None else float(last.expansions),
        }
