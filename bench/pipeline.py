"""Pipeline benchmark: frame-to-path latency with every service as its own process, frames at 10 Hz.

    python bench/pipeline.py [--quick] [--json PATH] [--frames N (240)] [--rate-hz 10] [--model PATH]

The launcher starts a Zenoh router, SLAM, the mapper (``models/vgfnet_lite.onnx``, or a pass-through
stand-in model when it is missing: then the model's own time is left out) and the planner on a free
localhost port. A simulated drone flies a straight line through a test-style city and publishes one
rendered JPEG frame and one pose every ``1 / rate`` seconds, moving exactly one map cell (2 m) per
frame, so that the window footprint of every frame, and so the tile the mapper makes from it, is
unique. The drone has a goal; the planner replans on every tile and pose.

For each frame ``f`` that became a tile of version ``v`` (matched by the tile's cells), the latency is
the arrival of the first Path with ``map_version >= v`` minus the frame's capture stamp: camera ->
SLAM keypoints -> mapper pairing and model -> tile -> planner repair -> path, all over Zenoh.
``frames_dropped`` counts the frames that never became a tile (the mapper and SLAM keep only the
newest work when they fall behind).

JSON keys: ``frame_to_path_p50_ms``, ``frame_to_path_p95_ms``, ``frames_dropped``, plus
``frames``, ``frames_matched``, ``rate_hz``, ``achieved_rate_hz``, ``model``, and the services' own
figures (``mapper_frame_to_tile_p50_ms``, ``planner_replan_ms``) from their status queries.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from services.launcher import Launcher, LauncherConfig  # noqa: E402
from services.mapper.window import WindowSpec, window_footprint  # noqa: E402
from sim import city as simcity  # noqa: E402
from sim import episodes as E  # noqa: E402
from sim.drone import LiveDrone, LiveDroneConfig  # noqa: E402


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def footprint_box(shape, origin, res, pose, spec) -> tuple[int, int, int, int] | None:
    rows, cols, _, _ = window_footprint(shape, origin, res, pose[:2], pose[2], spec)
    if rows.size == 0:
        return None
    return (
        int(rows.min()),
        int(cols.min()),
        int(rows.max() - rows.min() + 1),
        int(cols.max() - cols.min() + 1),
    )


def straight_line(ep: E.Episode, n: int) -> np.ndarray:
    """``n`` poses (x, y, yaw) one cell apart along the row through the start, heading east or west."""
    H, W = ep.true_map.shape
    x0 = ep.origin[0]
    c0 = ep.cell(*ep.start)[1]
    east = c0 < W // 2
    room = (W - 12 - c0) if east else (c0 - 12)
    if n > room:
        raise ValueError(f"{n} frames do not fit on the map ({room} cells of room): use fewer")
    cols = c0 + (np.arange(n) if east else -np.arange(n))
    yaw = 0.0 if east else math.pi
    xs = x0 + (cols + 0.5) * ep.res
    return np.stack([xs, np.full(n, ep.start[1]), np.full(n, yaw)], axis=1)


WARMUP = 20
"""Frames published before the measured ones (numba and onnxruntime warm-up, routes, the first plan)."""


def run(frames: int, rate_hz: float, model: Path | None, log_dir: Path) -> dict:
    from sim.demo import stand_in_model

    stand_in = model is None or not model.is_file()
    if stand_in:
        model = stand_in_model(log_dir / "stand_in.onnx")
    city = simcity.generate("downtown_mixed", 9002)
    ep = E.make_episode(city, 1, 20.0, 0.3, dist_m=(300.0, 400.0))
    poses = straight_line(ep, frames + WARMUP)
    endpoint = free_endpoint()
    cfg = LauncherConfig(
        endpoint=endpoint,
        log_dir=str(log_dir),
        mapper=["--model", str(model)],
        planner=["--costmap.flight-altitude", "20"],
    )
    spec = WindowSpec(20, ep.res)
    with Launcher(cfg) as launcher:
        launcher.start()
        dcfg = LiveDroneConfig(drone="d1", connect=endpoint, altitude=20.0, rate_hz=rate_hz)
        with LiveDrone(dcfg, city=city, episode=ep) as drone:
            if not drone.wait_services():
                raise RuntimeError("services did not subscribe")
            # the first plan: re-send the prior and the goal until a path comes back (a put right after the
            # first subscriber matched can miss a second subscriber whose route is not up yet)
            deadline = time.monotonic() + 60
            while not drone.path_log:
                if time.monotonic() > deadline:
                    raise RuntimeError("no path from the planner")
                drone.send_prior_and_goal()
                time.sleep(2.0)
            n_tiles0 = len(drone.tile_log)
            period = 1.0 / rate_hz
            t_start = time.monotonic()
            next_t = t_start
            for seq, (x, y, yaw) in enumerate(poses, start=1):
                drone.body.x, drone.body.y, drone.body.yaw = float(x), float(y), float(yaw)
                drone.publish_frame(seq)
                drone.publish_pose(seq)
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            achieved = (frames + WARMUP) / (time.monotonic() - t_start)
            time.sleep(3.0)  # let the last frames through
            svc = {st.service: st for st in launcher.status(timeout=3.0)}
            tiles = drone.tile_log[n_tiles0:]
            paths = list(drone.path_log)
            flog = list(drone.frame_log)
    # match tiles to frames by footprint
    by_box: dict[tuple, tuple[int, float]] = {}
    for seq, stamp, pose in flog:
        if seq <= WARMUP:
            continue
        box = footprint_box(ep.true_map.shape, ep.origin, ep.res, pose, spec)
        if box is not None:
            by_box.setdefault(box, (seq, stamp))
    lat, matched = [], set()
    for t_arr, version, _stamp, box in tiles:
        hit = by_box.get(tuple(box))
        if hit is None:
            continue
        seq, f_stamp = hit
        matched.add(seq)
        after = [p[0] for p in paths if p[2] >= version and p[0] >= t_arr - 1e-3]
        if after:
            lat.append((min(after) - f_stamp) * 1e3)
    m = svc.get("mapper")
    p = svc.get("planner")
    out = {
        "frame_to_path_p50_ms": float(np.percentile(lat, 50)) if lat else float("nan"),
        "frame_to_path_p95_ms": float(np.percentile(lat, 95)) if lat else float("nan"),
        "frame_to_path_p90_ms": float(np.percentile(lat, 90)) if lat else float("nan"),
        "frame_to_path_max_ms": float(np.max(lat)) if lat else float("nan"),
        "frames_dropped": int(frames - len(matched)),
        "frames": frames,
        "warmup_frames": WARMUP,
        "frames_matched": len(matched),
        "latencies": len(lat),
        "rate_hz": rate_hz,
        "achieved_rate_hz": round(achieved, 2),
        "model": "stand-in (pass-through)" if stand_in else str(model),
        "mapper_frame_to_tile_p50_ms": (m.metrics.get("frame_to_tile_ms_p50") if m else None),
        "mapper_step_p50_ms": (m.metrics.get("step_ms_p50") if m else None),
        "mapper_counters": dict(m.counters) if m else {},
        "planner_replan_ms": (p.metrics.get("d1.replan_ms") if p else None),
        "slam_p50_ms": (svc["slam"].latency_p50_ms if "slam" in svc else None),
        "load_avg_1min": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
    }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="100 frames instead of 240")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--model", default=str(ROOT / "models" / "vgfnet_lite.onnx"))
    ap.add_argument("--log-dir", default="runs/bench_pipeline")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    frames = args.frames or (100 if args.quick else 240)
    res = run(frames, args.rate_hz, Path(args.model), Path(args.log_dir))
    print(
        f"frames {res['frames']} at {res['rate_hz']} Hz (achieved {res['achieved_rate_hz']} Hz), "
        f"after {res['warmup_frames']} warm-up frames; model {res['model']}"
    )
    print(
        f"frame -> path latency: p50 {res['frame_to_path_p50_ms']:.1f} ms, "
        f"p90 {res['frame_to_path_p90_ms']:.1f} ms, p95 {res['frame_to_path_p95_ms']:.1f} ms, "
        f"max {res['frame_to_path_max_ms']:.0f} ms ({res['latencies']} frames measured; "
        f"load average {res['load_avg_1min']:.1f} on {res['cpu_count']} CPUs)"
    )
    print(f"frames dropped (never became a tile): {res['frames_dropped']} of {res['frames']}")
    print(
        f"mapper frame->tile p50 {res['mapper_frame_to_tile_p50_ms']} ms, "
        f"step p50 {res['mapper_step_p50_ms']} ms; planner last replan {res['planner_replan_ms']} ms; "
        f"SLAM handler p50 {res['slam_p50_ms']} ms"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
