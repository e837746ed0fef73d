"""From a height map to the weight grid the planners search (``grid.py`` conventions).

A cell is an obstacle where ``height + safety_clearance >= flight_altitude``; obstacles are inflated
by the drone's radius (every cell whose centre is closer than the radius to an obstacle cell's square
is blocked too). Cells within ``standoff_m`` of the inflated obstacles cost ``1 + standoff_cost`` times
more (outdoors: paths keep off the walls where the street allows), and a cell less than ``margin_m``
under the blocking height costs ``margin_cost`` more on top (outdoors: a roof just under the flight
level, where a height error of a metre is a collision, is flown over only when the way round costs
more). Unknown cells (NaN heights) are
traversable at ``unknown_cost`` times the cost of a free cell, or obstacles when ``unknown_is_obstacle``
is set.

Two modes (the paper's Table 3): ``outdoor`` flies at a fixed altitude of 10-30 m over
the 2.5D city; ``indoor`` is 2D navigation at 0.5 m, where anything taller than 0.5 m minus the
clearance blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from services.planner.grid import BLOCKED, MAX_WEIGHT, UNIT_WEIGHT

OUTDOOR_ALTITUDE_RANGE = (10.0, 30.0)
"""Flight altitudes (m) of the paper's outdoor 3D experiments."""
INDOOR_ALTITUDE = 0.5
"""Flight altitude (m) of the paper's indoor 2D experiments."""
MAX_UNKNOWN_COST = 100.0
"""Upper bound on the unknown-cell multiplier (keeps integer costs far from overflow)."""


