"""Pipeline benchmark: every frame measured, with every service as its own process, frames at 10 Hz.

    python bench/loop.py [--quick] [--json PATH] [--plot PNG] [--frames N (240)] [--rate-hz 10]
        [--model PATH] [--slam OPTION ...]

The launcher starts a Zenoh router, SLAM, the mapper (``models/vgfnet_lite.onnx``, or a pass-through
stand-in model when it is missing: then the model's own time is left out) and the planner on a free
localhost port. A simulated drone flies a straight line through a test-style city and publishes one
rendered JPEG frame and one pose every ``1 / rate`` seconds, one map cell (2 m) per frame. The drone
has a goal, so the planner answers every tile.

Provenance ties every output to its frame: SLAM's Keypoints carry the frame's ``seq`` and ``stamp``, the
mapper's tile carries the ``frame_seq`` / ``frame_stamp`` of the moment that made it (an empty tile
when the moment changed no cell), and the planner answers every tile with a Path (a new plan, or
``"unchanged"``) carrying the same. For each frame the bench records the arrival of its keypoints, its
tile and its path, so ``frame -> keypoints``, ``frame -> tile`` and ``frame -> path`` latencies are
measured for every frame that made it through; every other frame is accounted for with a reason:

* ``no_keypoints``: SLAM never answered it (superseded in SLAM's latest-only queue, or rejected);
* ``superseded``: keypoints arrived but the mapper used a newer pair instead (it keeps up with the
  present when it falls behind);
* ``no_path``: a tile came but no Path named the frame.

JSON keys: ``frames``, ``frames_measured``, ``frames_measured_share``, ``accounting`` (reason -> count),
``frame_to_keypoints_{p50,p95,max}_ms``, ``frame_to_tile_{p50,p95,max}_ms``,
``frame_to_path_{p50,p95,max}_ms``, ``stages_p50_ms`` (SLAM, mapper, planner shares from the
differences), ``rate_hz``, ``achieved_rate_hz``, ``model``, the services' own figures and the load.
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

from pipeline import episodes as E  # noqa: E402
from pipeline.demo import stand_in_model  # noqa: E402
from pipeline.drone import LiveDrone, LiveDroneConfig, drone_runtime  # noqa: E402
from proto import Keypoints, decode, keys  # noqa: E402
from services.launcher import Launcher, LauncherConfig  # noqa: E402
from sim import city as simcity  # noqa: E402


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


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


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarize(flog, kp_arrivals: dict[int, float], tiles, paths, first_seq: int) -> dict:
    """Per-frame accounting and latencies (milliseconds) from what the drone saw.

    ``flog``: (seq, stamp, pose) of every frame sent; ``kp_arrivals``: frame seq -> first keypoints
    arrival; ``tiles``: the drone's tile log (arrival, version, stamp, box, frame_seq); ``paths``: its
    path log (arrival, plan_seq, map_version, status, frame_seq, frame_stamp). Frames below
    ``first_seq`` (warm-up) are left out.
    """
    tile_at: dict[int, float] = {}
    for t_arr, _v, _st, _box, fseq in tiles:
        if fseq is not None:
            tile_at.setdefault(fseq, t_arr)
    path_at: dict[int, float] = {}
    for t_arr, _ps, _mv, _status, fseq, _fst in paths:
        if fseq is not None:
            path_at.setdefault(fseq, t_arr)
    lat: dict[str, list[float]] = {"keypoints": [], "tile": [], "path": []}
    accounting = {"measured": 0, "no_keypoints": 0, "superseded": 0, "no_path": 0}
    per_frame = []
    for seq, stamp, _pose in flog:
        if seq < first_seq:
            continue
        row = {"seq": seq}
        for name, table in (("keypoints", kp_arrivals), ("tile", tile_at), ("path", path_at)):
            if seq in table:
                ms = (table[seq] - stamp) * 1e3
                row[f"{name}_ms"] = round(ms, 2)
                lat[name].append(ms)
        if seq in path_at:
            reason = "measured"
        elif seq not in kp_arrivals:
            reason = "no_keypoints"
        elif seq not in tile_at:
            reason = "superseded"
        else:
            reason = "no_path"
        row["outcome"] = reason
        accounting[reason] += 1
        per_frame.append(row)
    n = len(per_frame)
    out: dict = {"frames": n, "frames_measured": accounting["measured"], "accounting": accounting}
    out["frames_measured_share"] = accounting["measured"] / n if n else 0.0
    for name, values in lat.items():
        for q, tag in ((50, "p50"), (95, "p95"), (100, "max")):
            out[f"frame_to_{name}_{tag}_ms"] = _pct(values, q)
    both = [r for r in per_frame if "path_ms" in r and "tile_ms" in r and "keypoints_ms" in r]
    out["stages_p50_ms"] = {
        "frame_to_keypoints (SLAM)": _pct([r["keypoints_ms"] for r in both], 50),
        "keypoints_to_tile (mapper)": _pct([r["tile_ms"] - r["keypoints_ms"] for r in both], 50),
        "tile_to_path (planner)": _pct([r["path_ms"] - r["tile_ms"] for r in both], 50),
    }
    out["per_frame"] = per_frame
    return out


def run(frames: int, rate_hz: float, model: Path | None, log_dir: Path, slam_args: list[str]) -> dict:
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
        slam=list(slam_args),
    )
    with Launcher(cfg) as launcher:
        launcher.start()
        dcfg = LiveDroneConfig(runtime=drone_runtime("d1", endpoint), altitude=20.0, rate_hz=rate_hz)
        with LiveDrone(dcfg, city=city, episode=ep) as drone:
            kp_arrivals: dict[int, float] = {}

            def on_kp(sample) -> None:  # type: ignore[no-untyped-def]
                t = time.time()
                try:
                    kp = decode(sample.payload.to_bytes(), Keypoints)
                except Exception:  # noqa: BLE001 - counted by the services, not the bench
                    return
                kp_arrivals.setdefault(kp.frame_seq, t)

            kp_sub = drone.session.declare_subscriber(keys.keypoints_key("d1"), on_kp)
            if not drone.wait_services():
                raise RuntimeError("services did not subscribe")
            drone.send_prior_and_goal()  # re-sent below until the mapper and the planner confirm them
            deadline = time.monotonic() + 60
            while drone.pending.pending():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"not confirmed after 60 s: {drone.pending.pending()}")
                drone.pending.tick()
                time.sleep(0.05)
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
            kp_sub.undeclare()
            svc = {st.service: st for st in launcher.status(timeout=3.0)}
            out = summarize(
                list(drone.frame_log),
                dict(kp_arrivals),
                list(drone.tile_log),
                list(drone.path_log),
                WARMUP + 1,
            )
    m, p, sl = svc.get("mapper"), svc.get("planner"), svc.get("slam")
    out.update(
        {
            "warmup_frames": WARMUP,
            "rate_hz": rate_hz,
            "achieved_rate_hz": round(achieved, 2),
            "model": "stand-in (pass-through)" if stand_in else str(model),
            "slam_args": list(slam_args),
            "mapper_step_p50_ms": (m.metrics.get("step_ms_p50") if m else None),
            "mapper_model_p50_ms": (m.metrics.get("model_ms_p50") if m else None),
            "mapper_counters": dict(m.counters) if m else {},
            "planner_counters": dict(p.counters) if p else {},
            "slam_counters": dict(sl.counters) if sl else {},
            "slam_core_ms_last": (sl.metrics.get("core_ms") if sl else None),
            "slam_handler_p50_ms": (sl.latency_p50_ms if sl else None),
            "load_avg_1min": os.getloadavg()[0],
            "cpu_count": os.cpu_count(),
        }
    )
    return out


def _ms(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f}"


def plot(res: dict, path: Path) -> None:
    """Per-frame latencies from the camera: keypoints, tile and path, one point per frame."""
    import matplotlib  # deferred: heavy, and only --plot needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after the Agg backend is chosen

    rows = res["per_frame"]
    fig, (ax, ah) = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [3, 1]})
    for name, color in (("keypoints", "tab:blue"), ("tile", "tab:orange"), ("path", "tab:green")):
        pts = [(r["seq"], r[f"{name}_ms"]) for r in rows if f"{name}_ms" in r]
        if pts:
            seq, ms = zip(*pts)
            ax.plot(seq, ms, ".", ms=3, color=color, label=f"frame -> {name}")
            ah.hist(ms, bins=40, histtype="step", color=color, orientation="horizontal")
    lost = [r["seq"] for r in rows if r["outcome"] != "measured"]
    if lost:
        ax.plot(lost, [0] * len(lost), "rx", label=f"not measured ({len(lost)})")
    ax.set_xlabel("frame seq")
    ax.set_ylabel("latency from the frame's capture (ms)")
    ax.legend(loc="upper right", fontsize=8)
    ah.set_xlabel("frames")
    ah.set_ylim(ax.get_ylim())
    fig.suptitle(
        f"{res['frames_measured']} of {res['frames']} frames measured at {res['rate_hz']:g} Hz; "
        f"frame -> path p50 {_ms(res['frame_to_path_p50_ms'])} ms, p95 {_ms(res['frame_to_path_p95_ms'])} ms "
        f"(load average {res['load_avg_1min']:.1f} on {res['cpu_count']} CPUs)",
        fontsize=10,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="100 frames instead of 240")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--model", default=str(ROOT / "models" / "vgfnet_lite.onnx"))
    ap.add_argument("--log-dir", default="runs/bench_loop")
    ap.add_argument("--json", default=None)
    ap.add_argument("--slam", nargs="*", default=[], help="extra options for vgf slam")
    ap.add_argument("--plot", default=None, help="write a PNG of every frame's latencies here")
    args = ap.parse_args(argv)
    frames = args.frames or (100 if args.quick else 240)
    res = run(frames, args.rate_hz, Path(args.model), Path(args.log_dir), args.slam)
    print(
        f"frames {res['frames']} at {res['rate_hz']} Hz (achieved {res['achieved_rate_hz']} Hz), "
        f"after {res['warmup_frames']} warm-up frames; model {res['model']}; "
        f"load average {res['load_avg_1min']:.1f} on {res['cpu_count']} CPUs"
    )
    print(f"{'latency from the frame':<24} {'p50 ms':>8} {'p95 ms':>8} {'max ms':>8} {'frames':>7}")
    for name in ("keypoints", "tile", "path"):
        n = sum(1 for r in res["per_frame"] if f"{name}_ms" in r)
        print(
            f"{'frame -> ' + name:<24} {_ms(res[f'frame_to_{name}_p50_ms']):>8} "
            f"{_ms(res[f'frame_to_{name}_p95_ms']):>8} {_ms(res[f'frame_to_{name}_max_ms']):>8} {n:>7}"
        )
    acc = res["accounting"]
    print(
        f"frames measured end to end: {res['frames_measured']} of {res['frames']} "
        f"({100 * res['frames_measured_share']:.1f}%); the rest: "
        + ", ".join(f"{k} {v}" for k, v in acc.items() if k != "measured")
    )
    print(
        "where the time goes (p50): " + ", ".join(f"{k} {_ms(v)} ms" for k, v in res["stages_p50_ms"].items())
    )
    print(
        f"mapper step p50 {_ms(res['mapper_step_p50_ms'])} ms (model {_ms(res['mapper_model_p50_ms'])} ms); "
        f"SLAM handler p50 {_ms(res['slam_handler_p50_ms'])} ms"
    )
    if args.plot:
        plot(res, Path(args.plot))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
