"""SLAM benchmark: speed of the core and accuracy of its keypoints and of its visual odometry.

Run: ``python bench/slam.py [--quick] [--json PATH]``.

* ``fps_224``, ``fps_640x480``: frames per second of :meth:`SlamCore.process` (mapping mode, poses given),
  one core (``cv2.setNumThreads(1)``), on rendered city flights; rendering is not timed.
* ``kp_err_median_m``, ``kp_err_p90_m``: 3D error of the published keypoints at the default SLAM size
  (``pipeline.annotate.DEFAULT_SLAM_SIZE``) on flights at 10, 20 and 30 m altitude: distance to
  the surface point of the exact 224x224 depth map at the pixel each keypoint reprojects to. The
  same figures at the other size are reported as ``kp_err_*_224`` / ``kp_err_*_640x480``.
* ``vo_ate_rmse_m_sim``: VO mode on a rendered flight, ATE after Umeyama Sim(3) alignment (metres).
* ``vo_ate_rmse_m_kitti``: the same on KITTI odometry 06, frames 0-50 (left camera).

In VO mode the true poses are handed over only as a GPS would: to anchor the first frame and scale
the initial baseline; every later pose is estimated.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from pipeline.annotate import DEFAULT_SLAM_SIZE  # noqa: E402
from pipeline.slam_eval import keypoint_errors, load_kitti, run_vo, summarize  # noqa: E402
from services.slam import geometry as geo  # noqa: E402
from services.slam.config import TrackerConfig  # noqa: E402
from services.slam.core import SlamCore  # noqa: E402
from sim import city as simcity  # noqa: E402
from sim import flight as simflight  # noqa: E402
from sim import render  # noqa: E402

KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "kitti_06_frames_000_050"
SIZES = ((224, 224), (640, 480))
ALTITUDES = (10.0, 20.0, 30.0)
WARMUP = 4


def _flights(n_frames: int, seeds=(1,), style: str = "sprawl_blocks"):
    out = []
    for seed in seeds:
        city = simcity.generate(style, seed)
        for i, alt in enumerate(ALTITUDES):
            fl = simflight.fly(city, seed * 10 + i, n_frames, altitude=alt, pitch_deg=30.0)
            out.append((city, alt, fl))
    return out


def bench_keypoints(flights, size, hfov: float = 90.0):
    """Core fps and keypoint errors (vs the 224x224 depth) for one SLAM size."""
    w, h = size
    intr = render.camera_intrinsics(w, h, hfov)
    intr_t = render.camera_intrinsics(224, 224, hfov)
    spent, frames, errs, per_alt = 0.0, 0, [], {}
    for city, alt, fl in flights:
        core = SlamCore(TrackerConfig(n_features=1000 if w <= 320 else 1500))
        e_alt = []
        for f, pose in enumerate(fl.frame_poses):
            rgb, depth = render.render(city, pose, intr, w, h)
            t0 = time.perf_counter()
            out = core.process(rgb, intr, pose, tuple(fl.drone_poses[f]))
            spent += time.perf_counter() - t0
            frames += 1
            if f < WARMUP:
                continue
            if size != (224, 224):
                _, depth = render.render(city, pose, intr_t, 224, 224)
            e_alt.append(keypoint_errors(out, depth, intr_t, pose))
        e_alt = np.concatenate(e_alt) if e_alt else np.zeros(0)
        per_alt[alt] = summarize(e_alt)
        errs.append(e_alt)
    return frames / spent, summarize(np.concatenate(errs)), per_alt


def bench_vo_sim(n_frames: int, size=DEFAULT_SLAM_SIZE):
    city = simcity.generate("sprawl_blocks", 2)
    fl = simflight.fly(city, 7, n_frames, altitude=20.0, pitch_deg=30.0)
    w, h = size
    intr = render.camera_intrinsics(w, h)
    images = [render.render(city, p, intr, w, h)[0] for p in fl.frame_poses]
    est, gt, ids = run_vo(images, intr, fl.frame_poses, TrackerConfig(mode="vo", n_features=1500))
    return (
        geo.ate_rmse(est, gt),
        len(ids),
        n_frames,
        float(np.linalg.norm(gt[-1] - gt[0])) if len(gt) else 0.0,
    )


def bench_vo_kitti(max_frames: int | None):
    images, intr, poses = load_kitti(KITTI, max_frames)
    t0 = time.perf_counter()
    est, gt, ids = run_vo(images, intr, poses, TrackerConfig(mode="vo", n_features=2000, world_up="-y"))
    dt = time.perf_counter() - t0
    return geo.ate_rmse(est, gt), len(ids), len(images), len(images) / dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (under a minute)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    n_frames = 14 if args.quick else 40
    flights = _flights(n_frames)
    res: dict = {}
    rows = []
    for size in SIZES:
        tag = f"{size[0]}x{size[1]}"
        fps, s, per_alt = bench_keypoints(flights, size)
        key = "fps_224" if size == (224, 224) else f"fps_{tag}"
        res[key] = fps
        sfx = "224" if size == (224, 224) else tag
        res[f"kp_err_median_m_{sfx}"] = s["median"]
        res[f"kp_err_p90_m_{sfx}"] = s["p90"]
        for alt, sa in per_alt.items():
            rows.append((tag, f"{alt:.0f} m", sa["median"], sa["p90"], sa["n"]))
        rows.append((tag, "all", s["median"], s["p90"], s["n"]))
        if size == tuple(DEFAULT_SLAM_SIZE):
            res["kp_err_median_m"], res["kp_err_p90_m"] = s["median"], s["p90"]
    ate_sim, n_ok, n_all, path_len = bench_vo_sim(32 if args.quick else 64)
    res["vo_ate_rmse_m_sim"] = ate_sim
    ate_k, nk_ok, nk_all, fps_k = bench_vo_kitti(25 if args.quick else None)
    res["vo_ate_rmse_m_kitti"] = ate_k
    res["config"] = {
        "quick": bool(args.quick),
        "frames_per_flight": n_frames,
        "altitudes_m": list(ALTITUDES),
        "default_slam_size": list(DEFAULT_SLAM_SIZE),
        "vo_sim_frames": n_all,
        "vo_sim_tracked": n_ok,
        "vo_sim_path_m": path_len,
        "kitti_frames": nk_all,
        "kitti_tracked": nk_ok,
        "kitti_vo_fps": fps_k,
    }

    print("SLAM keypoint error vs exact depth (metres)")
    print(f"{'size':>9} {'altitude':>8} {'median':>8} {'p90':>8} {'n':>6}")
    for r in rows:
        print(f"{r[0]:>9} {r[1]:>8} {r[2]:8.3f} {r[3]:8.3f} {r[4]:6d}")
    print()
    for k in (
        "fps_224",
        "fps_640x480",
        "kp_err_median_m",
        "kp_err_p90_m",
        "vo_ate_rmse_m_sim",
        "vo_ate_rmse_m_kitti",
    ):
        print(f"{k:>22}: {res[k]:.3f}")
    print(
        f"{'':>22}  (VO sim: {n_ok}/{n_all} frames tracked over {path_len:.0f} m; "
        f"KITTI: {nk_ok}/{nk_all} frames at {fps_k:.1f} fps)"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
