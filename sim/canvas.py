"""The canvas the generators paint a city on: layers under construction, metres in, cells out.

Shared by the outdoor (:mod:`sim.outdoor`) and the indoor (:mod:`sim.indoor`) generators;
:meth:`Canvas.finish` turns it into a :class:`~sim.scene.City`.
"""

from __future__ import annotations

import zlib

import numpy as np

from sim.scene import FACADE_PALETTES, TREE, WATER, City


class Canvas:
    """Layers under construction plus painting helpers (metres in, cells out)."""

    def __init__(self, n_rows: int, n_cols: int, res: float, origin: tuple[float, float]):
        self.res = res
        self.origin = origin
        self.h = np.zeros((n_rows, n_cols), dtype=np.float32)
        self.sem = np.zeros((n_rows, n_cols), dtype=np.uint8)
        self.inst = np.zeros((n_rows, n_cols), dtype=np.int32)
        self.occupied = np.zeros((n_rows, n_cols), dtype=bool)  # roads, water, buildings, reserved
        self.colors: list[np.ndarray] = [np.zeros(3, dtype=np.uint8)]
        self.materials: list[int] = [0]
        self.xs = origin[0] + (np.arange(n_cols) + 0.5) * res
        self.ys = origin[1] + (np.arange(n_rows) + 0.5) * res

    def span(self, a: float, b: float, axis: int) -> slice:
        """Cells whose centre lies in ``[a, b)`` along x (axis 0) or y (axis 1)."""
        o = self.origin[axis]
        n = self.h.shape[1 - axis]
        i0 = int(np.clip(np.ceil((a - o) / self.res - 0.5), 0, n))
        i1 = int(np.clip(np.ceil((b - o) / self.res - 0.5), 0, n))
        return slice(i0, max(i0, i1))

    def rect(self, xa: float, xb: float, ya: float, yb: float) -> tuple[slice, slice]:
        return self.span(ya, yb, 1), self.span(xa, xb, 0)

    def new_building(self, rng: np.random.Generator, mat_p) -> int:
        mat = int(rng.choice(4, p=np.asarray(mat_p) / np.sum(mat_p)))
        pal = FACADE_PALETTES[mat]
        col = pal[rng.integers(len(pal))] + rng.integers(-15, 16, size=3)
        self.colors.append(np.clip(col, 0, 255).astype(np.uint8))
        self.materials.append(mat)
        return len(self.colors) - 1

    def put(
        self,
        sl: tuple[slice, slice],
        height: float,
        sem: int,
        inst: int = 0,
        mask: np.ndarray | None = None,
        occupy: bool = True,
    ) -> None:
        h = self.h[sl]
        if mask is None:
            mask = np.ones(h.shape, dtype=bool)
        self.h[sl] = np.where(mask, height, h)
        self.sem[sl] = np.where(mask, sem, self.sem[sl])
        self.inst[sl] = np.where(mask, inst, self.inst[sl])
        if occupy:
            self.occupied[sl] |= mask

    def tree(self, x: float, y: float, radius: float, height: float, rng: np.random.Generator) -> None:
        sl = self.rect(x - radius, x + radius, y - radius, y + radius)
        if sl[0].stop <= sl[0].start or sl[1].stop <= sl[1].start:
            return
        dx = self.xs[sl[1]][None, :] - x
        dy = self.ys[sl[0]][:, None] - y
        d = np.sqrt(dx * dx + dy * dy) / radius
        inside = d < 1.0
        trunk = height * 0.35
        crown = trunk + (height - trunk) * np.sqrt(np.clip(1.0 - d * d, 0.0, 1.0))
        crown = crown * (0.93 + 0.07 * rng.random(crown.shape))
        cur = self.h[sl]
        free = self.inst[sl] == 0
        m = inside & free & (crown > cur) & (self.sem[sl] != WATER)
        self.h[sl] = np.where(m, crown, cur).astype(np.float32)
        self.sem[sl] = np.where(m, TREE, self.sem[sl])

    def finish(
        self, style: str, seed: int, nav_res: float, sun, nodes, edges, indoor=False, ceiling=None
    ) -> City:
        return City(
            style=style,
            seed=int(seed),
            res=self.res,
            origin=(float(self.origin[0]), float(self.origin[1])),
            heights=np.ascontiguousarray(self.h, dtype=np.float32),
            semantic=self.sem,
            instance=self.inst,
            colors=np.stack(self.colors).astype(np.uint8),
            material=np.array(self.materials, dtype=np.uint8),
            nav_res=nav_res,
            indoor=indoor,
            ceiling=ceiling,
            sun=sun,
            graph_nodes=np.asarray(nodes, dtype=np.float64).reshape(-1, 2),
            graph_edges=np.asarray(edges, dtype=np.int64).reshape(-1, 2),
        )


def rng_for(style: str, seed: int) -> np.random.Generator:
    """The generators' random stream for ``(style, seed)``: crc32 of the name and the seed's 32-bit halves."""
    return np.random.default_rng([zlib.crc32(style.encode()), int(seed) & 0xFFFFFFFF, int(seed) >> 32])
