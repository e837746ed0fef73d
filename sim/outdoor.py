"""Procedural outdoor cities: street layouts (grid or Voronoi), lots, buildings, trees, water, hills.

:func:`generate_outdoor` paints one :class:`~sim.styles.StyleParams` style on a
:class:`~sim.canvas.Canvas`; deterministic in ``(style, seed)``. Called through :func:`sim.city.generate`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Voronoi, cKDTree

from sim.canvas import Canvas, rng_for
from sim.scene import (
    BUILDING,
    GROUND,
    HILL,
    LIGHT,
    MARKING,
    OUTDOOR_NAV_RES,
    OUTDOOR_RENDER_RES,
    OUTDOOR_SIZE_M,
    PARK,
    PLAZA,
    ROAD,
    SIDEWALK,
    TREE,
    WATER,
    City,
)
from sim.styles import STYLE_PARAMS, StyleParams

_SUN_STEPS = ((1, 1), (2, 1), (1, 2), (-1, 1), (-2, 1), (-1, 2), (1, -2), (2, -1), (-1, -1), (-2, -1))
"""Sun directions as grid steps ``(dcol, drow)`` towards the sun; one is drawn per city."""


def generate_outdoor(
    style: str, seed: int, size_m: float | None = None, render_res: float | None = None
) -> City:
    """An outdoor city of ``style`` (a key of :data:`~sim.styles.STYLE_PARAMS`), ``size_m`` square.

    ``size_m`` defaults to 1024 m, ``render_res`` (the fine cell) to 0.5 m; it must divide the
    navigation cell (2 m). The side is rounded to a whole number of navigation cells (at least 8).
    """
    size_m = OUTDOOR_SIZE_M if size_m is None else float(size_m)
    res = OUTDOOR_RENDER_RES if render_res is None else float(render_res)
    k = int(round(OUTDOOR_NAV_RES / res))
    if k < 1 or abs(k * res - OUTDOOR_NAV_RES) > 1e-9:
        raise ValueError(f"render_res must divide {OUTDOOR_NAV_RES} m, got {res}")
    n_nav = max(int(round(size_m / OUTDOOR_NAV_RES)), 8)
    n = n_nav * k
    size = n * res
    rng = rng_for(style, seed)
    p = STYLE_PARAMS[style]
    cv = Canvas(n, n, res, (0.0, 0.0))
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


def _grid_layout(cv: Canvas, p: StyleParams, size: float, rng):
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


def _sidewalk_block(cv: Canvas, p: StyleParams, blk, rng) -> None:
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


def _pond(cv: Canvas, rect, rng) -> None:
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


def _irregular_layout(cv: Canvas, p: StyleParams, size: float, rng):
    """Voronoi blocks: streets along the bisectors of random seed points; buildings rotated per block."""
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


def _hills(cv: Canvas, size: float, rng) -> None:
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


def _sample_height(p: StyleParams, rng, centre_w: float) -> float:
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


def _fill_lot(cv: Canvas, p: StyleParams, lot, size: float, rng) -> None:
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


def _rot_rect_mask(cv: Canvas, cx, cy, hw, hd, ang):
    e = abs(hw * np.cos(ang)) + abs(hd * np.sin(ang)), abs(hw * np.sin(ang)) + abs(hd * np.cos(ang))
    sl = cv.rect(cx - e[0], cx + e[0], cy - e[1], cy + e[1])
    dx = cv.xs[sl[1]][None, :] - cx
    dy = cv.ys[sl[0]][:, None] - cy
    u = dx * np.cos(ang) + dy * np.sin(ang)
    v = -dx * np.sin(ang) + dy * np.cos(ang)
    return sl, (np.abs(u) < hw) & (np.abs(v) < hd)


def _fill_region(cv: Canvas, p: StyleParams, lot, size: float, rng) -> None:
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
