"""Milliseconds per 224x224 RGB + depth frame, NumPy vs numba casting, on the same scene and poses.

    python bench/render.py [--quick] [--json PATH] [--style highrise_grid] [--frames 20]

The scene is a default 1 km city (0.5 m render resolution, 2048 x 2048 cells); poses are street
views at 10-30 m with the camera pitched 20-40 degrees down, from ``sim.flight``. Both backends share
the NumPy shading, so the difference is the ray casting. JSON keys: ``numpy_ms_per_frame``,
``numba_ms_per_frame``, ``speedup``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer frames (under a minute)")
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--style", default="highrise_grid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=None, help="frames per backend (default 24, quick 6)")
    a = ap.parse_args(argv)

    from sim import render as R
    from sim.city import generate
    from sim.flight import sequence

    n = a.frames or (6 if a.quick else 24)
    city = generate(a.style, a.seed)
    poses = []
    k = 0
    while len(poses) < n:
        fl = sequence(city, k, T=2, sub=4)
        poses.extend(fl.frame_poses[[0, -1]])
        k += 1
    poses = poses[:n]
    _ = city.shadow_height, city.block_max  # per-city preparation, not per frame
    results = {}
    depths = {}
    for backend in ("numpy", "numba") if R.HAVE_NUMBA else ("numpy",):
        R.render(city, poses[0], backend=backend)  # warm-up (numba compile / cache load)
        t0 = time.perf_counter()
        out = [R.render(city, T, backend=backend) for T in poses]
        results[backend] = (time.perf_counter() - t0) / n * 1000.0
        depths[backend] = np.stack([d for _, d in out])
    fig = {
        "numpy_ms_per_frame": round(results["numpy"], 2),
        "numba_ms_per_frame": round(results.get("numba", float("nan")), 2),
        "speedup": round(results["numpy"] / results["numba"], 2) if "numba" in results else None,
        "frames": n,
        "style": a.style,
        "width": 224,
        "height": 224,
        "city_cells": list(city.shape),
    }
    if "numba" in depths:
        a_, b_ = depths["numpy"], depths["numba"]
        fin = np.isfinite(a_)
        fig["same_depth"] = bool(np.array_equal(np.isinf(a_), np.isinf(b_)) and np.allclose(a_[fin], b_[fin]))
    print(f"render 224x224 RGB+depth, {a.style}, {city.shape[0]}x{city.shape[1]} cells, {n} frames")
    print(f"{'backend':10s} {'ms/frame':>10s}")
    for k_, v in results.items():
        print(f"{k_:10s} {v:10.1f}")
    if fig["speedup"]:
        print(f"speedup numba vs numpy: {fig['speedup']:.1f}x  (same depth: {fig.get('same_depth')})")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(fig, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
