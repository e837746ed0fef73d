"""Indoor layout families for 2D flight at 0.5 m: offices, apartments, pillar halls, warehouses.

Each generator is deterministic in ``(style, seed)`` and returns a :class:`~sim.scene.City` with
``indoor=True``: walls (one instance per segment, full height), door openings, furniture and clutter
(one instance per piece), and a corridor graph (room centres, doors, corridor and aisle points) whose
edges are straight free lines at flight height, kept clear of furniture.

Clutter is drawn from :data:`CLUTTER` on purpose on both sides of the 0.5 m flight plane: low pieces
(boxes, pallets, low tables, 0.12-0.4 m) that a drone flying at 0.5 m passes over, and pieces from
0.6 m up (desks, sofas, shelves, racks) that it must fly around. Walls, furniture and racks take their
paint from per-scene palettes (:data:`WALL_PAINTS`, :data:`FURNITURE_PAINTS`), jittered per piece,
and half of the scenes are mirrored along the diagonal, so that no model learns one wallpaper or one
corridor direction.

Called through :func:`sim.city.generate` (:data:`sim.indoor.INDOOR_GENERATORS`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim.canvas import Canvas, rng_for
from sim.scene import FLOOR, FURNITURE, INDOOR_NAV_RES, WALL, City

LOW_MAX_M = 0.4
"""Clutter at or below this passes under a 0.5 m flight (the planner's indoor clearance is 0.1 m)."""

CLUTTER: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    # name: (height range, width range, depth range), metres
    "box": ((0.2, 0.35), (0.3, 0.6), (0.3, 0.6)),
    "pallet": ((0.12, 0.18), (1.0, 1.2), (0.8, 1.0)),
    "low_table": ((0.3, 0.4), (0.6, 1.2), (0.5, 0.7)),
    "chair": ((0.8, 1.0), (0.45, 0.55), (0.45, 0.55)),
    "desk": ((0.72, 0.78), (1.2, 1.8), (0.6, 0.8)),
    "table": ((0.72, 0.78), (0.8, 1.6), (0.8, 1.0)),
    "sofa": ((0.75, 0.9), (1.6, 2.2), (0.8, 0.95)),
    "bed": ((0.5, 0.6), (1.9, 2.1), (0.9, 1.6)),
    "cabinet": ((1.0, 1.3), (0.8, 1.2), (0.4, 0.5)),
    "shelf": ((1.8, 2.1), (0.8, 1.6), (0.35, 0.45)),
    "wardrobe": ((1.9, 2.2), (1.0, 1.6), (0.55, 0.65)),
    "counter": ((0.88, 0.95), (1.5, 2.5), (0.6, 0.65)),
    "crate_stack": ((0.6, 1.5), (0.8, 1.2), (0.8, 1.2)),
    "partition": ((1.2, 1.6), (1.5, 3.0), (0.08, 0.12)),
    "plant": ((0.9, 1.4), (0.4, 0.5), (0.4, 0.5)),
    "bin": ((0.3, 0.4), (0.3, 0.4), (0.3, 0.4)),
}
"""The clutter catalogue; low pieces (<= :data:`LOW_MAX_M`): box, pallet, low_table, bin."""

WALL_PAINTS = np.array(
    [
        [232, 230, 222],  # white
        [222, 210, 186],  # beige
        [196, 200, 204],  # light grey
        [150, 154, 158],  # concrete
        [205, 220, 205],  # sage
        [200, 212, 228],  # pale blue
        [232, 212, 196],  # peach
        [168, 98, 74],  # brick
        [112, 120, 130],  # slate
        [236, 224, 170],  # yellow
    ]
)
"""Base wall colours (RGB); a scene picks a few, each wall segment of a room shares one."""

FURNITURE_PAINTS = np.array(
    [
        [150, 110, 70],  # oak
        [96, 64, 42],  # walnut
        [200, 170, 120],  # birch
        [70, 70, 76],  # black
        [210, 210, 212],  # white laminate
        [60, 90, 140],  # blue fabric
        [140, 50, 45],  # red fabric
        [80, 120, 80],  # green fabric
        [190, 120, 40],  # orange steel (racks)
        [40, 80, 160],  # blue steel (racks)
        [160, 140, 110],  # cardboard
    ]
)
"""Base furniture colours (RGB)."""


