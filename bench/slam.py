"""SLAM benchmark: speed of the core and accuracy of its keypoints and of its visual odometry.

Run: ``python bench/slam.py [--quick] [--json PATH]``.

* ``fps_224``, ``fps_640x480``: frames per second of :meth:`SlamCore.process` (mapping mode, poses given),
  one core (``cv2.setNumThreads(1)``), on rendered city flights; rendering is not timed.
* ``kp_err_median_m``, ``kp_err_p90_m``: 3D error of the published keypoints at the default SLAM size
  (``pipeline.annotate.DEFAULT_SLAM_SIZE``) on flights at 10, 20 and 30 m altitude: distance to
  the surface point of the exact 224x224 depth map at the pixel each keypoint reprojects to. The
  same figures at the other size are reported as ``kp_err_*_224`` / ``kp_err_*_640x480``.
* VO mode, measured with ``evo`` (:func:`pipeline.slam_eval.trajectory_metrics`) over all frames, on a
  rendered flight (``_sim``), a rendered flight with a 90 degree turn (``_turn``) and KITTI odometry 06,
  frames 0-50 (``_kitti``): ``vo_ate_rmse_m_<run>`` (APE RMSE of the tracked frames after Umeyama
  Sim(3) alignment, metres), ``vo_ate_rmse_m_<run>_all`` (every frame, an untracked one holding the
  last estimate), ``vo_rpe_trans_m_<run>`` / ``vo_rpe_rot_deg_<run>`` (RPE, 1 frame),
  ``vo_tracked_fraction_<run>``, ``vo_scale_ratio_min/max_<run>`` (estimated over true path length in
  5-step windows, unaligned: a drifting scale or a freezing trajectory shows), ``vo_fps_<run>``; the
  per-frame step ratios are under ``vo.<run>.step_ratio`` in the JSON. The runs ``turn_noba`` and
  ``kitti_noba`` are the same without the bundle adjustment (the baseline, same run):
  ``vo_ba_fps_ratio_<run>`` is the fps with BA over the fps without.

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
from pipeline.slam_eval import (  # noqa: E402
    keypoint_errors,
    load_kitti,
    run_vo_poses,
    summarize,
    trajectory_metrics,
)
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


def turn_flight(
    city,
    n_frames: int,
    turn_deg: float = 90.0,
    step_m: float = 1.0,
    radius_m: float = 20.0,
    pitch_deg: float = 30.0,
):
    """Camera poses of a flight with one turn: a straight leg east, an arc of ``turn_deg`` (radius
    ``radius_m``), a straight leg, ``step_m`` per frame, 5 m above the tallest building it passes (at
    least 20 m), from the middle of the city."""
    hm, res = simflight.free_space_max(city, 2.0)
    W, H = city.size_m
    x0, y0 = city.origin[0] + W / 2 - 40.0, city.origin[1] + H / 2 - 30.0
    arc = np.radians(turn_deg) * radius_m
    straight = max(n_frames * step_m - arc, 0.0) / 2
    s = np.arange(n_frames) * step_m
    pts, yaws = [], []
    for d in s:
        if d < straight:
            x, y, a = x0 + d, y0, 0.0
        elif d < straight + arc:
            a = (d - straight) / radius_m
            x, y = x0 + straight + radius_m * np.sin(a), y0 + radius_m * (1 - np.cos(a))
        else:
            a = np.radians(turn_deg)
            e = d - straight - arc
            x = x0 + straight + radius_m * np.sin(a) + e * np.cos(a)
            y = y0 + radius_m * (1 - np.cos(a)) + e * np.sin(a)
        pts.append((x, y))
        yaws.append(a)
    pts = np.array(pts)
    c = np.clip(((pts[:, 0] - city.origin[0]) / res).astype(int), 0, hm.shape[1] - 1)
    r = np.clip(((pts[:, 1] - city.origin[1]) / res).astype(int), 0, hm.shape[0] - 1)
    alt = max(20.0, float(hm[r, c].max()) + 5.0)
    return [render.camera_pose(x, y, alt, a, np.radians(pitch_deg)) for (x, y), a in zip(pts, yaws)], alt


def _vo(images, intr, poses, cfg, align: str):
    t0 = time.perf_counter()
    est, gt, core = run_vo_poses(images, intr, poses, cfg)
    fps = len(images) / (time.perf_counter() - t0)
    return trajectory_metrics(est, gt, align) | {"fps": fps, "counters": dict(core.counters)}


def bench_vo_sim(n_frames: int, size=DEFAULT_SLAM_SIZE):
    city = simcity.generate("sprawl_blocks", 2)
    fl = simflight.fly(city, 7, n_frames, altitude=20.0, pitch_deg=30.0)
    w, h = size
    intr = render.camera_intrinsics(w, h)
    images = [render.render(city, p, intr, w, h)[0] for p in fl.frame_poses]
    m = _vo(images, intr, fl.frame_poses, TrackerConfig(mode="vo", n_features=1500), "sim3")
    m["path_m"] = float(np.linalg.norm(fl.frame_poses[-1][:3, 3] - fl.frame_poses[0][:3, 3]))
    return m


def bench_vo_turn(n_frames: int, size=DEFAULT_SLAM_SIZE, ba: bool = True):
    """VO on a rendered flight with a 90 degree turn: does the scale hold through it?"""
    city = simcity.generate("sprawl_blocks", 2)
    poses, alt = turn_flight(city, n_frames)
    w, h = size
    intr = render.camera_intrinsics(w, h)
    images = [render.render(city, p, intr, w, h)[0] for p in poses]
    m = _vo(images, intr, poses, TrackerConfig(mode="vo", n_features=1500, ba=ba), "sim3")
    m["altitude_m"] = alt
    return m


def bench_vo_kitti(max_frames: int | None, ba: bool = True):
    images, intr, poses = load_kitti(KITTI, max_frames)
    cfg = TrackerConfig(mode="vo", n_features=2000, world_up="-y", ba=ba)
    return _vo(images, intr, poses, cfg, "sim3")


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
    vo_runs = {
        "sim": bench_vo_sim(32 if args.quick else 64),
        "turn": bench_vo_turn(40 if args.quick else 90),
        "kitti": bench_vo_kitti(25 if args.quick else None),
        # The baseline of the bundle adjustment, in the same run: VO with ba=False.
        "turn_noba": bench_vo_turn(40 if args.quick else 90, ba=False),
        "kitti_noba": bench_vo_kitti(25 if args.quick else None, ba=False),
    }
    res["vo_ba_fps_ratio_kitti"] = vo_runs["kitti"]["fps"] / vo_runs["kitti_noba"]["fps"]
    res["vo_ba_fps_ratio_turn"] = vo_runs["turn"]["fps"] / vo_runs["turn_noba"]["fps"]
    for tag, m in vo_runs.items():
        res[f"vo_ate_rmse_m_{tag}"] = m["ate_rmse_m"]
        res[f"vo_ate_rmse_m_{tag}_all"] = m["ate_rmse_m_all"]
        res[f"vo_rpe_trans_m_{tag}"] = m["rpe_trans_m"]
        res[f"vo_rpe_rot_deg_{tag}"] = m["rpe_rot_deg"]
        res[f"vo_tracked_fraction_{tag}"] = m["tracked_fraction"]
        res[f"vo_scale_ratio_min_{tag}"] = m["scale_ratio_min"]
        res[f"vo_scale_ratio_max_{tag}"] = m["scale_ratio_max"]
        res[f"vo_fps_{tag}"] = m["fps"]
    res["vo"] = vo_runs
    res["config"] = {
        "quick": bool(args.quick),
        "frames_per_flight": n_frames,
        "altitudes_m": list(ALTITUDES),
        "default_slam_size": list(DEFAULT_SLAM_SIZE),
        "vo_alignment": "sim3 (Umeyama with scale, evo); step and scale ratios unaligned",
    }

    print("SLAM keypoint error vs exact depth (metres)")
    print(f"{'size':>9} {'altitude':>8} {'median':>8} {'p90':>8} {'n':>6}")
    for r in rows:
        print(f"{r[0]:>9} {r[1]:>8} {r[2]:8.3f} {r[3]:8.3f} {r[4]:6d}")
    print()
    for k in ("fps_224", "fps_640x480", "kp_err_median_m", "kp_err_p90_m"):
        print(f"{k:>22}: {res[k]:.3f}")
    print()
    print("VO (evo; ATE/RPE after Umeyama Sim(3) alignment; untracked frames are failures)")
    print(
        f"{'run':>10} {'frames':>6} {'tracked':>7} {'ATE m':>7} {'ATE all':>7} {'RPE m':>6} {'RPE deg':>7} "
        f"{'scale min':>9} {'max':>5} {'last':>5} {'fps':>5}"
    )
    for tag, m in vo_runs.items():
        print(
            f"{tag:>10} {m['frames']:6d} {m['tracked_fraction']:7.0%} {m['ate_rmse_m']:7.3f} "
            f"{m['ate_rmse_m_all']:7.3f} {m['rpe_trans_m']:6.3f} {m['rpe_rot_deg']:7.3f} "
            f"{m['scale_ratio_min']:9.2f} {m['scale_ratio_max']:5.2f} {m['scale_ratio_last']:5.2f} "
            f"{m['fps']:5.1f}"
        )
    print("  (scale: estimated / true path length over 5-step windows, no alignment; *_noba: without BA)")
    print(
        f"  fps with BA / without: KITTI {res['vo_ba_fps_ratio_kitti']:.2f}, "
        f"turn {res['vo_ba_fps_ratio_turn']:.2f}"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
