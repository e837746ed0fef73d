"""What the view draws, as plain arrays (no Rerun, no Zenoh): the height map as a mesh, height colours,
and the flown path.

The height map is drawn as a height-field mesh (``rr.Mesh3D``): one vertex at the centre of every
cell, at its height, two triangles per 2 x 2 block of known cells. Chosen over the alternatives
because it is the one that reads as 3D terrain and buildings under the viewer's lighting and stays
cheap to update: a depth image is flat in the 3D view, and ``Points3D`` per cell show no surfaces
(streets between roofs are not seen as gaps). The vertices cover every cell (unknown ones at height
0, in no triangle). A map with more cells than ``max_cells`` is shown max-pooled over square blocks
(an obstacle never vanishes from the picture).

The live map is cut into square chunks (:func:`chunk_boxes`, one mesh each, sharing their edge row
and column so the surface has no gaps): a tile re-sends only the chunks it touched, and a chunk's
triangles only when which of its cells are known changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UNKNOWN_RGB = (90, 90, 90)
"""Colour of an unknown cell's vertex (they are in no triangle; seen only where a neighbour is known)."""

_STOPS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float32
)  # viridis at 0, 1/4, 1/2, 3/4, 1: dark low, yellow high
"""Five stops of the height colour map (viridis, as `vgf map get --png` draws heights)."""


def height_colors(h: np.ndarray, top: float) -> np.ndarray:
    """uint8 (..., 3) viridis colours of heights ``h`` (metres) from 0 to ``top``; NaN grey."""
    t = np.clip(np.nan_to_num(h, nan=0.0) / max(float(top), 1e-6), 0.0, 1.0) * (len(_STOPS) - 1)
    i = np.minimum(t.astype(np.int32), len(_STOPS) - 2)
    f = (t - i)[..., None]
    rgb = _STOPS[i] * (1.0 - f) + _STOPS[i + 1] * f
    rgb[np.isnan(h)] = UNKNOWN_RGB
    return rgb.astype(np.uint8)


