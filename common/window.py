"""The local map window ahead of the drone: cut out of a global height map, written back.

Conventions (docs/CONTRACTS.md, "Units and frames"):

* Global grid: cell ``(r, c)`` has its centre at ``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``;
  rows grow with ``y`` (north).
* Window: ``W x W`` cells of size ``cell`` metres, rotated to the drone's heading ``yaw``
  (radians, counter-clockwise from east). Window row ``i`` grows forward (away from the drone),
  window column ``j`` grows to the drone's right. The drone sits at ``(W/2, 0)`` in (col, row)
  units: the middle of the window's near edge. The centre of window cell ``(i, j)`` lies
  ``(i + 0.5) * cell`` metres forward and ``(j + 0.5 - W/2) * cell`` metres to the right.
* Window coordinates of a point are ``(u, v, h)``: ``u`` the continuous column, ``v`` the
  continuous row (both in cells, cell ``(i, j)`` spans ``u in [j, j+1)``, ``v in [i, i+1)``), and
  ``h`` its height in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WindowSpec:
    """Size of the local window."""

    size: int = 20
    """W: cells per side (paper default 20)."""
    cell: float = 2.0
    """Cell size in metres."""

    def __post_init__(self) -> None:
        if self.size < 2:
            raise ValueError(f"WindowSpec.size must be >= 2, got {self.size}")
        if not (self.cell > 0 and np.isfinite(self.cell)):
            raise ValueError(f"WindowSpec.cell must be a positive finite number, got {self.cell}")


DEFAULT_WINDOW = WindowSpec()
"""The one default window: W = 20 cells of 2 m, the window of the shipped model
(``models/vgfnet_lite.onnx.json``: ``config.window``) and of the mapper's default ``--cell``. SLAM selects
its keypoints in it, so they fall in the window the mapper cuts."""


def _axes(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    right = np.array([np.sin(yaw), -np.cos(yaw)])
    return fwd, right


def window_cell_centers(xy: tuple[float, float] | np.ndarray, yaw: float, spec: WindowSpec) -> np.ndarray:
    """World ``(x, y)`` of every window cell centre: float64 ``(W, W, 2)`` metres, indexed ``[i, j]``."""
    fwd, right = _axes(yaw)
    W, s = spec.size, spec.cell
    f = (np.arange(W) + 0.5) * s
    r = (np.arange(W) + 0.5 - W / 2) * s
    pts = np.asarray(xy, dtype=np.float64)[None, None, :] + f[:, None, None] * fwd + r[None, :, None] * right
    return pts


def world_to_window(
    points: np.ndarray, xy: tuple[float, float] | np.ndarray, yaw: float, spec: WindowSpec
) -> np.ndarray:
    """World points ``(N, 3)`` (x, y, z metres) to window coordinates ``(N, 3)`` (u, v, h)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    fwd, right = _axes(yaw)
    d = p[:, :2] - np.asarray(xy, dtype=np.float64)[None, :]
    v = d @ fwd / spec.cell
    u = d @ right / spec.cell + spec.size / 2
    return np.stack([u, v, p[:, 2]], axis=1)


def window_to_world(
    uvh: np.ndarray, xy: tuple[float, float] | np.ndarray, yaw: float, spec: WindowSpec
) -> np.ndarray:
    """Inverse of :func:`world_to_window`: ``(N, 3)`` (u, v, h) to world ``(N, 3)``."""
    q = np.asarray(uvh, dtype=np.float64)
    fwd, right = _axes(yaw)
    xy0 = np.asarray(xy, dtype=np.float64)
    world_xy = (
        xy0[None, :] + (q[:, 1:2] * spec.cell) * fwd + ((q[:, 0:1] - spec.size / 2) * spec.cell) * right
    )
    return np.concatenate([world_xy, q[:, 2:3]], axis=1)


def world_to_grid(xy: np.ndarray, origin: tuple[float, float], res: float) -> np.ndarray:
    """World ``(..., 2)`` to continuous grid ``(..., 2)`` as (row, col); cell centres sit at integer + 0.5."""
    xy = np.asarray(xy, dtype=np.float64)
    col = (xy[..., 0] - origin[0]) / res
    row = (xy[..., 1] - origin[1]) / res
    return np.stack([row, col], axis=-1)


def cut_window(
    heights: np.ndarray,
    origin: tuple[float, float],
    res: float,
    xy: tuple[float, float] | np.ndarray,
    yaw: float,
    spec: WindowSpec,
    fill: float = np.nan,
) -> np.ndarray:
    """Sample the global map at the window's cell centres (nearest cell): float32 ``(W, W)``.

    Window cells whose centre falls outside the global map get ``fill``.
    """
    rc = world_to_grid(window_cell_centers(xy, yaw, spec), origin, res)
    r = np.floor(rc[..., 0]).astype(np.int64)
    c = np.floor(rc[..., 1]).astype(np.int64)
    H, Wg = heights.shape
    inside = (r >= 0) & (r < H) & (c >= 0) & (c < Wg)
    out = np.full((spec.size, spec.size), fill, dtype=np.float32)
    out[inside] = heights[r[inside], c[inside]]
    return out