class Plan:
    """One indoor scene under construction: a canvas, its random stream, walls, clutter and the graph."""

    def __init__(self, style: str, seed: int, size_m: float, res: float, ceiling: tuple[float, float]):
        k = int(round(INDOOR_NAV_RES / res))
        if k < 1 or abs(k * res - INDOOR_NAV_RES) > 1e-9:
            raise ValueError(f"indoor render_res must divide {INDOOR_NAV_RES} m, got {res}")
        n = max(int(round(size_m / INDOOR_NAV_RES)), 32) * k
        self.style, self.seed = style, int(seed)
        self.rng = rng_for(style, seed)
        self.size = n * res
        self.cv = Canvas(n, n, res, (0.0, 0.0))
        self.cv.sem[:] = FLOOR
        self.H = float(self.rng.uniform(*ceiling))
        self.wall_t = float(self.rng.uniform(0.12, 0.25))
        self.paints = WALL_PAINTS[self.rng.choice(len(WALL_PAINTS), size=3, replace=False)]
        self.fpaints = FURNITURE_PAINTS[self.rng.choice(len(FURNITURE_PAINTS), size=4, replace=False)]
        self.reserved = np.zeros(self.cv.h.shape, dtype=bool)
        self.nodes: list[tuple[float, float]] = []
        self.edges: list[tuple[int, int]] = []
        self.rooms: list[tuple[float, float, float, float]] = []
        """Rooms drawn by :meth:`room_walls` (xa, xb, ya, yb)."""
        self.m = 0.3  # outer wall thickness
        S, m = self.size, self.m
        paint = self.paint()
        for xa, xb, ya, yb in ((0, S, 0, m), (0, S, S - m, S), (0, m, 0, S), (S - m, S, 0, S)):
            self.wall(xa, xb, ya, yb, paint)

    # --- painting ---------------------------------------------------------------------------------
    def paint(self) -> np.ndarray:
        """One wall paint of the scene's palette, jittered."""
        base = self.paints[int(self.rng.integers(len(self.paints)))]
        return np.clip(base + self.rng.integers(-12, 13, size=3), 0, 255).astype(np.uint8)

    def _instance(self, rgb) -> int:
        i = self.cv.new_building(self.rng, (1, 0, 0, 1))
        self.cv.colors[i] = np.asarray(rgb, dtype=np.uint8)
        return i

    def wall(self, xa: float, xb: float, ya: float, yb: float, rgb) -> None:
        """A full-height wall box (metres; its own instance)."""
        sl = self.cv.rect(xa, xb, ya, yb)
        if sl[0].stop > sl[0].start and sl[1].stop > sl[1].start:
            self.cv.put(sl, self.H, WALL, self._instance(rgb))

    def room_walls(self, xa: float, xb: float, ya: float, yb: float) -> None:
        """The four walls of a room centred on its edges, in one paint."""
        self.rooms.append((xa, xb, ya, yb))
        t = self.wall_t / 2
        rgb = self.paint()
        self.wall(xa - t, xb + t, ya - t, ya + t, rgb)
        self.wall(xa - t, xb + t, yb - t, yb + t, rgb)
        self.wall(xa - t, xa + t, ya - t, yb + t, rgb)
        self.wall(xb - t, xb + t, ya - t, yb + t, rgb)

    def door(self, x: float, y: float, along_x: bool, width: float) -> None:
        """Open a door of ``width`` centred at ``(x, y)`` in a wall running along x (or y)."""
        d = self.wall_t / 2 + 0.1
        if along_x:
            sl = self.cv.rect(x - width / 2, x + width / 2, y - d, y + d)
        else:
            sl = self.cv.rect(x - d, x + d, y - width / 2, y + width / 2)
        self.cv.put(sl, 0.0, FLOOR, 0, occupy=False)
        self.reserve_box(x, y, 0.9)

    # --- graph -------------------------------------------------------------------------------------
    def node(self, x: float, y: float) -> int:
        self.nodes.append((float(x), float(y)))
        return len(self.nodes) - 1

    def link(self, i: int, j: int, half: float = 0.55) -> None:
        """An edge of the graph, its straight line kept free of furniture (``half`` metres each side)."""
        self.edges.append((i, j))
        _reserve_line(self.cv, self.reserved, self.nodes[i], self.nodes[j], half)

    def enter(self, room_node: int, door_node: int, along_x: bool, depth: float = 0.5) -> None:
        """Join a room's node to a door through a point ``depth`` metres in front of the door on the
        room's side, so that the last stretch crosses the wall square to it."""
        (x, y), (dx, dy) = self.nodes[room_node], self.nodes[door_node]
        if along_x:
            a = self.node(dx, dy + np.copysign(depth, y - dy))
        else:
            a = self.node(dx + np.copysign(depth, x - dx), dy)
        self.link(room_node, a)
        self.link(a, door_node)

    def reserve_box(self, x: float, y: float, half: float) -> None:
        self.reserved[self.cv.rect(x - half, x + half, y - half, y + half)] = True

    # --- clutter -----------------------------------------------------------------------------------
    def piece(self, kind: str) -> tuple[float, float, float]:
        """``(height, width, depth)`` of one piece of ``kind``, rotated by 90 degrees half the time."""
        (h0, h1), (w0, w1), (d0, d1) = CLUTTER[kind]
        h, w, d = (float(self.rng.uniform(a, b)) for a, b in ((h0, h1), (w0, w1), (d0, d1)))
        return (h, d, w) if self.rng.random() < 0.5 else (h, w, d)

    def place(self, kind: str, x: float, y: float, w: float, d: float, h: float) -> bool:
        """Put a piece with its south-west corner at ``(x, y)`` if the floor there is free and unreserved
        (a low piece, at most :data:`LOW_MAX_M` tall, may stand on the reserved aisles: it is flown over)."""
        sl = self.cv.rect(x, x + w, y, y + d)
        if sl[0].stop <= sl[0].start or sl[1].stop <= sl[1].start:
            return False
        if (h > LOW_MAX_M and self.reserved[sl].any()) or (self.cv.sem[sl] != FLOOR).any():
            return False
        base = self.fpaints[int(self.rng.integers(len(self.fpaints)))]
        if kind in ("box", "pallet", "crate_stack"):
            base = FURNITURE_PAINTS[10] if self.rng.random() < 0.7 else FURNITURE_PAINTS[0]
        rgb = np.clip(base + self.rng.integers(-18, 19, size=3), 0, 255)
        self.cv.put(sl, h, FURNITURE, self._instance(rgb))
        return True

    def furnish(self, room: tuple[float, float, float, float], kinds: tuple[str, ...], n: int) -> None:
        """``n`` tries at pieces of ``kinds`` in a room: 60% against a wall, the rest free-standing."""
        xa, xb, ya, yb = room
        g = self.wall_t / 2 + 0.05
        for _ in range(n):
            kind = kinds[int(self.rng.integers(len(kinds)))]
            h, w, d = self.piece(kind)
            if xb - xa < w + 2 * g + 0.2 or yb - ya < d + 2 * g + 0.2:
                continue
            if self.rng.random() < 0.6:
                side = int(self.rng.integers(4))
                if side < 2:
                    x = float(self.rng.uniform(xa + g, xb - w - g))
                    y = ya + g if side == 0 else yb - d - g
                else:
                    y = float(self.rng.uniform(ya + g, yb - d - g))
                    x = xa + g if side == 2 else xb - w - g
            else:
                x = float(self.rng.uniform(xa + g + 0.3, max(xa + g + 0.3, xb - w - g - 0.3)))
                y = float(self.rng.uniform(ya + g + 0.3, max(ya + g + 0.3, yb - d - g - 0.3)))
            self.place(kind, x, y, w, d, h)

    def finish(self) -> City:
        cv = self.cv
        nodes = np.asarray(self.nodes, dtype=np.float64).reshape(-1, 2)
        if self.rng.random() < 0.5:  # mirror along the diagonal: x <-> y
            cv.h, cv.sem, cv.inst = cv.h.T.copy(), cv.sem.T.copy(), cv.inst.T.copy()
            nodes = nodes[:, ::-1].copy()
        sun = (1, 1, float(np.deg2rad(60.0)))
        return cv.finish(
            self.style, self.seed, INDOOR_NAV_RES, sun, nodes, self.edges, indoor=True, ceiling=self.H
        )


