"""Mapper benchmark: one mapping moment with onnxruntime against torch, window I/O, frame-to-tile (issue 7).

    python bench/mapper.py [--quick] [--json PATH] [--threads 2] [--steps N]

* ``ort_lite_p50_ms`` / ``torch_lite_p50_ms``: the whole mapping moment (:meth:`Fuser.step`: window cut
  and model inputs, the model including the VG representation and the DAM, blending write-back under
  the view mask, free-space carving) on a
  256 x 256 map at 2 m, the drone moving, 50 keypoints, for the ``lite`` config with onnxruntime and with
  the torch fallback; ``ort_speedup_vs_torch`` = torch / onnxruntime, measured in the same run.
* ``ort_paper_p50_ms``: the same with the ``paper`` config (ResNet-18) on onnxruntime
  (``torch_paper_p50_ms`` too, without ``--quick``).
* ``window_io_ms``: the moment without the model (cut, keypoint projection, image resize, write-back,
  view mask and carving).
* ``frame_to_tile_p50_ms``: a real ``vgf-mapper`` process (lite, onnxruntime) and this process over
  Zenoh (a direct TCP link on loopback): from putting a Frame whose Keypoints are already there to
  receiving the HeightMapTile, one pair at a time.

The ONNX files: ``models/vgfnet_lite.onnx`` when shipped (its ``.json`` sidecar gives the config),
otherwise the config is exported here with random weights into a temporary folder (timing does not
depend on the weights). Medians in milliseconds; both engines use ``--threads`` compute threads.
``*_cpu_p50_ms`` is the process CPU time of a moment (all threads together): on a shared, loaded machine
the wall-clock figures inflate while the CPU time stays what the moment costs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere: python bench/mapper.py
    sys.path.insert(0, str(REPO))

from common.window import WindowSpec  # noqa: E402
from proto import Frame, HeightMap, HeightMapTile, Intrinsics, Keypoints, decode, encode, encode_image, keys  # noqa: E402
from services.mapper.backends import Backend, OrtBackend, TorchBackend  # noqa: E402
from services.mapper.fusion import Fuser, FusionParams  # noqa: E402
from services.mapper.gridmap import GridMap  # noqa: E402
from services.mapper.model_config import ModelConfig, make_config  # noqa: E402
from services.mapper.raycast import CameraView  # noqa: E402
from sim.render import camera_intrinsics, camera_pose  # noqa: E402

SHIPPED_LITE = REPO / "models" / "vgfnet_lite.onnx"
MAP_CELLS = 256
RES = 2.0


class NoModel(Backend):
    """Returns the input window: what is left is the window I/O."""

    kind = "none"

    def __init__(self, n: int, w: int) -> None:
        self.n_keypoints, self.window = n, w

    def _run(self, inputs):
        hm = inputs["height_map"]
        return {"height_out": hm, "height_coarse": hm, "offset_out": inputs["offset_in"]}


def model_for(size: str, tmp: Path):
    """(torch module, onnx path, where the onnx came from) for a size config."""
    import torch  # deferred: torch is the optional train extra (ONNX-only benches run without it)

    from pipeline.export import export_onnx  # deferred: imports torch
    from services.mapper.model import build_model  # deferred: imports torch

    cfg = make_config(size)
    if size == "lite" and SHIPPED_LITE.is_file():
        side = SHIPPED_LITE.with_suffix(".onnx.json")
        side = side if side.is_file() else SHIPPED_LITE.with_suffix(".json")
        if side.is_file():
            meta = json.loads(side.read_text())
            if isinstance(meta.get("config"), dict):
                cfg = ModelConfig.from_dict(meta["config"])
        torch.manual_seed(0)
        return build_model(cfg).eval(), SHIPPED_LITE, "shipped"
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    path = export_onnx(model, tmp / f"{size}.onnx")
    return model, path, "exported here (random weights)"


def scene(seed: int = 0):
    """A prior map, an image and a flight of poses with keypoints ahead of the drone."""
    rng = np.random.default_rng(seed)
    heights = np.zeros((MAP_CELLS, MAP_CELLS), np.float32)
    for _ in range(300):
        r, c = rng.integers(0, MAP_CELLS, 2)
        heights[r : r + rng.integers(3, 12), c : c + rng.integers(3, 12)] = rng.uniform(5, 60)
    heights[rng.uniform(size=heights.shape) < 0.2] = np.nan
    image = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    return GridMap.from_prior(heights, (0.0, 0.0), RES), image, rng


def flight(rng, steps: int):
    """Poses along a gentle curve through the middle of the map and 80 keypoints ahead at each."""
    out = []
    for s in range(steps):
        yaw = 0.3 * np.sin(s / 7.0)
        x, y = 100.0 + 2.0 * s % 300, 256.0 + 20 * np.sin(s / 11.0)
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        d = rng.uniform(2, 40, 80)
        side = rng.uniform(-20, 20, 80)
        pts = np.c_[x + d * fwd[0] + side * fwd[1], y + d * fwd[1] - side * fwd[0], rng.uniform(0, 40, 80)]
        out.append(((x, y, yaw), pts, rng.uniform(0.05, 1.0, 80)))
    return out


INTR = tuple(float(v) for v in camera_intrinsics(224, 224))
"""The simulator's camera (90 degree field of view) at 20 m, 30 degrees down: view mask and carving."""


