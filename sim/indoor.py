"""Procedural indoor scenes: rooms, doors, furniture under a ceiling.

:func:`generate_indoor` is deterministic in ``(style, seed)`` and builds any indoor style: ``indoor``
(the first floor plan, S3DIS-like rooms from a binary partition, kept byte for byte) or one of the
layout families of :mod:`sim.indoor_layouts` (offices with corridors, apartments, pillar halls,
warehouses; :data:`INDOOR_GENERATORS`). The corridor graph joins room centres through the doors.
Called through :func:`sim.city.generate`.
"""

from __future__ import annotations

import numpy as np

from sim.canvas import Canvas, rng_for
from sim.indoor_layouts import LAYOUTS
from sim.scene import (
    FLOOR,
    FURNITURE,
    INDOOR_CEILING_M,
    INDOOR_NAV_RES,
    INDOOR_RENDER_RES,
    INDOOR_SIZE_M,
    WALL,
    City,
)

INDOOR_GENERATORS = {"indoor": None, **LAYOUTS}
"""Indoor style -> generator (``indoor``: :func:`generate_indoor`'s own floor plan)."""


def generate_indoor(
    style: str, seed: int, size_m: float | None = None, render_res: float | None = None
) -> City:
    """An indoor scene of ``style`` (a key of :data:`INDOOR_GENERATORS`).

    ``size_m`` defaults to 32 m, ``render_res`` (the fine cell) to 0.05 m; it must divide the
    navigation cell (0.25 m). ``indoor``: rooms from a binary space partition, doors, furniture along
    the walls; walls and the ceiling 2.8 m high (the other families draw their own ceiling height).
    """
    if style not in INDOOR_GENERATORS:
        raise ValueError(f"unknown indoor style {style!r}; choose one of {tuple(INDOOR_GENERATORS)}")
    size_m = size_m or INDOOR_SIZE_M
    res = render_res or INDOOR_RENDER_RES
    gen = INDOOR_GENERATORS[style]
    if gen is not None:
        return gen(style, seed, size_m, res)
    k = int(round(INDOOR_NAV_RES / res))
    if k < 1 or abs(k * res - INDOOR_NAV_RES) > 1e-9:
        raise ValueError(f"indoor render_res must divide {INDOOR_NAV_RES} m, got {res}")
    n = max(int(round(size_m / INDOOR_NAV_RES)), 16) * k
    size = n * res
    rng = rng_for(style, seed)
    cv = Canvas(n, n, res, (0.0, 0.0))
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


def _reserve_line(cv: Canvas, reserved: np.ndarray, a, b, half: float) -> None:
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