def _reserve_line(cv: Canvas, reserved: np.ndarray, a, b, half: float) -> None:
    """Mark the cells within ``half`` metres of the segment ``a``-``b`` (world x, y)."""
    sl = cv.rect(
        min(a[0], b[0]) - half, max(a[0], b[0]) + half, min(a[1], b[1]) - half, max(a[1], b[1]) + half
    )
    X = cv.xs[sl[1]][None, :]
    Y = cv.ys[sl[0]][:, None]
    d = np.array(b, dtype=float) - np.array(a, dtype=float)
    L2 = max(float(d @ d), 1e-9)
    t = np.clip(((X - a[0]) * d[0] + (Y - a[1]) * d[1]) / L2, 0, 1)
    reserved[sl] |= np.hypot(X - a[0] - t * d[0], Y - a[1] - t * d[1]) < half


def _cuts(rng: np.random.Generator, lo: float, hi: float, width: tuple[float, float]) -> list[float]:
    """Split ``[lo, hi]`` into pieces of about ``width`` metres: the cut positions including both ends."""
    xs = [lo]
    while hi - xs[-1] > 2 * width[0]:
        xs.append(xs[-1] + float(rng.uniform(*width)))
    if hi - xs[-1] < width[0] and len(xs) > 1:
        xs.pop()
    return [*xs, hi]


