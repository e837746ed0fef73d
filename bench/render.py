"""Milliseconds per 224x224 RGB + depth frame of the (numba) renderer, and how much of it is casting.

    python bench/render.py [--quick] [--json PATH] [--style highrise_grid] [--frames 24]

The scene is a default 1 km city (0.5 m render resolution, 2048 x 2048 cells); poses are street
views at 10-30 m with the camera pitched 20-40 degrees down, from ``sim.flight``. The first frame is
rendered once before timing (numba compile or cache load). JSON keys: ``ms_per_frame`` (cast + shade,
what ``sim.render.render`` costs), ``cast_ms_per_frame`` (``sim.render.cast`` alone), ``frames``,
``style``, ``width``, ``height``, ``city_cells``.
"""

from __future__ import annotations

import argparse
import json
import time

from sim import render as R
from sim.city import generate
from sim.flight import sequence

WIDTH = HEIGHT = 224


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer frames (under a minute)")
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--style", default="highrise_grid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=None, help="frames to time (default 24, quick 6)")
    a = ap.parse_args(argv)

    n = a.frames or (6 if a.quick else 24)
    city = generate(a.style, a.seed)
    poses = []
    k = 0
    while len(poses) < n:
        fl = sequence(city, k, T=2, sub=4)
        poses.extend(fl.frame_poses[[0, -1]])
        k += 1
    poses = poses[:n]
    _ = city.shadow_height, city.block_max, city.super_max  # per-city preparation, not per frame
    R.render(city, poses[0], width=WIDTH, height=HEIGHT)  # warm-up (numba compile / cache load)
    t0 = time.perf_counter()
    for T in poses:
        R.render(city, T, width=WIDTH, height=HEIGHT)
    render_ms = (time.perf_counter() - t0) / n * 1000.0
    t0 = time.perf_counter()
    for T in poses:
        R.cast(city, T, None, WIDTH, HEIGHT)
    cast_ms = (time.perf_counter() - t0) / n * 1000.0
    fig = {
        "ms_per_frame": round(render_ms, 2),
        "cast_ms_per_frame": round(cast_ms, 2),
        "frames": n,
        "style": a.style,
        "width": WIDTH,
        "height": HEIGHT,
        "city_cells": list(city.shape),
    }
    print(f"render {WIDTH}x{HEIGHT} RGB+depth, {a.style}, {city.shape[0]}x{city.shape[1]} cells, {n} frames")
    print(f"{'render':10s} {render_ms:10.1f} ms/frame")
    print(f"{'cast only':10s} {cast_ms:10.1f} ms/frame")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(fig, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
