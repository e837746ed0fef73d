"""Rays through a 2.5D grid: the surface each ray hit and the free space it passed through.

Two users: the depth-projection baselines of the navigation episodes (:mod:`pipeline.methods`, one ray per
depth pixel) and the mapper's free-space carving (:func:`keypoint_carve`, one ray per SLAM keypoint,
from the camera centre to the point).

A ray that reached a point passed through free space on the way: every cell it crossed is lower than
the ray's height there (in a 2.5D map a column is solid from the ground up to its height). The lowest
such height over the rays is the cell's upper bound ``U``; the highest hit is its lower bound ``L``.
:class:`FreeSpace` keeps the keypoint evidence of a map over the moments and turns it into bounds that
hold for whole cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage


def _ray_bounds_py(o, d, t, hit, rng_m, x0, y0, res, H, W, max_range, ceiling):
    """Per-cell lower bounds ``L`` (highest hit) and upper bounds ``U`` (lowest free-space pass), flat
    float64 ``(H*W,)``; -inf / +inf where a cell got none.

    ``o``: (3,) ray origin; ``d``: (R, 3) ray directions per unit of ``t``; ``t``: (R,) the hit of ray k
    is ``o + t[k] * d[k]``; ``hit``: (R,) usable hits; ``rng_m``: (R,) how far ray k is known free
    (metres from ``o``). Samples every ``res / 2`` along each ray, stopping ``res`` before
    ``min(rng_m, max_range)`` (``max_range`` for a ray without a hit) or below the ground; hits at or
    above ``ceiling`` (an indoor ceiling) are not surfaces of the map."""
    L = np.full(H * W, -np.inf)
    U = np.full(H * W, np.inf)
    step = res / 2.0
    for k in range(d.shape[0]):
        dx, dy, dz = d[k, 0], d[k, 1], d[k, 2]
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        if n <= 0.0:
            continue
        if hit[k]:
            # nudged 2 cm past the surface: a facade hit lies on the boundary of its cell, and must count
            # for the cell behind it, not the free one in front
            tk = t[k] + 0.02 / n
            px, py, pz = o[0] + tk * dx, o[1] + tk * dy, o[2] + tk * dz
            c = int(math.floor((px - x0) / res))
            r = int(math.floor((py - y0) / res))
            if 0 <= r < H and 0 <= c < W and pz < ceiling:
                z = max(pz, 0.0)
                if z > L[r * W + c]:
                    L[r * W + c] = z
            end = min(rng_m[k], max_range) - res
        else:
            end = max_range - res
        if not end < 1e9:  # an unbounded ray (infinite range, NaN) is not sampled
            continue
        s = step
        while s < end:
            qx = o[0] + s * dx / n
            qy = o[1] + s * dy / n
            qz = o[2] + s * dz / n
            if qz < 0.0:
                break
            c = int(math.floor((qx - x0) / res))
            r = int(math.floor((qy - y0) / res))
            if 0 <= r < H and 0 <= c < W:
                if qz < U[r * W + c]:
                    U[r * W + c] = qz
            s += step
    return L, U


try:
    import numba

    ray_bounds = numba.njit(cache=True, nogil=True)(_ray_bounds_py)
except Exception:  # pragma: no cover - numba is a dependency; keep a slow path anyway
    ray_bounds = _ray_bounds_py


def keypoint_carve(
    camera: np.ndarray,
    points: np.ndarray,
    sigma: np.ndarray | None,
    origin: tuple[float, float],
    res: float,
    shape: tuple[int, int],
    n_sigma: float,
    default_sigma: float = 1.0,
) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
    """Upper bounds from the rays camera -> keypoint, on the part of the grid the rays can reach:
    ``(U, (r0, r1, c0, c1))`` with ``U`` float64 ``(r1 - r0, c1 - c0)`` (+inf where no ray passed), or
    None when no ray carves (whole-map arrays would cost a pass over the map at every moment).

    Keypoint k is known only to ``sigma[k]`` along its ray (triangulation error is worst there), so
    its ray is taken as free up to ``range - n_sigma * sigma`` and (:func:`ray_bounds`) sampled up to
    ``res`` before that; a point closer than that carves nothing. Points or sigmas that are not finite
    are skipped.
    """
    H, W = int(shape[0]), int(shape[1])
    o = np.asarray(camera, dtype=np.float64).reshape(3)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    sig = np.full(len(p), default_sigma) if sigma is None else np.asarray(sigma, np.float64).reshape(-1)
    if sig.shape[0] != p.shape[0]:
        raise ValueError(f"sigma has {sig.shape[0]} values for {p.shape[0]} keypoints")
    if not np.isfinite(o).all():
        raise ValueError(f"camera centre must be finite, got {o}")
    ok = np.isfinite(p).all(axis=1) & np.isfinite(sig) & (sig >= 0)
    d = p[ok] - o[None]
    free = np.linalg.norm(d, axis=1) - n_sigma * sig[ok]
    keep = free > res  # a ray known free for less than a cell carves nothing
    d, free = d[keep], free[keep]
    if d.shape[0] == 0:
        return None
    # the rays stay inside the box of the camera and the points
    xy = np.vstack([o[None, :2], o[None, :2] + d[:, :2]])
    c0 = max(int(np.floor((xy[:, 0].min() - origin[0]) / res)) - 1, 0)
    c1 = min(int(np.floor((xy[:, 0].max() - origin[0]) / res)) + 2, W)
    r0 = max(int(np.floor((xy[:, 1].min() - origin[1]) / res)) - 1, 0)
    r1 = min(int(np.floor((xy[:, 1].max() - origin[1]) / res)) + 2, H)
    if r0 >= r1 or c0 >= c1:
        return None
    # every ray is a "hit": its sampling stops `res` before `free` (a ray without a hit would run to
    # `max_range`, which is infinite here)
    _, U = ray_bounds(
        o,
        np.ascontiguousarray(d),
        np.ones(d.shape[0]),
        np.ones(d.shape[0], dtype=np.bool_),
        np.ascontiguousarray(free),
        float(origin[0]) + c0 * res,
        float(origin[1]) + r0 * res,
        float(res),
        r1 - r0,
        c1 - c0,
        np.inf,
        np.inf,
    )
    return U.reshape(r1 - r0, c1 - c0), (r0, r1, c0, c1)


class FreeSpace:
    """Free-space evidence of one map: the lowest height a keypoint ray passed over each part of it, kept
    over the moments (the scene is static), and the upper bound it gives a cell.

    One ray is thin: it proves free only the strip it crossed, while a map cell's height is that of
    the highest part of it (a cell on a building's edge is half street, half roof; a ray along the
    street half must not cut the roof). So the evidence is kept on sub-cells ``sub`` times finer than
    the map, and a cell's bound (:meth:`bound`) is the *highest* evidence of its own sub-cells, once
    every one of them has some: it holds for anything as wide as a sub-cell, and frees a street cell
    beside a wall once rays covered it. A map with ``sub=1`` (a map already as fine as its obstacles,
    indoors) uses the 3 x 3 rule instead: the highest evidence of the cell's whole 3 x 3 neighbourhood,
    which never frees a cell beside a building. (Taking the lower of both rules on sub-cell evidence
    was tried and dropped: a cell partly covered by a small building has low rays over every cell of
    its neighbourhood, and the 3 x 3 rule then cuts it; 11 collisions against 3 in 80 validation
    episodes at 10 m.)

    The evidence is stored in blocks of ``BLOCK x BLOCK`` sub-cells made when a ray first reaches
    them, so a large map costs only the part of it the drone saw.

    Args:
        shape: the map's (H, W); origin, res: its grid; sub: sub-cells per cell side.
    """

    BLOCK = 256

    def __init__(self, shape: tuple[int, int], origin: tuple[float, float], res: float, sub: int = 1) -> None:
        if sub < 1:
            raise ValueError(f"FreeSpace needs sub >= 1, got {sub}")
        self.shape = (int(shape[0]), int(shape[1]))
        self.origin = (float(origin[0]), float(origin[1]))
        self.res = float(res)
        self.sub = int(sub)
        self.fine_shape = (self.shape[0] * self.sub, self.shape[1] * self.sub)
        self._blocks: dict[tuple[int, int], np.ndarray] = {}

    @classmethod
    def for_map(
        cls, shape: tuple[int, int], origin: tuple[float, float], res: float, cell_m: float = 0.5
    ) -> FreeSpace:
        """Evidence on sub-cells of about ``cell_m`` metres (``sub = round(res / cell_m)``, at least 1: a
        map already that fine has the 3 x 3 rule)."""
        if not (math.isfinite(cell_m) and cell_m > 0):
            raise ValueError(f"cell_m must be a positive number of metres, got {cell_m}")
        return cls(shape, origin, res, sub=max(int(round(res / cell_m)), 1))

    def _spans(self, f0: int, f1: int, e0: int, e1: int):
        """The blocks a fine region ``rows f0:f1, cols e0:e1`` (inside the map) overlaps: ``(key, region
        slices, block slices)``."""
        B = self.BLOCK
        for br in range(f0 // B, (f1 - 1) // B + 1):
            r0, r1 = max(f0, br * B), min(f1, (br + 1) * B)
            for bc in range(e0 // B, (e1 - 1) // B + 1):
                c0, c1 = max(e0, bc * B), min(e1, (bc + 1) * B)
                yield (
                    (br, bc),
                    (slice(r0 - f0, r1 - f0), slice(c0 - e0, c1 - e0)),
                    (slice(r0 - br * B, r1 - br * B), slice(c0 - bc * B, c1 - bc * B)),
                )

    def read(self, f0: int, f1: int, e0: int, e1: int) -> np.ndarray:
        """float32 evidence of sub-cell rows ``f0:f1``, cols ``e0:e1`` (+inf where no ray passed and off
        the map)."""
        out = np.full((f1 - f0, e1 - e0), np.inf, np.float32)
        Hf, Wf = self.fine_shape
        a0, a1, b0, b1 = max(f0, 0), min(f1, Hf), max(e0, 0), min(e1, Wf)
        if a0 >= a1 or b0 >= b1:
            return out
        part = out[a0 - f0 : a1 - f0, b0 - e0 : b1 - e0]
        for key, reg, blk in self._spans(a0, a1, b0, b1):
            block = self._blocks.get(key)
            if block is not None:
                part[reg] = block[blk]
        return out

    @property
    def evidence(self) -> np.ndarray:
        """float32 (H * sub, W * sub): the lowest ray height over each sub-cell so far (+inf: no ray).
        The whole map at once: for small maps and tests."""
        return self.read(0, self.fine_shape[0], 0, self.fine_shape[1])

    def add(
        self, camera: np.ndarray, points: np.ndarray, sigma: np.ndarray | None, n_sigma: float
    ) -> tuple[int, int, int, int] | None:
        """Add one moment's rays (:func:`keypoint_carve`); the box ``(r0, r1, c0, c1)`` of the cells whose
        :meth:`bound` may have changed (with ``sub=1`` grown by one cell), or None."""
        fine_res = self.res / self.sub
        got = keypoint_carve(camera, points, sigma, self.origin, fine_res, self.fine_shape, n_sigma)
        if got is None:
            return None
        fine, (f0, f1, e0, e1) = got
        rr, cc = np.nonzero(np.isfinite(fine))
        if rr.size == 0:
            return None
        fine = fine.astype(np.float32)
        B = self.BLOCK
        for key, reg, blk in self._spans(f0, f1, e0, e1):
            sub = fine[reg]
            if not np.isfinite(sub).any():
                continue
            block = self._blocks.get(key)
            if block is None:
                block = self._blocks[key] = np.full((B, B), np.inf, np.float32)
            np.minimum(block[blk], sub, out=block[blk])
        rr, cc = rr + f0, cc + e0
        H, W = self.shape
        k, g = self.sub, int(self.sub == 1)  # the 3 x 3 rule reaches one cell further
        return (
            max(int(rr.min()) // k - g, 0),
            min(int(rr.max()) // k + 1 + g, H),
            max(int(cc.min()) // k - g, 0),
            min(int(cc.max()) // k + 1 + g, W),
        )

    def bound(self, box: tuple[int, int, int, int]) -> np.ndarray:
        """float32 upper bounds of the cells ``box`` (rows r0:r1, cols c0:c1), by the sub-cell rule or,
        with ``sub=1``, the 3 x 3 rule (class docstring); +inf where the rule needs evidence that is
        missing (and off the map)."""
        r0, r1, c0, c1 = box
        k = self.sub
        if k > 1:
            fine = self.read(r0 * k, r1 * k, c0 * k, c1 * k)
            return fine.reshape(r1 - r0, k, c1 - c0, k).max(axis=(1, 3))
        ev = self.read(r0 - 1, r1 + 1, c0 - 1, c1 + 1)
        return ndimage.maximum_filter(ev, size=3, mode="constant", cval=np.inf)[1:-1, 1:-1]


@dataclass(frozen=True)
class CameraView:
    """Where the camera of a moment was and what it could see (a pinhole camera, OpenCV axes: x right,
    y down, z forward)."""

    world_T_camera: np.ndarray
    """float (4, 4) camera-to-world pose."""
    intrinsics: tuple[float, float, float, float]
    """``(fx, fy, cx, cy)`` pixels, of an image of ``width`` x ``height``."""
    width: int
    height: int

    def __post_init__(self) -> None:
        T = np.asarray(self.world_T_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"world_T_camera must be a finite 4x4 matrix, got shape {T.shape}")
        k = tuple(float(v) for v in self.intrinsics)
        if len(k) != 4 or not np.isfinite(k).all() or k[0] <= 0 or k[1] <= 0:
            raise ValueError(
                f"intrinsics must be finite (fx, fy, cx, cy) with fx, fy > 0, got {self.intrinsics}"
            )
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width} x {self.height}")
        object.__setattr__(self, "world_T_camera", T)
        object.__setattr__(self, "intrinsics", k)

    @property
    def centre(self) -> np.ndarray:
        """float64 (3,) the camera centre in the world, metres."""
        return self.world_T_camera[:3, 3].copy()

    def sees(self, points: np.ndarray) -> np.ndarray:
        """bool (N,): which world points (N, 3) lie in front of the camera and project into the image
        (occlusion is not checked)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        R, t = self.world_T_camera[:3, :3], self.world_T_camera[:3, 3]
        pc = (p - t) @ R
        fx, fy, cx, cy = self.intrinsics
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = fx * pc[:, 0] / z + cx
            v = fy * pc[:, 1] / z + cy
        return (z > 0.1) & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