def window_footprint(
    shape: tuple[int, int],
    origin: tuple[float, float],
    res: float,
    xy: tuple[float, float] | np.ndarray,
    yaw: float,
    spec: WindowSpec,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Global cells whose centre lies inside the window, and the window cell that covers each.

    Returns ``(rows, cols, i, j)``: int64 arrays of equal length. Used to write a refined window back.
    """
    H, Wg = shape
    corners = window_cell_centers(xy, yaw, spec)
    rc = world_to_grid(corners, origin, res)
    pad = 1
    r0 = max(int(np.floor(rc[..., 0].min())) - pad, 0)
    r1 = min(int(np.ceil(rc[..., 0].max())) + pad + 1, H)
    c0 = max(int(np.floor(rc[..., 1].min())) - pad, 0)
    c1 = min(int(np.ceil(rc[..., 1].max())) + pad + 1, Wg)
    if r0 >= r1 or c0 >= c1:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, e
    rr, cc = np.mgrid[r0:r1, c0:c1]
    x = origin[0] + (cc + 0.5) * res
    y = origin[1] + (rr + 0.5) * res
    uvh = world_to_window(np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1), xy, yaw, spec)
    j = np.floor(uvh[:, 0]).astype(np.int64)
    i = np.floor(uvh[:, 1]).astype(np.int64)
    ok = (i >= 0) & (i < spec.size) & (j >= 0) & (j < spec.size)
    return rr.ravel()[ok], cc.ravel()[ok], i[ok], j[ok]


def window_sampled_cells(
    shape: tuple[int, int],
    origin: tuple[float, float],
    res: float,
    xy: tuple[float, float] | np.ndarray,
    yaw: float,
    spec: WindowSpec,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The inverse of :func:`cut_window`: each global cell that a window cell was sampled from, and
    that window cell. Returns ``(rows, cols, i, j)``, int64 arrays of equal length, one entry per
    global cell.

    Window cell ``(i, j)`` holds the height of the global cell its centre falls in, in the training
    targets (``cut_window`` of the true map) as in the model's input, so that is the cell its output
    belongs to. Where two window cells fall in one global cell (the window is rotated) the one whose
    centre is nearer the cell's centre is kept; a global cell no window centre falls in is not in the
    result (at most a few per cent of the window's footprint, at 45 degrees). Writing back with
    :func:`window_footprint` instead (each global cell takes the window cell over its centre) moves a
    building edge by up to a cell into the street when the window is rotated.
    """
    H, Wg = shape
    rc = world_to_grid(window_cell_centers(xy, yaw, spec), origin, res).reshape(-1, 2)
    r = np.floor(rc[:, 0]).astype(np.int64)
    c = np.floor(rc[:, 1]).astype(np.int64)
    ok = (r >= 0) & (r < H) & (c >= 0) & (c < Wg)
    k = np.flatnonzero(ok)
    if k.size == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, e
    off = np.hypot(rc[k, 0] - (r[k] + 0.5), rc[k, 1] - (c[k] + 0.5))
    flat = r[k] * Wg + c[k]
    order = np.lexsort((off, flat))  # by cell, nearest centre first
    first = np.ones(order.size, dtype=bool)
    first[1:] = flat[order][1:] != flat[order][:-1]
    keep = k[order[first]]
    i, j = np.divmod(keep, spec.size)
    return r[keep], c[keep], i.astype(np.int64), j.astype(np.int64)


def carry_index(
    prev_xy: tuple[float, float] | np.ndarray,
    prev_yaw: float,
    xy: tuple[float, float] | np.ndarray,
    yaw: float,
    spec: WindowSpec,
) -> np.ndarray:
    """Map memory from the previous window to the current one: int32 ``(W, W)``.

    Entry ``[i, j]`` is the flat index ``i' * W + j'`` of the previous window's cell that covers the
    centre of the current cell ``(i, j)``, or ``-1`` where the current cell was not in the previous
    window (it then comes from the global map). Training uses it to carry ``M^r_{t}`` into
    the window of moment ``t``.
    """
    centers = window_cell_centers(xy, yaw, spec).reshape(-1, 2)
    uvh = world_to_window(
        np.concatenate([centers, np.zeros((centers.shape[0], 1))], axis=1), prev_xy, prev_yaw, spec
    )
    j = np.floor(uvh[:, 0]).astype(np.int64)
    i = np.floor(uvh[:, 1]).astype(np.int64)
    ok = (i >= 0) & (i < spec.size) & (j >= 0) & (j < spec.size)
    idx = np.where(ok, i * spec.size + j, -1).astype(np.int32)
    return idx.reshape(spec.size, spec.size)