def time_steps(backend: Backend, steps: int, warmup: int = 3) -> dict[str, float]:
    """Median of whole mapping moments (and of their parts), milliseconds."""
    gmap, image, rng = scene()
    n = backend.n_keypoints or 50
    w = backend.window or 20
    fuser = Fuser(gmap, FusionParams(window=WindowSpec(w, RES)), n)
    poses = flight(rng, steps + warmup)
    total, cpu, model, io = [], [], [], []
    for k, (pose, pts, sig) in enumerate(poses):
        c = time.process_time()
        t = time.perf_counter()
        view = CameraView(camera_pose(pose[0], pose[1], 20.0, pose[2], np.deg2rad(30.0)), INTR, 224, 224)
        r = fuser.step(backend, pose, image, pts, sig, view=view)
        dt = (time.perf_counter() - t) * 1e3
        dc = (time.process_time() - c) * 1e3
        if k >= warmup:
            total.append(dt)
            cpu.append(dc)
            model.append(r.model_ms)
            io.append(r.prepare_ms + r.write_ms)
    return {
        "p50_ms": float(np.median(total)),
        "p90_ms": float(np.percentile(total, 90)),
        "cpu_p50_ms": float(np.median(cpu)),
        "model_p50_ms": float(np.median(model)),
        "io_p50_ms": float(np.median(io)),
        "n": len(total),
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def frame_to_tile(onnx: Path, n_frames: int, threads: int) -> dict[str, float]:
    """Frame put -> tile received through a real mapper process (see the module docstring)."""
    port = _free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("connect/endpoints", "[]")
    session = zenoh.open(conf)
    got: dict[int, float] = {}
    cond = threading.Condition()

    def on_tile(sample) -> None:
        t = time.perf_counter()
        msg = decode(sample.payload.to_bytes(), HeightMapTile)
        with cond:  # the prior's whole-map tile is frame 0; a moment's tile names its frame
            got[msg.frame_seq if msg.frame_seq is not None else 0] = t
            cond.notify_all()

    sub = session.declare_subscriber(keys.update_key("bench"), on_tile)
    state = Path(tempfile.mkdtemp(prefix="vgf-mapper-bench-"))
    cmd = [
        sys.executable, "-m", "services.mapper", "--model", str(onnx), "--threads", str(threads),
        "--state-dir", str(state), "--save-interval-s", "30", "--runtime.mode", "peer",
        "--runtime.connect", f"tcp/127.0.0.1:{port}", "--runtime.listen", "tcp/127.0.0.1:0",
        "--runtime.log-level", "WARNING",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    env.pop("ZENOH_CONFIG", None)
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lat: list[float] = []
    try:
        while True:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError("mapper exited before it was ready")
            if line.startswith("ready "):
                break
        threading.Thread(target=proc.stdout.read, daemon=True).start()
        pub = session.declare_publisher(keys.prior_key("bench"))
        deadline = time.monotonic() + 30
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise RuntimeError("mapper never subscribed")
            time.sleep(0.02)
        gmap, image, rng = scene(1)
        prior = HeightMap(
            drone_id="bench", version=0, x0=0.0, y0=0.0, res=RES, heights=gmap.heights,
            confidence=np.isfinite(gmap.heights).astype(np.float32),
        )  # fmt: skip
        pub.put(encode(prior))
        with cond:
            cond.wait_for(lambda: 0 in got, timeout=30)
        img = encode_image(image)
        intr = Intrinsics(fx=112.0, fy=112.0, cx=112.0, cy=112.0)
        for s, (pose, pts, sig) in enumerate(flight(rng, n_frames + 3), start=1):
            stamp = time.time()  # the frame's capture time, carried by its keypoints (pairing checks it)
            x, y, yaw = pose
            T = np.eye(4)
            T[:3, :3] = [[np.sin(yaw), 0, np.cos(yaw)], [-np.cos(yaw), 0, np.sin(yaw)], [0, -1, 0]]
            T[:3, 3] = [x, y, 30.0]
            kp = Keypoints(
                drone_id="bench", frame_seq=s, points=pts.astype(np.float32), track_ids=np.arange(len(pts)),
                obs_counts=np.ones(len(pts), np.int32), sigma=sig.astype(np.float32), stamp=stamp,
            )  # fmt: skip
            fr = Frame(
                drone_id="bench", seq=s, image=img, intrinsics=intr, world_T_camera=T,
                drone_pose=np.array([x, y, 30.0, yaw]), stamp=stamp,
            )  # fmt: skip
            session.put(keys.keypoints_key("bench"), encode(kp))
            time.sleep(0.005)  # the keypoints are there before the frame
            data = encode(fr)
            t0 = time.perf_counter()
            session.put(keys.frame_key("bench"), data)
            with cond:
                if not cond.wait_for(lambda s=s: s in got, timeout=30):
                    raise RuntimeError(f"no tile for frame {s}")
                t1 = got[s]
            if s > 3:
                lat.append((t1 - t0) * 1e3)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        sub.undeclare()
        session.close()
    return {"p50_ms": float(np.median(lat)), "p90_ms": float(np.percentile(lat, 90)), "n": len(lat)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps (under a minute)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    parser.add_argument("--threads", type=int, default=2, help="compute threads of both engines (default 2)")
    parser.add_argument(
        "--steps", type=int, default=None, help="timed moments per figure (default 60, quick 20)"
    )
    args = parser.parse_args(argv)

    import torch  # deferred: torch is the optional train extra

    torch.set_num_threads(args.threads)
    steps = args.steps or (20 if args.quick else 60)
    paper_steps = max(5, steps // 4)
    res: dict[str, object] = {}
    rows = []
    with tempfile.TemporaryDirectory(prefix="vgf-mapper-bench-") as td:
        tmp = Path(td)
        lite_model, lite_onnx, lite_src = model_for("lite", tmp)
        ort_lite = time_steps(OrtBackend(lite_onnx, threads=args.threads), steps)
        torch_lite = time_steps(TorchBackend(lite_model), max(5, steps // 2))
        io = time_steps(NoModel(lite_model.cfg.n_keypoints, lite_model.cfg.window), steps * 5)
        rows += [
            ("lite", "onnxruntime", ort_lite),
            ("lite", "torch", torch_lite),
            ("-", "no model (I/O)", io),
        ]
        paper_model, paper_onnx, _ = model_for("paper", tmp)
        ort_paper = time_steps(OrtBackend(paper_onnx, threads=args.threads), paper_steps, warmup=2)
        rows.append(("paper", "onnxruntime", ort_paper))
        if not args.quick:
            torch_paper = time_steps(TorchBackend(paper_model), paper_steps, warmup=2)
            rows.append(("paper", "torch", torch_paper))
            res["torch_paper_p50_ms"] = round(torch_paper["p50_ms"], 3)
        f2t = frame_to_tile(lite_onnx, 15 if args.quick else 50, args.threads)

    res.update(
        {
            "ort_lite_p50_ms": round(ort_lite["p50_ms"], 3),
            "torch_lite_p50_ms": round(torch_lite["p50_ms"], 3),
            "ort_speedup_vs_torch": round(torch_lite["p50_ms"] / ort_lite["p50_ms"], 3),
            "ort_paper_p50_ms": round(ort_paper["p50_ms"], 3),
            "window_io_ms": round(io["p50_ms"], 4),
            "frame_to_tile_p50_ms": round(f2t["p50_ms"], 3),
            "frame_to_tile_p90_ms": round(f2t["p90_ms"], 3),
            "ort_lite_model_p50_ms": round(ort_lite["model_p50_ms"], 3),
            "ort_lite_cpu_p50_ms": round(ort_lite["cpu_p50_ms"], 3),
            "torch_lite_cpu_p50_ms": round(torch_lite["cpu_p50_ms"], 3),
            "ort_paper_cpu_p50_ms": round(ort_paper["cpu_p50_ms"], 3),
            "ort_paper_model_p50_ms": round(ort_paper["model_p50_ms"], 3),
            "threads": args.threads,
            "quick": args.quick,
            "lite_onnx": lite_src,
            "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
            "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        }
    )
    print(f"mapper bench, {args.threads} thread(s), lite ONNX {lite_src}")
    head = f"{'config':<7} {'engine':<16} {'step p50':>9} {'p90':>8} {'CPU p50':>8} {'model p50':>10}"
    print(f"{head} {'I/O p50':>8} {'n':>4}")
    for size, engine, r in rows:
        print(
            f"{size:<7} {engine:<16} {r['p50_ms']:9.2f} {r['p90_ms']:8.2f} {r['cpu_p50_ms']:8.2f} "
            f"{r['model_p50_ms']:10.2f} {r['io_p50_ms']:8.3f} {r['n']:4d}"
        )
    print(f"onnxruntime speed-up over torch (lite): {res['ort_speedup_vs_torch']:.2f}x")
    print(f"frame -> tile over Zenoh: p50 {f2t['p50_ms']:.2f} ms, p90 {f2t['p90_ms']:.2f} ms (n={f2t['n']})")
    targets = [
        ("ort_lite_p50_ms", "<=", 10.0),
        ("ort_paper_p50_ms", "<=", 100.0),
        ("ort_speedup_vs_torch", ">=", 2.0),
        ("frame_to_tile_p50_ms", "<=", 30.0),
    ]
    for key, op, target in targets:
        v = float(res[key])  # type: ignore[arg-type]
        ok = v <= target if op == "<=" else v >= target
        print(f"  {key:<22} {v:9.3f}  target {op} {target:g}  {'met' if ok else 'MISSED'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
