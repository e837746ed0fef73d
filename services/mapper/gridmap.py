"""One drone's global height map (:class:`GridMap`: heights, weights, counts, version, the prior's
digest and CRS) and the changed part of it a moment publishes (:class:`Tile`).

Grid convention (docs/CONTRACTS.md, "Units and frames"): cell ``(r, c)`` has its centre at
``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``; rows grow with y; unknown heights are NaN.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np


def heights_digest(heights: np.ndarray, origin: tuple[float, float], res: float, crs: str = "") -> str:
    """Short content hash of a prior (to recognise a prior that is sent again after a restart); a CRS
    is part of it (the same grid in another CRS is another place), no CRS leaves it as it always was."""
    h = hashlib.blake2b(digest_size=12)
    h.update(np.ascontiguousarray(heights, dtype=np.float32).tobytes())
    h.update(np.asarray([origin[0], origin[1], res], dtype=np.float64).tobytes())
    h.update(str(heights.shape).encode())
    if crs:
        h.update(b"crs:" + crs.encode())
    return h.hexdigest()


@dataclass
class GridMap:
    """One drone's global height map.

    Attributes:
        heights: float32 (H, W) metres above ground; NaN where unknown.
        weight: float32 (H, W) blending weight (see the module docstring); 0 where unknown.
        count: int32 (H, W) number of model observations written into each cell.
        origin: (x0, y0) metres, the world position of the grid's corner (cell (0, 0) spans
            ``[x0, x0 + res) x [y0, y0 + res)``).
        res: cell size, metres.
        version: bumped at every change (prior set, write-back).
        prior_digest: :func:`heights_digest` of the prior this map started from ("" for none).
        epoch: see the field.
        crs: the CRS ``origin`` and ``res`` are coordinates of (``EPSG:<code>`` or WKT, the prior's;
            "" for none: the local frame). Carried, never interpreted, by the mapper.
    """

    heights: np.ndarray
    weight: np.ndarray
    count: np.ndarray
    origin: tuple[float, float]
    res: float
    version: int = 0
    prior_digest: str = ""
    crs: str = ""
    epoch: int = 0
    """The mapper epoch ``version`` was reached under (0: none recorded); saved with the map, so that the
    instance that loads it (a restart, a new owner in a shared fleet) continues above it."""

    def __post_init__(self) -> None:
        self.heights = np.ascontiguousarray(self.heights, dtype=np.float32)
        if self.heights.ndim != 2 or min(self.heights.shape) < 1:
            raise ValueError(f"GridMap.heights must be a non-empty 2-D array, got shape {self.heights.shape}")
        self.weight = np.ascontiguousarray(self.weight, dtype=np.float32)
        self.count = np.ascontiguousarray(self.count, dtype=np.int32)
        for name in ("weight", "count"):
            if getattr(self, name).shape != self.heights.shape:
                raise ValueError(
                    f"GridMap.{name} shape {getattr(self, name).shape} != heights {self.heights.shape}"
                )
        if not (np.isfinite(self.res) and self.res > 0):
            raise ValueError(f"GridMap.res must be a positive finite number, got {self.res}")
        self.origin = (float(self.origin[0]), float(self.origin[1]))
        if not all(np.isfinite(self.origin)):
            raise ValueError(f"GridMap.origin must be finite, got {self.origin}")
        self.res = float(self.res)
        self.version = int(self.version)
        self.crs = str(self.crs or "")
        self.epoch = int(self.epoch)

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape  # type: ignore[return-value]

    @classmethod
    def empty(cls, shape: tuple[int, int], origin: tuple[float, float], res: float, crs: str = "") -> GridMap:
        """All cells unknown."""
        shape = (int(shape[0]), int(shape[1]))
        return cls(
            heights=np.full(shape, np.nan, np.float32),
            weight=np.zeros(shape, np.float32),
            count=np.zeros(shape, np.int32),
            origin=origin,
            res=res,
            crs=crs,
        )

    @classmethod
    def from_prior(
        cls,
        heights: np.ndarray,
        origin: tuple[float, float],
        res: float,
        prior_weight: float = 1.0,
        confidence: np.ndarray | None = None,
        version: int = 0,
        crs: str = "",
    ) -> GridMap:
        """A map that starts from a prior.

        Args:
            heights: float (H, W) metres, NaN where the prior knows nothing.
            confidence: optional float (H, W) in [0, 1]; a known cell's weight is
                ``prior_weight * confidence`` (``prior_weight`` where not given).
            crs: the prior's CRS ("" for none), kept with the map and part of its digest.
        """
        h = np.array(heights, dtype=np.float32)
        known = np.isfinite(h)
        w = np.where(known, np.float32(prior_weight), np.float32(0))
        if confidence is not None:
            conf = np.asarray(confidence, dtype=np.float32)
            if conf.shape != h.shape:
                raise ValueError(f"prior confidence shape {conf.shape} != heights {h.shape}")
            w = w * np.clip(np.nan_to_num(conf, nan=0.0), 0.0, 1.0)
        # A known cell with zero weight is still known: it is replaced by the first observation.
        return cls(
            heights=h,
            weight=w.astype(np.float32),
            count=np.zeros(h.shape, np.int32),
            origin=origin,
            res=res,
            version=version,
            prior_digest=heights_digest(h, origin, res, crs),
            crs=crs,
        )

    def confidence(self, weight_cap: float) -> np.ndarray:
        """float32 (H, W) in [0, 1]: ``weight / weight_cap``."""
        return np.clip(self.weight / np.float32(weight_cap), 0.0, 1.0).astype(np.float32)

    def copy(self) -> GridMap:
        return GridMap(
            self.heights.copy(),
            self.weight.copy(),
            self.count.copy(),
            self.origin,
            self.res,
            self.version,
            self.prior_digest,
            self.crs,
            self.epoch,
        )

    def crop(self, r0: int, r1: int, c0: int, c1: int) -> GridMap:
        """Rows ``r0:r1``, cols ``c0:c1`` as their own map (copies; origin moved to the crop's corner)."""
        H, W = self.shape
        if not (0 <= r0 < r1 <= H and 0 <= c0 < c1 <= W):
            raise ValueError(f"crop rows {r0}:{r1} cols {c0}:{c1} outside the map {H}x{W}")
        return GridMap(
            self.heights[r0:r1, c0:c1].copy(),
            self.weight[r0:r1, c0:c1].copy(),
            self.count[r0:r1, c0:c1].copy(),
            (self.origin[0] + c0 * self.res, self.origin[1] + r0 * self.res),
            self.res,
            self.version,
            self.prior_digest,
            self.crs,
            self.epoch,
        )

    def cells_of_bounds(self, x0: float, y0: float, x1: float, y1: float) -> tuple[int, int, int, int]:
        """Rows/cols ``(r0, r1, c0, c1)`` of the cells overlapping the world box, clipped to the map."""
        if not all(np.isfinite([x0, y0, x1, y1])) or x1 <= x0 or y1 <= y0:
            raise ValueError(f"bad world bounds x {x0}..{x1}, y {y0}..{y1}")
        H, W = self.shape
        c0 = max(int(np.floor((x0 - self.origin[0]) / self.res)), 0)
        c1 = min(int(np.ceil((x1 - self.origin[0]) / self.res)), W)
        r0 = max(int(np.floor((y0 - self.origin[1]) / self.res)), 0)
        r1 = min(int(np.ceil((y1 - self.origin[1]) / self.res)), H)
        if r0 >= r1 or c0 >= c1:
            raise ValueError(f"world bounds x {x0}..{x1}, y {y0}..{y1} do not overlap the map")
        return r0, r1, c0, c1


@dataclass
class Tile:
    """The changed part of a map after one moment: rows ``r0:r0+h``, cols ``c0:c0+w``.

    Attributes:
        r0, c0: top-left cell of the tile in the global grid.
        heights: float32 (h, w) metres (NaN unknown).
        confidence: float32 (h, w) in [0, 1].
        version: map version after the change.
        origin, res, map_shape: the global grid the tile belongs to.
    """

    r0: int
    c0: int
    heights: np.ndarray
    confidence: np.ndarray
    version: int
    origin: tuple[float, float]
    res: float
    map_shape: tuple[int, int]

    @property
    def box(self) -> tuple[int, int, int, int]:
        """``(r0, r1, c0, c1)`` of the tile in the global grid."""
        h, w = self.heights.shape
        return self.r0, self.r0 + h, self.c0, self.c0 + w