@dataclass(frozen=True)
class CostmapConfig:
    """How heights become traversability."""

    mode: Literal["outdoor", "indoor"] = "outdoor"
    """``outdoor``: fixed flight altitude of 10-30 m; ``indoor``: 2D at 0.5 m."""
    flight_altitude: float | None = None
    """Flight altitude in metres above ground; None picks 20 m outdoor, 0.5 m indoor."""
    safety_clearance: float | None = None
    """Vertical margin (m) kept above obstacles; None picks 2.0 m outdoor, 0.1 m indoor."""
    drone_radius: float | None = None
    """Horizontal radius (m) by which obstacles are inflated; None picks 1.0 m outdoor, 0.3 m indoor."""
    standoff_m: float | None = None
    """Width (m) of the band around the inflated obstacles where a cell costs ``1 + standoff_cost``
    times more; None picks 6.0 m outdoor, 0 indoor. Paths keep to the middle of a street when it costs
    little, so a wall that the map has a cell or two wrong is not grazed (6 m was the best of 4, 6 and
    8 m for VGF-Net on the validation-style episodes, README)."""
    standoff_cost: float = 1.0
    """Extra cost (>= 0) of a cell in the standoff band, in free-cell costs."""
    margin_m: float | None = None
    """Height margin (m): a known cell lower than the blocking height by less than this costs
    ``margin_cost`` free-cell costs more (a roof just under the flight level is flown over only when the
    way round costs more); None picks 2.0 outdoors, 0 indoors."""
    margin_cost: float = 1.0
    """Extra cost (>= 0) of a cell in the height margin, in free-cell costs."""
    escape_m: float | None = None
    """When the drone's own cell is blocked on the map (a change put an obstacle or its inflation under
    a drone that is flying there), the plan starts with a straight escape to the nearest unblocked cell
    at most ``floor(escape_m / res)`` cells away along each axis; with none there the plan is
    ``no-path`` (start in an obstacle). None picks 6.0 outdoors and 0.75 indoors (3 cells of the
    simulated cities' 2 m and 0.25 m grids); 0 never escapes."""
    goal_tolerance_m: float | None = None
    """When the goal cell is blocked on the map, plan to the nearest unblocked cell at most
    ``floor(goal_tolerance_m / res)`` cells away along each axis instead (the drone closes in and looks;
    the plan goes to the goal itself once the map frees it); with none there the plan is ``no-path``
    (goal in an obstacle). None picks 6.0 outdoors and 0.75 indoors; 0 never substitutes."""
    unknown_cost: float = 2.0
    """Cost multiplier (>= 1) of a cell whose height is unknown (NaN)."""
    unknown_is_obstacle: bool = False
    """Treat unknown cells as obstacles (inflated like them) instead of paying ``unknown_cost``."""

    def __post_init__(self) -> None:
        if self.mode not in ("outdoor", "indoor"):
            raise ValueError(f"mode: expected 'outdoor' or 'indoor', got {self.mode!r}")
        outdoor = self.mode == "outdoor"
        alt = float(self.altitude)
        lo, hi = OUTDOOR_ALTITUDE_RANGE
        if outdoor and not lo <= alt <= hi:
            raise ValueError(f"flight_altitude: outdoor mode flies at {lo}-{hi} m, got {alt}")
        if not outdoor and not 0.0 < alt <= 5.0:
            raise ValueError(f"flight_altitude: indoor mode flies at 0-5 m (0.5 by default), got {alt}")
        if not (math.isfinite(self.clearance) and 0.0 <= self.clearance < alt):
            raise ValueError(f"safety_clearance: must be in [0, flight_altitude), got {self.clearance}")
        for name, v in (
            ("drone_radius", self.radius),
            ("standoff_m", self.standoff),
            ("margin_m", self.margin),
            ("escape_m", self.escape),
            ("goal_tolerance_m", self.goal_tolerance),
        ):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be >= 0, got {v}")
        for name, v, lo in (
            ("margin_cost", self.margin_cost, 0.0),
            ("standoff_cost", self.standoff_cost, 0.0),
            ("unknown_cost", self.unknown_cost, 1.0),
        ):
            if not (math.isfinite(v) and lo <= v <= MAX_UNKNOWN_COST):
                raise ValueError(f"{name}: must be in [{lo:g}, {MAX_UNKNOWN_COST}], got {v}")

    def _pick(self, value: float | None, outdoor: float, indoor: float) -> float:
        if value is not None:
            return float(value)
        return outdoor if self.mode == "outdoor" else indoor

    @property
    def altitude(self) -> float:
        """Flight altitude in use, metres (20 outdoor, 0.5 indoor unless set)."""
        return self._pick(self.flight_altitude, 20.0, INDOOR_ALTITUDE)

    @property
    def clearance(self) -> float:
        """Safety clearance in use, metres (2.0 outdoor, 0.1 indoor unless set)."""
        return self._pick(self.safety_clearance, 2.0, 0.1)

    @property
    def radius(self) -> float:
        """Drone radius in use, metres (1.0 outdoor, 0.3 indoor unless set)."""
        return self._pick(self.drone_radius, 1.0, 0.3)

    @property
    def standoff(self) -> float:
        """Standoff band in use, metres (6.0 outdoor, 0 indoor unless set)."""
        return self._pick(self.standoff_m, 6.0, 0.0)

    @property
    def margin(self) -> float:
        """Height margin in use, metres (2.0 outdoor, 0 indoor unless set)."""
        return self._pick(self.margin_m, 2.0, 0.0)

    @property
    def escape(self) -> float:
        """Escape reach in use, metres (6.0 outdoor, 0.75 indoor unless set)."""
        return self._pick(self.escape_m, 6.0, 0.75)

    @property
    def goal_tolerance(self) -> float:
        """Goal tolerance in use, metres (6.0 outdoor, 0.75 indoor unless set)."""
        return self._pick(self.goal_tolerance_m, 6.0, 0.75)

    @property
    def unknown_weight(self) -> int:
        """The integer weight of an unknown cell (``UNIT_WEIGHT`` per free-cell cost)."""
        return int(round(self.unknown_cost * UNIT_WEIGHT))


def inflation_kernel(radius: float, res: float) -> NDArray[np.bool_]:
    """Offsets blocked around an obstacle cell: bool ``(2k+1, 2k+1)``, centre at ``(k, k)``.

    Offset ``(dr, dc)`` is in when a disk of ``radius`` metres at the centre of that cell overlaps the
    obstacle cell's square (distance from the centre to the square < radius). ``radius`` and ``res``
    in metres.
    """
    if res <= 0 or not math.isfinite(res):
        raise ValueError(f"res must be a positive number of metres, got {res}")
    k = int(math.ceil(radius / res + 0.5)) if radius > 0 else 0
    d = np.arange(-k, k + 1, dtype=np.float64)
    gap = np.maximum(np.abs(d) - 0.5, 0.0) * res
    dist = np.hypot(gap[:, None], gap[None, :])
    kernel = dist < radius
    kernel[k, k] = True
    return kernel


