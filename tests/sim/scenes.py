"""Synthetic scenes with known answers for the episode and drone tests."""

from __future__ import annotations

import numpy as np

from sim import city as simcity


def box_city(size_x: float, size_y: float, boxes, res: float = 0.5, nav_res: float = 2.0) -> simcity.City:
    """Flat ground with axis-aligned box buildings ``(x0, x1, y0, y1, height)`` (metres)."""
    H, W = int(round(size_y / res)), int(round(size_x / res))
    heights = np.zeros((H, W), np.float32)
    semantic = np.full((H, W), simcity.GROUND, np.uint8)
    instance = np.zeros((H, W), np.int32)
    for k, (x0, x1, y0, y1, h) in enumerate(boxes, start=1):
        sl = (slice(int(y0 / res), int(y1 / res)), slice(int(x0 / res), int(x1 / res)))
        heights[sl] = h
        semantic[sl] = simcity.BUILDING
        instance[sl] = k
    n = len(boxes) + 1
    colors = np.full((n, 3), 180, np.uint8)
    material = np.zeros(n, np.uint8)
    return simcity.City(
        style="test",
        seed=0,
        res=res,
        origin=(0.0, 0.0),
        heights=heights,
        semantic=semantic,
        instance=instance,
        colors=colors,
        material=material,
        nav_res=nav_res,
    )
