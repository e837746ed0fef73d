"""A minimal VGF client written from proto/README.md alone: eclipse-zenoh, msgpack and numpy (cv2 optional).

It joins a router, publishes a flat prior map (reliably, re-sent until the mapper's ``MapInfo`` names its
``prior_id``) and a stream of camera Frames for one drone, and prints every height-map tile the mapper
sends back on ``vgf/<drone>/map/update``. Nothing from this project is imported: this is what a client
in any language has to do.

    python examples/minimal_client.py --connect tcp/127.0.0.1:7447 --drone d1 --frames 20

Exit code 0 when at least ``--min-tiles`` tiles arrived; the last line is a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import msgpack
import numpy as np
import zenoh

VERSION = 2  # proto/README.md: schema version
PRIOR_ID = 4242  # any int the client picks for this prior (section Delivery)


def array(a: np.ndarray) -> dict:
    """The wire form of an array: dtype name, shape, little-endian C-order bytes."""
    a = np.ascontiguousarray(a)
    return {
        "dtype": a.dtype.name,
        "shape": list(a.shape),
        "data": a.astype(a.dtype.newbyteorder("<")).tobytes(),
    }


def from_array(m: dict) -> np.ndarray:
    return np.frombuffer(m["data"], dtype=np.dtype(m["dtype"]).newbyteorder("<")).reshape(m["shape"])


def image(rgb: np.ndarray) -> dict:
    """An Image: JPEG when OpenCV is installed, else raw rgb8."""
    h, w = rgb.shape[:2]
    try:
        import cv2  # deferred: OpenCV is optional for a client (raw rgb8 without it)

        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        if ok:
            return {"encoding": "jpeg", "width": w, "height": h, "data": buf.tobytes()}
    except ImportError:
        pass
    return {"encoding": "rgb8", "width": w, "height": h, "data": rgb.tobytes()}


def camera_pose(x: float, y: float, z: float, yaw: float, pitch: float) -> np.ndarray:
    """world_T_camera (OpenCV axes: x right, y down, z forward) heading ``yaw``, tilted ``pitch`` down."""
    cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    zc = np.array([cp * cy, cp * sy, -sp])
    xc = np.array([sy, -cy, 0.0])
    yc = np.cross(zc, xc)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = xc, yc, zc, (x, y, z)
    return T


def message(kind: str, **fields) -> bytes:
    return msgpack.packb({"v": VERSION, "type": kind, **fields}, use_bin_type=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--drone", default="d1")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--rate-hz", type=float, default=5.0)
    p.add_argument("--min-tiles", type=int, default=1)
    p.add_argument("--wait-s", type=float, default=15.0, help="seconds to wait for subscribers and tiles")
    args = p.parse_args(argv)

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    d = args.drone
    tiles: list[dict] = []
    bad = [0]

    def on_tile(sample: zenoh.Sample) -> None:
        try:
            m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            if m.get("type") != "HeightMapTile" or m.get("v") != VERSION:
                raise ValueError("not a HeightMapTile")
            h = from_array(m["heights"])
        except Exception:  # noqa: BLE001 - a client must survive garbage
            bad[0] += 1
            return
        tiles.append({"version": m["version"], "row0": m["row0"], "col0": m["col0"], "shape": list(h.shape)})
        print(
            f"tile v{m['version']}: rows {m['row0']}+{h.shape[0]}, cols {m['col0']}+{h.shape[1]}, "
            f"max {np.nanmax(h) if np.isfinite(h).any() else float('nan'):.1f} m",
            flush=True,
        )

    confirmed = [False]

    def on_info(sample: zenoh.Sample) -> None:
        try:
            m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:  # noqa: BLE001
            bad[0] += 1
            return
        if m.get("type") == "MapInfo" and m.get("state") == "mapping" and m.get("prior_id") == PRIOR_ID:
            confirmed[0] = True

    sub = session.declare_subscriber(f"vgf/{d}/map/update", on_tile)
    sub_info = session.declare_subscriber(f"vgf/{d}/map/info", on_info)
    # frames may be dropped under congestion; state (the prior) is put with BLOCK (proto/README.md)
    pub_frame = session.declare_publisher(
        f"vgf/{d}/camera/frame", congestion_control=zenoh.CongestionControl.DROP
    )
    pub_prior = session.declare_publisher(
        f"vgf/{d}/map/prior", congestion_control=zenoh.CongestionControl.BLOCK
    )
    # samples put before a subscriber matches are lost (proto/README.md section 1): wait for the services
    deadline = time.monotonic() + args.wait_s
    while not (pub_frame.matching_status.matching and pub_prior.matching_status.matching):
        if time.monotonic() > deadline:
            print("no subscriber for frames / priors: are the services running?", file=sys.stderr)
            session.close()
            return 1
        time.sleep(0.05)

    # a flat 128 m x 128 m prior at 2 m per cell, one 12 m block in it
    heights = np.zeros((64, 64), np.float32)
    heights[30:36, 40:46] = 12.0
    prior = message(
        "HeightMap",
        drone_id=d,
        version=0,
        x0=0.0,
        y0=0.0,
        res=2.0,
        stamp=time.time(),
        heights=array(heights),
        confidence=array(np.ones_like(heights)),
        prior_id=PRIOR_ID,
    )
    deadline = time.monotonic() + args.wait_s
    priors_sent = 0
    while not confirmed[0]:  # re-send until the mapper says it holds this prior
        if time.monotonic() > deadline:
            print("the mapper never confirmed the prior", file=sys.stderr)
            session.close()
            return 1
        pub_prior.put(prior)
        priors_sent += 1
        for _ in range(10):
            if confirmed[0]:
                break
            time.sleep(0.1)

    rng = np.random.default_rng(0)
    texture = (rng.uniform(0, 255, (28, 28, 3))).astype(np.uint8)
    fx = 112.0  # 90 degree horizontal field of view on 224 pixels
    for seq in range(1, args.frames + 1):
        x, y, yaw = 20.0 + 0.5 * seq, 64.0, 0.0
        rgb = np.kron(np.roll(texture, seq, axis=1), np.ones((8, 8, 1), np.uint8))  # 224 x 224, moving
        frame = message(
            "Frame",
            drone_id=d,
            seq=seq,
            stamp=time.time(),
            image=image(rgb),
            intrinsics={"fx": fx, "fy": fx, "cx": 111.5, "cy": 111.5},
            world_T_camera=array(camera_pose(x, y, 20.0, yaw, math.radians(30)).astype(np.float64)),
            drone_pose=array(np.array([x, y, 20.0, yaw], np.float64)),
        )
        pub_frame.put(frame)
        time.sleep(1.0 / args.rate_hz)
    deadline = time.monotonic() + args.wait_s
    while len(tiles) < args.min_tiles and time.monotonic() < deadline:
        time.sleep(0.1)
    sub.undeclare()
    sub_info.undeclare()
    session.close()
    print(
        json.dumps(
            {
                "frames": args.frames,
                "priors_sent": priors_sent,
                "tiles": len(tiles),
                "bad": bad[0],
                "versions": [t["version"] for t in tiles],
            }
        )
    )
    return 0 if len(tiles) >= args.min_tiles else 1


if __name__ == "__main__":
    raise SystemExit(main())