OFFICE_KINDS = (
    "desk",
    "desk",
    "chair",
    "chair",
    "cabinet",
    "shelf",
    "plant",
    "box",
    "bin",
    "table",
    "partition",
)
APARTMENT_KINDS = (
    "bed",
    "sofa",
    "table",
    "chair",
    "wardrobe",
    "counter",
    "low_table",
    "shelf",
    "box",
    "plant",
)
HALL_KINDS = ("table", "chair", "partition", "low_table", "box", "plant", "counter", "crate_stack", "bin")


def generate_office(style: str, seed: int, size_m: float, res: float) -> City:
    """Offices along corridors: one east-west corridor, often a north-south one crossing it, rooms of
    3-6 m on both sides (two rows where the strip is deep, the far row entered through the near room),
    each with a door; desks, chairs, cabinets, shelves and low bins and boxes."""
    p = Plan(style, seed, size_m, res, (2.6, 3.2))
    rng, S, m = p.rng, p.size, p.m
    cw = float(rng.uniform(1.8, 2.6))
    yc = float(rng.uniform(0.4, 0.6)) * S
    cross = rng.random() < 0.6
    xc = float(rng.uniform(0.35, 0.65)) * S if cross else None
    door_w = float(rng.uniform(1.0, 1.3))
    xspans = [(m, xc - cw / 2), (xc + cw / 2, S - m)] if xc is not None else [(m, S - m)]
    hall_pts: dict[str, list[tuple[float, int]]] = {"h": [], "v": []}
    for x0, x1 in xspans:
        for south in (True, False):
            y_near = yc - cw / 2 if south else yc + cw / 2
            y_far = m if south else S - m
            depth = abs(y_near - y_far)
            y_mid = y_near + (y_far - y_near) * 0.5
            rows = [(y_near, y_far)] if depth < 9 else [(y_near, y_mid), (y_mid, y_far)]
            xs = _cuts(rng, x0, x1, (3.0, 6.0))
            for a, b in zip(xs[:-1], xs[1:]):
                prev: int | None = None
                for ri, (ya, yb) in enumerate(rows):
                    lo, hi = min(ya, yb), max(ya, yb)
                    p.room_walls(a, b, lo, hi)
                    ctr = p.node(0.5 * (a + b), 0.5 * (lo + hi))
                    p.reserve_box(*p.nodes[ctr], 0.7)
                    if b - a < door_w + 0.8:
                        continue
                    tx = float(rng.uniform(a + 0.4 + door_w / 2, b - 0.4 - door_w / 2))
                    p.door(tx, ya, True, door_w)
                    d = p.node(tx, ya)
                    p.enter(ctr, d, True)
                    if ri == 0:
                        hall_pts["h"].append((tx, d))
                    elif prev is not None:
                        p.enter(prev, d, True)
                    prev = ctr
    # the corridors: door points joined through points on the centre line
    pts = sorted(hall_pts["h"])
    xs_line = [m + 1.0, *[x for x, _ in pts], S - m - 1.0] + ([xc] if xc is not None else [])
    centre = {}
    for x in sorted(set(round(v, 6) for v in xs_line)):
        centre[x] = p.node(x, yc)
    ids = [centre[k] for k in sorted(centre)]
    for i, j in zip(ids[:-1], ids[1:]):
        p.link(i, j, 0.6)
    for x, d in pts:
        p.link(d, centre[round(x, 6)])
    if xc is not None:
        c = centre[round(xc, 6)]
        for yend in (m + 1.0, S - m - 1.0):
            p.link(c, p.node(xc, yend), 0.6)
    # rooms: furniture; corridors: a few bins, plants and boxes against their walls
    for xa, xb, ya, yb in p.rooms:
        p.furnish((xa, xb, ya, yb), OFFICE_KINDS, int(rng.integers(4, 12)))
    cor = (m, S - m, yc - cw / 2, yc + cw / 2)
    p.furnish(cor, ("bin", "plant", "box"), int(rng.integers(2, 8)))
    return p.finish()