def pool_max(heights: np.ndarray, max_cells: int) -> tuple[np.ndarray, int]:
    """``(pooled, k)``: ``heights`` (H, W) max-pooled over k x k blocks, the smallest k with at most
    ``max_cells`` blocks (k = 1: unchanged). A block is NaN only when all its cells are."""
    H, W = heights.shape
    k = max(1, math.ceil(math.sqrt(H * W / max(int(max_cells), 1))))
    while math.ceil(H / k) * math.ceil(W / k) > max_cells:
        k += 1
    if k == 1:
        return heights, 1
    Hp, Wp = math.ceil(H / k) * k, math.ceil(W / k) * k
    padded = np.full((Hp, Wp), np.nan, np.float32)
    padded[:H, :W] = heights
    blocks = padded.reshape(Hp // k, k, Wp // k, k)
    return np.fmax.reduce(np.fmax.reduce(blocks, axis=3), axis=1), k  # fmax: NaN only if all NaN


def grid_triangles(known: np.ndarray) -> np.ndarray:
    """uint32 (M, 3) vertex indices (row-major vertex per cell) of two triangles per 2 x 2 block of
    ``known`` (h, w) cells, wound counter-clockwise seen from above (rows grow north, columns east)."""
    h, w = known.shape
    if h < 2 or w < 2:
        return np.zeros((0, 3), np.uint32)
    quad = known[:-1, :-1] & known[:-1, 1:] & known[1:, :-1] & known[1:, 1:]
    r, c = np.nonzero(quad)
    a = (r * w + c).astype(np.uint32)  # south-west corner
    b, d, e = a + 1, a + w, a + w + 1  # south-east, north-west, north-east
    return np.concatenate([np.stack([a, b, e], 1), np.stack([a, e, d], 1)]).astype(np.uint32)


@dataclass
class HeightMesh:
    """A height map as a mesh: arrays for ``rr.Mesh3D``.

    Attributes:
        positions: float32 (h*w, 3) world x, y, z of every (pooled) cell centre; z 0 where unknown.
        normals: float32 (h*w, 3) unit vertex normals of the height field.
        colors: uint8 (h*w, 3) height colours (:func:`height_colors`).
        triangles: uint32 (M, 3) (:func:`grid_triangles` of the known cells).
        block: cells per side of one vertex (1: the map's own cells).
    """

    positions: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    triangles: np.ndarray
    block: int


@dataclass
class GridArrays:
    """Per-vertex arrays of a whole (pooled) map, sliced into chunk meshes by :meth:`mesh`.

    Attributes:
        positions, normals: float32 (h, w, 3); colors: uint8 (h, w, 3); known: bool (h, w).
        block: map cells per side of one vertex.
    """

    positions: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    known: np.ndarray
    block: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.known.shape  # type: ignore[return-value]

    def mesh(self, box: tuple[int, int, int, int] | None = None) -> HeightMesh:
        """The mesh of vertex rows ``r0:r1``, columns ``c0:c1`` (None: all)."""
        r0, r1, c0, c1 = box if box is not None else (0, self.shape[0], 0, self.shape[1])
        return HeightMesh(
            positions=self.positions[r0:r1, c0:c1].reshape(-1, 3),
            normals=self.normals[r0:r1, c0:c1].reshape(-1, 3),
            colors=self.colors[r0:r1, c0:c1].reshape(-1, 3),
            triangles=grid_triangles(self.known[r0:r1, c0:c1]),
            block=self.block,
        )


def grid_arrays(
    heights: np.ndarray, x0: float, y0: float, res: float, max_cells: int = 65536, top: float = 0.0
) -> GridArrays:
    """Vertices, normals and colours of a height map (``heights`` float (H, W) metres, NaN unknown;
    rows grow north, cell ``(r, c)`` centred at ``(x0 + (c + 0.5) res, y0 + (r + 0.5) res)``), max-pooled
    to at most ``max_cells`` vertices. ``top``: the height of the brightest colour (0: the highest cell)."""
    pooled, k = pool_max(np.asarray(heights, np.float32), max_cells)
    h, w = pooled.shape
    step = float(res) * k
    known = np.isfinite(pooled)
    z = np.where(known, pooled, 0.0).astype(np.float32)
    gx, gy = np.meshgrid(float(x0) + (np.arange(w) + 0.5) * step, float(y0) + (np.arange(h) + 0.5) * step)
    positions = np.stack([gx, gy, z], -1).astype(np.float32)
    zero = np.zeros_like(z)
    dzdy = np.gradient(z, step, axis=0) if h > 1 else zero
    dzdx = np.gradient(z, step, axis=1) if w > 1 else zero
    n = np.stack([-dzdx, -dzdy, np.ones_like(z)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    if top <= 0:
        top = float(np.nanmax(pooled)) if known.any() else 1.0
    return GridArrays(positions, n.astype(np.float32), height_colors(pooled, top), known, k)


def height_mesh(
    heights: np.ndarray, x0: float, y0: float, res: float, max_cells: int = 65536, top: float = 0.0
) -> HeightMesh:
    """The whole map as one mesh (:func:`grid_arrays`)."""
    return grid_arrays(heights, x0, y0, res, max_cells, top).mesh()


def chunk_boxes(shape: tuple[int, int], chunk: int) -> dict[tuple[int, int], tuple[int, int, int, int]]:
    """``{(i, j): (r0, r1, c0, c1)}``: the vertex boxes of the chunks of a (h, w) vertex grid, ``chunk``
    vertices per side plus the first row and column of the next chunk (shared edges: no gaps)."""
    h, w = shape
    return {
        (i, j): (i * chunk, min((i + 1) * chunk + 1, h), j * chunk, min((j + 1) * chunk + 1, w))
        for i in range(max(1, math.ceil((h - 1) / chunk)))
        for j in range(max(1, math.ceil((w - 1) / chunk)))
    }


def chunks_touching(
    boxes: dict[tuple[int, int], tuple[int, int, int, int]], rows: tuple[int, int], cols: tuple[int, int]
) -> list[tuple[int, int]]:
    """The chunks whose vertex box meets vertex rows ``rows[0]:rows[1]`` and columns ``cols[0]:cols[1]``
    grown by one (a vertex's normal depends on its neighbours)."""
    r0, r1, c0, c1 = rows[0] - 1, rows[1] + 1, cols[0] - 1, cols[1] + 1
    return [ij for ij, (a, b, c, d) in boxes.items() if a < r1 and r0 < b and c < c1 and c0 < d]


class FlownPath:
    """The drone's flown path: the poses it reported, a point kept only when it is at least
    ``min_step_m`` from the last one kept (a hovering drone adds nothing), at most ``max_points``
    (beyond that every other point is dropped, oldest half first, so a long flight stays bounded)."""

    def __init__(self, min_step_m: float = 0.5, max_points: int = 20000) -> None:
        if min_step_m < 0 or max_points < 2:
            raise ValueError(f"FlownPath: min_step_m {min_step_m} >= 0 and max_points {max_points} >= 2")
        self.min_step_m = float(min_step_m)
        self.max_points = int(max_points)
        self._points: list[tuple[float, float, float]] = []

    def add(self, x: float, y: float, z: float) -> bool:
        """Take a pose; True when it became a point of the path."""
        if self._points:
            lx, ly, lz = self._points[-1]
            if math.dist((lx, ly, lz), (x, y, z)) < self.min_step_m:
                return False
        self._points.append((float(x), float(y), float(z)))
        if len(self._points) > self.max_points:
            half = len(self._points) // 2
            self._points = self._points[:half:2] + self._points[half:]
        return True

    def clear(self) -> None:
        self._points.clear()

    def __len__(self) -> int:
        return len(self._points)

    def array(self) -> np.ndarray:
        """float64 (N, 3) world x, y, z of the points, oldest first."""
        return np.asarray(self._points, np.float64).reshape(-1, 3)
