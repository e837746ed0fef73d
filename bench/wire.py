"""Wire benchmark: encode / decode cost of a 224 x 224 RGB Frame and its round trip over Zenoh.

    python bench/wire.py [--quick] [--json PATH]

Figures (JSON keys): ``encode_us``, ``decode_us`` (validated proto codec, rgb8 Frame, no depth),
``frame_rtt_p50_ms``, ``frame_rtt_p95_ms`` (encode -> put -> echo process -> put back -> receive ->
decode, two processes peer to peer over TCP loopback, through the service runtime on both sides).
Baseline in the same run: bare ``msgpack.packb`` / ``unpackb`` of the same wire map (no validation,
no numpy), reported with the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # allow `python bench/wire.py` from a checkout without installing
    sys.path.insert(0, str(ROOT))

from proto import Frame, Intrinsics, decode, encode, encode_image  # noqa: E402
from services.runtime import RuntimeConfig, Service  # noqa: E402

DRONE = "bench"
IN_KEY = f"vgf/{DRONE}/camera/frame"
OUT_KEY = f"vgf/{DRONE}/bench/echo"


def make_frame(seq: int = 0, depth: bool = False) -> Frame:
    rng = np.random.default_rng(seq)
    rgb = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
    T = np.eye(4)
    T[:3, 3] = (10.0, 20.0, 30.0)
    return Frame(
        drone_id=DRONE,
        seq=seq,
        stamp=time.time(),
        image=encode_image(rgb, "rgb8"),
        intrinsics=Intrinsics(fx=200.0, fy=200.0, cx=112.0, cy=112.0),
        world_T_camera=T,
        depth=rng.uniform(1, 100, (224, 224)).astype(np.float32) if depth else None,
    )


def per_call_us(fn, n: int, repeats: int = 5) -> float:
    """Best-of-``repeats`` mean time of one call, microseconds."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def codec_figures(n: int) -> dict[str, float]:
    frame = make_frame()
    blob = encode(frame)
    wire = frame.to_wire()
    out = {
        "frame_bytes": float(len(blob)),
        "encode_us": per_call_us(lambda: encode(frame), n),
        "decode_us": per_call_us(lambda: decode(blob, Frame), n),
        "baseline_packb_us": per_call_us(lambda: msgpack.packb(wire, use_bin_type=True), n),
        "baseline_unpackb_us": per_call_us(lambda: msgpack.unpackb(blob, raw=False), n),
    }
    fd = make_frame(depth=True)
    blob_d = encode(fd)
    out["depth_frame_bytes"] = float(len(blob_d))
    out["encode_depth_us"] = per_call_us(lambda: encode(fd), max(n // 4, 10))
    out["decode_depth_us"] = per_call_us(lambda: decode(blob_d, Frame), max(n // 4, 10))
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rtt_figures(n: int, warmup: int) -> dict[str, float]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = RuntimeConfig(service="bench", instance="wire", mode="peer", listen=[endpoint])
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("ZENOH_CONFIG", None)
    frames = [make_frame(i) for i in range(8)]
    rtts: list[float] = []
    with Service(cfg) as svc:
        echo = subprocess.Popen(
            [sys.executable, "-m", "services.runtime.echo", "--raw", "--runtime.mode", "peer"]
            + [
                "--runtime.connect",
                endpoint,
                "--runtime.instance",
                "wire-echo",
                "--runtime.log-level",
                "WARNING",
            ]
            + ["--in-key", IN_KEY, "--out-key", OUT_KEY],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
        )
        try:
            assert echo.stdout is not None
            if not echo.stdout.readline().startswith(b"ready"):
                raise RuntimeError("echo process did not start")
            got = threading.Event()
            received: list[Frame] = []

            def on_reply(f: Frame) -> None:
                received.append(f)
                got.set()

            svc.subscribe(OUT_KEY, Frame, on_reply)
            if not svc.wait_matching(IN_KEY, 10.0):
                raise RuntimeError("echo subscriber never matched")
            for _ in range(40):  # the return route may need a moment: retry until one echo comes back
                svc.publish(IN_KEY, frames[0])
                if got.wait(0.25):
                    break
            else:
                raise RuntimeError("no echo within 10 s")
            time.sleep(0.3)  # let late duplicates of the handshake drain
            for i in range(warmup + n):
                frame = frames[i % len(frames)]
                got.clear()
                t0 = time.perf_counter()
                svc.publish(IN_KEY, frame)
                if not got.wait(5.0):
                    raise RuntimeError(f"no echo for message {i}")
                dt = time.perf_counter() - t0
                if received[-1].seq != frame.seq:
                    raise RuntimeError("echo returned a different frame")
                if i >= warmup:
                    rtts.append(dt * 1e3)
        finally:
            echo.terminate()
            echo.wait(5)
    q = statistics.quantiles(rtts, n=100)
    return {
        "frame_rtt_p50_ms": statistics.median(rtts),
        "frame_rtt_p95_ms": q[94],
        "frame_rtt_min_ms": min(rtts),
        "rtt_samples": float(len(rtts)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer iterations (well under a minute)")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = p.parse_args(argv)
    n_codec, n_rtt, warmup = (300, 200, 20) if args.quick else (3000, 2000, 100)
    fig = codec_figures(n_codec)
    fig.update(rtt_figures(n_rtt, warmup))
    fig["encode_vs_packb_ratio"] = fig["encode_us"] / fig["baseline_packb_us"]
    fig["decode_vs_unpackb_ratio"] = fig["decode_us"] / fig["baseline_unpackb_us"]
    rows = [
        ("Frame 224x224 rgb8, bytes", f"{fig['frame_bytes']:.0f}", ""),
        ("encode (proto)", f"{fig['encode_us']:.1f} us", f"{fig['encode_vs_packb_ratio']:.2f}x packb"),
        ("  baseline msgpack.packb", f"{fig['baseline_packb_us']:.1f} us", ""),
        (
            "decode (proto, validated)",
            f"{fig['decode_us']:.1f} us",
            f"{fig['decode_vs_unpackb_ratio']:.2f}x unpackb",
        ),
        ("  baseline msgpack.unpackb", f"{fig['baseline_unpackb_us']:.1f} us", ""),
        ("encode with depth (+200 KB)", f"{fig['encode_depth_us']:.1f} us", ""),
        ("decode with depth", f"{fig['decode_depth_us']:.1f} us", ""),
        (
            "RTT p50 (2 processes, loopback)",
            f"{fig['frame_rtt_p50_ms']:.3f} ms",
            f"n={fig['rtt_samples']:.0f}",
        ),
        ("RTT p95", f"{fig['frame_rtt_p95_ms']:.3f} ms", ""),
        ("RTT min", f"{fig['frame_rtt_min_ms']:.3f} ms", ""),
    ]
    print(f"bench/wire.py ({'quick' if args.quick else 'full'}; {platform.machine()}, {os.cpu_count()} cpus)")
    for name, value, note in rows:
        print(f"  {name:<34} {value:>12}  {note}")
    if args.json:
        out = {**fig, "config": {"quick": args.quick, "codec_iterations": n_codec, "rtt_iterations": n_rtt}}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
