"""``vgf-sim preview``: one PNG with a city's height map, a flight over it and frames rendered along it."""

from __future__ import annotations

import cv2
import numpy as np

from sim.city import City, generate
from sim.flight import sequence
from sim.render import render


def height_map_image(city: City, size: int = 512, vmax: float | None = None) -> np.ndarray:
    """RGB uint8 ``(size, size, 3)`` of the navigation map (north up), turbo colours, 0 m black-blue."""
    hm = city.height_map()
    vmax = float(np.nanmax(hm)) if vmax is None else vmax
    g = np.clip(hm / max(vmax, 1e-6) * 255, 0, 255).astype(np.uint8)
    img = cv2.applyColorMap(g, cv2.COLORMAP_TURBO)[::-1]  # rows grow north: flip to put north up
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)
    return img[..., ::-1].copy()


def preview(style: str, seed: int, out: str, n_frames: int = 4, size_m: float | None = None) -> np.ndarray:
    """Write ``out`` (PNG) and return the RGB image."""
    city = generate(style, seed, size_m=size_m)
    size = 512
    hm_img = height_map_image(city, size)
    fl = sequence(city, seed, T=8)
    W, H = city.size_m
    pts = fl.drone_poses[:, :2]
    px = ((pts[:, 0] - city.origin[0]) / W * size).astype(np.int32)
    py = (size - 1 - (pts[:, 1] - city.origin[1]) / H * size).astype(np.int32)
    bgr = np.ascontiguousarray(hm_img[..., ::-1])
    cv2.polylines(bgr, [np.stack([px, py], 1).reshape(-1, 1, 2)], False, (255, 255, 255), 2)
    cv2.circle(bgr, (int(px[0]), int(py[0])), 5, (0, 0, 255), -1)
    cv2.putText(
        bgr,
        f"{style} seed {seed}  max {city.heights.max():.0f} m",
        (8, 20),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.55,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    idx = np.linspace(0, fl.n_frames - 1, max(n_frames, 1)).astype(int)
    tiles = [render(city, fl.frame_poses[i], width=256, height=256)[0][..., ::-1] for i in idx]
    n_cols = 2
    rows = [
        np.concatenate(
            tiles[i : i + n_cols] + [np.zeros_like(tiles[0])] * (n_cols - len(tiles[i : i + n_cols])), axis=1
        )
        for i in range(0, len(tiles), n_cols)
    ]
    right = np.concatenate(rows, axis=0)
    if right.shape[0] < size:
        right = np.concatenate(
            [right, np.zeros((size - right.shape[0], right.shape[1], 3), np.uint8)], axis=0
        )
    left = bgr
    if left.shape[0] < right.shape[0]:
        left = np.concatenate([left, np.zeros((right.shape[0] - size, size, 3), np.uint8)], axis=0)
    img = np.concatenate([left, right], axis=1)
    cv2.imwrite(out, img)
    return img[..., ::-1]
