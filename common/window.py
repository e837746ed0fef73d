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

MAP_RES_RANGE: tuple[float, float] = (0.5, 5.0)
"""Map cell sizes (metres) a window of another cell size is cut from and written back to
(:func:`cut_window_any`, :func:`window_to_map`): from 4 map cells per 2 m window cell side to 2.5 window
cells per map cell side. Any ratio in the range is handled (the geometry is per cell centre, not per
integer block); outside it one 2 m window cell stands for hundreds of map cells (400 on a 0.1 m map) or
one map cell for dozens of window cells. A map whose cell equals
the window's is always taken (the nearest-cell cut and its exact inverse)."""

SAME_RES_RTOL = 1e-6
"""A map cell within this relative tolerance of the window cell is "the same": the nearest-cell
:func:`cut_window` and its exact inverse :func:`window_sampled_cells`, bit for bit as before."""


class UnsupportedResolution(ValueError):
    """A map resolution the window is not cut from (outside :data:`MAP_RES_RANGE`, not finite)."""


def check_map_res(res: float, spec: WindowSpec = DEFAULT_WINDOW) -> float:
    """``res`` (metres) as a float when the window ``spec`` can be cut from a map of that cell size:
    the window's own cell, or any cell in :data:`MAP_RES_RANGE`; else :class:`UnsupportedResolution`
    naming the supported range."""
    try:
        r = float(res)
    except (TypeError, ValueError):
        r = float("nan")
    if np.isfinite(r) and (_same_res(r, spec) or MAP_RES_RANGE[0] <= r <= MAP_RES_RANGE[1]):
        return r
    lo, hi = MAP_RES_RANGE
    shown = f"{r:g}" if np.isfinite(r) else repr(res)
    raise UnsupportedResolution(
        f"map resolution {shown} m is not supported: the model's window ({spec.size} x {spec.cell:g} m "
        f"cells) is cut from and written back to maps of {lo:g}-{hi:g} m cells (or {spec.cell:g} m)"
    )


def _same_res(res: float, spec: WindowSpec) -> bool:
    return abs(res - spec.cell) <= SAME_RES_RTOL * spec.cell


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
    pad = 1 + int(np.ceil(spec.cell / (2 * res)))  # half a window cell beyond the outer centres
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


def cut_window_any(
    heights: np.ndarray,
    origin: tuple[float, float],
    res: float,
    xy: tuple[float, float] | np.ndarray,
    yaw: float,
    spec: WindowSpec,
    fill: float = np.nan,
) -> np.ndarray:
    """The window cut from a map of any supported cell size ``res`` (:func:`check_map_res`): float32
    ``(W, W)`` metres, NaN (or ``fill`` off the map) unknown.

    * map cell = window cell: :func:`cut_window` (nearest cell), unchanged;
    * map cell coarser: :func:`cut_window` too: each window cell takes the map cell its centre falls
      in, the height of that spot as the map knows it;
    * map cell finer: each window cell takes the **max** of the known map cells whose centre lies in
      it (:func:`window_footprint`), unknown only when all of them are; a window cell no map centre
      falls in (none at these ratios unless it is off the map) takes the nearest cell. The max, not
      the mean: the window's heights decide what blocks the drone, and a 2 m cell half roof, half
      street is a wall to a planner (the mean would put it at half the roof, a height it may fly
      over), as the simulator's navigation maps take the highest surface of each cell.
    """
    res = check_map_res(res, spec)
    out = cut_window(heights, origin, res, xy, yaw, spec, fill)
    if _same_res(res, spec) or res > spec.cell:
        return out
    rows, cols, i, j = window_footprint(heights.shape, origin, res, xy, yaw, spec)
    flat = i * spec.size + j
    n = spec.size * spec.size
    top = np.full(n, np.nan, dtype=np.float32)
    np.fmax.at(top, flat, heights[rows, cols].astype(np.float32))
    under = np.bincount(flat, minlength=n) > 0
    return np.where(under.reshape(spec.size, spec.size), top.reshape(spec.size, spec.size), out)


def window_to_map(
    shape: tuple[int, int],
    origin: tuple[float, float],
    res: float,
    xy: tuple[float, float] | np.ndarray,
    yaw: float,
    spec: WindowSpec,
    window: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where a window (float (W, W) metres; non-finite cells are not written) goes back into a map of
    ``shape`` cells of ``res`` metres: ``(rows, cols, values)``, int64, int64 and float32 ``(M,)``, one
    entry per map cell, only finite values. The inverse of :func:`cut_window_any`:

    * map cell = window cell: :func:`window_sampled_cells` (each window cell into the map cell it was
      cut from), unchanged;
    * map cell finer: every map cell whose centre lies in the window (:func:`window_footprint`) takes
      the window cell over its centre: all of the ``(W cell / res)^2`` map cells under each window cell;
    * map cell coarser: a map cell holding window cell centres takes the **max** of those that are
      finite (the reverse of the finer cut: an obstacle seen in part of the cell blocks it); a map cell
      whose centre lies in the window but which holds no window centre (ratios under sqrt 2) takes the
      window cell over its centre.
    """
    res = check_map_res(res, spec)
    win = np.asarray(window, dtype=np.float32).reshape(spec.size, spec.size)
    if _same_res(res, spec):
        rows, cols, i, j = window_sampled_cells(shape, origin, res, xy, yaw, spec)
        vals = win[i, j]
    elif res < spec.cell:
        rows, cols, i, j = window_footprint(shape, origin, res, xy, yaw, spec)
        vals = win[i, j]
    else:
        H, Wg = shape
        rc = world_to_grid(window_cell_centers(xy, yaw, spec), origin, res).reshape(-1, 2)
        r = np.floor(rc[:, 0]).astype(np.int64)
        c = np.floor(rc[:, 1]).astype(np.int64)
        ok = (r >= 0) & (r < H) & (c >= 0) & (c < Wg)
        cell_of = r[ok] * Wg + c[ok]
        held, inv = np.unique(cell_of, return_inverse=True)
        top = np.full(held.size, np.nan, dtype=np.float32)
        np.fmax.at(top, inv, win.reshape(-1)[ok])
        fr, fc, fi, fj = window_footprint(shape, origin, res, xy, yaw, spec)
        rest = ~np.isin(fr * Wg + fc, held)
        rows = np.concatenate([held // Wg, fr[rest]])
        cols = np.concatenate([held % Wg, fc[rest]])
        vals = np.concatenate([top, win[fi[rest], fj[rest]]])
    good = np.isfinite(vals)
    if not good.all():
        rows, cols, vals = rows[good], cols[good], vals[good]
    return rows, cols, vals