def generate_apartment(style: str, seed: int, size_m: float, res: float) -> City:
    """Apartments: rooms of 3-9 m from a binary space partition, a door between most neighbours,
    beds, sofas, tables, wardrobes, kitchen counters, low coffee tables and boxes."""
    p = Plan(style, seed, size_m, res, (2.5, 2.9))
    rng, S, m = p.rng, p.size, p.m
    rooms: list[tuple[float, float, float, float]] = []

    def split(xa, xb, ya, yb, depth):
        w, h = xb - xa, yb - ya
        if depth > 5 or max(w, h) < 6 or (max(w, h) < 9 and rng.random() < 0.5):
            rooms.append((xa, xb, ya, yb))
            return
        f = float(rng.uniform(0.35, 0.65))
        if w >= h:
            split(xa, xa + f * w, ya, yb, depth + 1)
            split(xa + f * w, xb, ya, yb, depth + 1)
        else:
            split(xa, xb, ya, ya + f * h, depth + 1)
            split(xa, xb, ya + f * h, yb, depth + 1)

    split(m, S - m, m, S - m, 0)
    for r in rooms:
        p.room_walls(*r)
    ctr = [p.node(0.5 * (r[0] + r[1]), 0.5 * (r[2] + r[3])) for r in rooms]
    for i in ctr:
        p.reserve_box(*p.nodes[i], 0.7)
    door_w = float(rng.uniform(1.0, 1.3))
    for i, a in enumerate(rooms):
        for j in range(i + 1, len(rooms)):
            b = rooms[j]
            for along_x in (True, False):  # shared edge along x (a y-wall) or along y
                if along_x:
                    e = a[3] if abs(a[3] - b[2]) < 1e-6 else (a[2] if abs(a[2] - b[3]) < 1e-6 else None)
                    o0, o1 = max(a[0], b[0]), min(a[1], b[1])
                else:
                    e = a[1] if abs(a[1] - b[0]) < 1e-6 else (a[0] if abs(a[0] - b[1]) < 1e-6 else None)
                    o0, o1 = max(a[2], b[2]), min(a[3], b[3])
                if e is None or o1 - o0 < door_w + 0.8:
                    continue
                t = float(rng.uniform(o0 + 0.4 + door_w / 2, o1 - 0.4 - door_w / 2))
                x, y = (t, e) if along_x else (e, t)
                p.door(x, y, along_x, door_w)
                d = p.node(x, y)
                p.enter(ctr[i], d, along_x)
                p.enter(ctr[j], d, along_x)
    for r in rooms:
        p.furnish(r, APARTMENT_KINDS, int(rng.integers(4, 10)))
    return p.finish()