def obstacle_mask(heights: NDArray[np.floating], cfg: CostmapConfig) -> NDArray[np.bool_]:
    """Cells that block before inflation: bool (H, W) from heights float32 (H, W) metres (NaN unknown)."""
    h = np.asarray(heights, dtype=np.float32)
    known = np.isfinite(h)
    tall = np.zeros(h.shape, dtype=bool)
    np.greater_equal(h + np.float32(cfg.clearance), np.float32(cfg.altitude), out=tall, where=known)
    if cfg.unknown_is_obstacle:
        tall |= ~known
    return tall


def build_weights(heights: NDArray[np.floating], res: float, cfg: CostmapConfig) -> NDArray[np.int32]:
    """Weight grid int32 (H, W) (0 = blocked, 1000 = free, unknown at ``cfg.unknown_weight``).

    ``heights``: float32 (H, W) metres above ground, NaN where unknown; ``res``: metres per cell.
    """
    h = np.asarray(heights)
    if h.ndim != 2:
        raise ValueError(f"heights must be 2D (H, W), got shape {h.shape}")
    blocked = obstacle_mask(h, cfg)
    kernel = inflation_kernel(cfg.radius, res)
    if kernel.size > 1 and blocked.any():
        blocked = ndimage.binary_dilation(blocked, structure=kernel)
    weights = np.full(h.shape, UNIT_WEIGHT, dtype=np.int32)
    weights[~np.isfinite(h)] = cfg.unknown_weight
    extra = np.zeros(h.shape, dtype=np.float64)
    if cfg.standoff > 0 and cfg.standoff_cost > 0 and blocked.any():
        band = ndimage.binary_dilation(blocked, structure=inflation_kernel(cfg.standoff, res)) & ~blocked
        extra[band] += cfg.standoff_cost
    if cfg.margin > 0 and cfg.margin_cost > 0:
        with np.errstate(invalid="ignore"):
            near = np.asarray(h, np.float64) + cfg.clearance + cfg.margin >= cfg.altitude
        extra[near & np.isfinite(h)] += cfg.margin_cost
    costly = extra > 0
    if costly.any():
        raised = np.round(weights[costly] * (1.0 + extra[costly]))
        weights[costly] = np.minimum(raised, MAX_WEIGHT).astype(np.int32)
    weights[blocked] = BLOCKED
    return weights


def inflation_margin(cfg: CostmapConfig, res: float) -> int:
    """How many cells a height change can move the weights by (the inflation and standoff reaches)."""
    k = inflation_kernel(cfg.radius, res).shape[0] // 2
    if cfg.standoff > 0 and cfg.standoff_cost > 0:
        k += inflation_kernel(cfg.standoff, res).shape[0] // 2
    return k


def weights_window(
    heights: NDArray[np.floating], res: float, cfg: CostmapConfig, r0: int, r1: int, c0: int, c1: int
) -> NDArray[np.int32]:
    """The weights of rows ``r0:r1``, cols ``c0:c1`` of the whole map, equal to that window of
    ``build_weights(heights, res, cfg)`` but computed from only the heights around it."""
    hh, ww = np.asarray(heights).shape
    if not (0 <= r0 < r1 <= hh and 0 <= c0 < c1 <= ww):
        raise ValueError(f"window rows {r0}:{r1}, cols {c0}:{c1} is not inside the {(hh, ww)} map")
    k = inflation_margin(cfg, res)
    pr0, pr1 = max(0, r0 - k), min(hh, r1 + k)
    pc0, pc1 = max(0, c0 - k), min(ww, c1 + k)
    padded = build_weights(np.asarray(heights)[pr0:pr1, pc0:pc1], res, cfg)
    return padded[r0 - pr0 : r1 - pr0, c0 - pc0 : c1 - pc0]