def generate_hall(style: str, seed: int, size_m: float, res: float) -> City:
    """An open hall with a grid of pillars (0.4-0.8 m, every 4-7 m), exhibition partitions, tables,
    counters, crates and low boxes between them; the graph is the lattice of the pillar bays' centres."""
    p = Plan(style, seed, size_m, res, (3.5, 5.0))
    rng, S, m = p.rng, p.size, p.m
    pitch = float(rng.uniform(4.0, 7.0))
    side = float(rng.uniform(0.4, 0.8))
    n = max(int((S - 2 * m) // pitch), 2)
    off = (S - 2 * m - (n - 1) * pitch) / 2 + m
    px = [off + i * pitch for i in range(n)]
    rgb = p.paint()
    for x in px:
        for y in px:
            p.wall(x - side / 2, x + side / 2, y - side / 2, y + side / 2, rgb)
    bays = [m + 0.9] + [0.5 * (a + b) for a, b in zip(px[:-1], px[1:])] + [S - m - 0.9]
    grid = {(i, j): p.node(x, y) for i, x in enumerate(bays) for j, y in enumerate(bays)}
    for (i, j), k in grid.items():
        for di, dj in ((1, 0), (0, 1)):
            if (i + di, j + dj) in grid:
                p.link(k, grid[(i + di, j + dj)], 0.5)
    for _ in range(int(rng.integers(80, 160))):
        kind = HALL_KINDS[int(rng.integers(len(HALL_KINDS)))]
        h, w, d = p.piece(kind)
        p.place(kind, float(rng.uniform(m, S - m - w)), float(rng.uniform(m, S - m - d)), w, d, h)
    return p.finish()


def generate_warehouse(style: str, seed: int, size_m: float, res: float) -> City:
    """A warehouse: rows of shelving racks (1.8-2.6 m tall, single or back-to-back) along x with aisles
    of 1.6-2.6 m, cross aisles every 6-12 m, pallets, crates and boxes along the racks, an open loading
    area at one end; the graph follows the aisles and the cross aisles."""
    p = Plan(style, seed, size_m, res, (4.5, 7.0))
    rng, S, m = p.rng, p.size, p.m
    aisle = float(rng.uniform(1.6, 2.6))
    rack_h = float(rng.uniform(1.8, 2.6))
    depth = float(rng.uniform(0.8, 1.1)) * (2 if rng.random() < 0.6 else 1)
    load = float(rng.uniform(3.0, 6.0))  # loading area at the west end
    x_lo, x_hi = m + load, S - m - 0.8
    cross = _cuts(rng, x_lo, x_hi, (6.0, 12.0))
    gap = float(rng.uniform(1.8, 2.4))
    rack_paint = FURNITURE_PAINTS[8 if rng.random() < 0.5 else 9]
    y = m + aisle
    aisle_ys = [m + aisle / 2]
    while y + depth + aisle < S - m:
        for a, b in zip(cross[:-1], cross[1:]):
            xa, xb = a + gap / 2, b - gap / 2
            if xb - xa > 1.0:
                sl = p.cv.rect(xa, xb, y, y + depth)
                rgb = np.clip(rack_paint + rng.integers(-15, 16, size=3), 0, 255)
                p.cv.put(sl, rack_h, FURNITURE, p._instance(rgb))
        aisle_ys.append(y + depth + aisle / 2)
        y += depth + aisle
    # graph: aisles (east-west) crossed by the cross aisles (north-south) and the loading area
    xs = [m + load / 2, *[c for c in cross[1:-1]]]
    grid = {(i, j): p.node(x, yy) for i, x in enumerate(xs) for j, yy in enumerate(aisle_ys)}
    for (i, j), k in grid.items():
        if (i + 1, j) in grid:
            p.link(k, grid[(i + 1, j)], min(0.5, aisle / 2 - 0.2))
        if (i, j + 1) in grid:
            p.link(k, grid[(i, j + 1)], 0.5)
    # clutter: pallets and crates against the racks, boxes and a few pallets in the loading area
    for _ in range(int(rng.integers(25, 70))):
        kind = ("pallet", "crate_stack", "box", "bin")[int(rng.integers(4))]
        h, w, d = p.piece(kind)
        x = float(rng.uniform(m, S - m - w))
        yc = aisle_ys[int(rng.integers(len(aisle_ys)))]
        yy = yc + aisle / 2 - d - 0.02 if rng.random() < 0.5 else yc - aisle / 2 + 0.02
        if not p.place(kind, x, yy, w, d, h):
            p.place(kind, float(rng.uniform(m, m + load - w)), float(rng.uniform(m, S - m - d)), w, d, h)
    return p.finish()


LAYOUTS: dict[str, Callable[[str, int, float, float], City]] = {
    "indoor_office": generate_office,
    "indoor_apartment": generate_apartment,
    "indoor_hall": generate_hall,
    "indoor_warehouse": generate_warehouse,
}
"""The layout families by style name (:data:`sim.styles.INDOOR_STYLES` lists them too)."""
