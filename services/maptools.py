"""``vgf map``: look at a drone's height map from the command line.

::

    vgf map get d1 --png map.png              # query the whole map (vgf/d1/map/height), save a picture
    vgf map get d1 --npz map.npz --tif map.tif  # ... or the numbers (npz: heights, confidence, origin, res)
    vgf map get d1 --region "r0=10;r1=60;c0=0;c1=40" --png part.png
    vgf map watch d1                          # live summary of the tiles on vgf/d1/map/update

Both join the router at ``--connect`` (default ``tcp/127.0.0.1:7447``) in client mode; ``--zenoh-config``
gives a file with credentials / TLS instead.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def _session(connect: str, zenoh_config: str | None):
    from services.runtime.config import RuntimeConfig, open_session

    rc = RuntimeConfig(service="maptool", mode="client", connect=[connect], zenoh_config=zenoh_config or None)
    return open_session(rc)


def query_map(session, drone: str, region: str = "", timeout: float = 5.0):
    """The drone's current ``HeightMap`` from the mapper (``vgf/<drone>/map/height``), or raise."""
    from proto import HeightMap, keys
    from services.runtime.service import get_messages

    selector = keys.height_key(drone) + (f"?{region}" if region else "")
    replies, errors = get_messages(session, selector, HeightMap, timeout)
    if not replies:
        raise LookupError(f"no map for {drone!r} ({'; '.join(errors) or 'no mapper answered'})")
    return max(replies, key=lambda m: m.version)


def save_png(hm, path: str | Path, title: str = "") -> None:
    """Heights (colour, NaN grey) and confidence side by side, in world metres."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = hm.heights.shape
    extent = (hm.x0, hm.x0 + w * hm.res, hm.y0, hm.y0 + h * hm.res)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), constrained_layout=True)
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.6")
    im = axes[0].imshow(np.ma.masked_invalid(hm.heights), origin="lower", extent=extent, cmap=cmap)
    fig.colorbar(im, ax=axes[0], label="height (m)")
    axes[0].set_title(title or f"{hm.drone_id}: heights (version {hm.version})")
    im2 = axes[1].imshow(hm.confidence, origin="lower", extent=extent, cmap="magma", vmin=0, vmax=1)
    fig.colorbar(im2, ax=axes[1], label="confidence")
    axes[1].set_title("confidence")
    for ax in axes:
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_npz(hm, path: str | Path) -> None:
    """Save ``heights``, ``confidence`` (float32 (H, W)), ``origin``, ``res``, ``version``, ``drone_id``."""
    np.savez_compressed(
        path,
        heights=hm.heights,
        confidence=hm.confidence,
        origin=np.array([hm.x0, hm.y0]),
        res=np.float64(hm.res),
        version=np.int64(hm.version),
        drone_id=np.array(hm.drone_id),
    )


def save_geotiff(hm, path: str | Path) -> None:
    """A float32 GeoTIFF (north-up: rows flipped) with ModelPixelScale / ModelTiepoint tags, NaN nodata."""
    import tifffile

    h, w = hm.heights.shape
    img = np.ascontiguousarray(hm.heights[::-1], dtype=np.float32)
    top = hm.y0 + h * hm.res
    extratags = [
        (33550, "d", 3, (hm.res, hm.res, 0.0), False),  # ModelPixelScaleTag
        (33922, "d", 6, (0.0, 0.0, 0.0, hm.x0, top, 0.0), False),  # ModelTiepointTag
        (42113, "s", 0, "nan", False),  # GDAL_NODATA
    ]
    tifffile.imwrite(path, img, extratags=extratags)


def _get(args) -> int:
    session = _session(args.connect, args.zenoh_config)
    try:
        hm = query_map(session, args.drone, args.region, args.timeout)
    except LookupError as e:
        print(f"vgf map get: {e}", file=sys.stderr)
        return 1
    finally:
        session.close()
    known = np.isfinite(hm.heights)
    top = float(np.nanmax(hm.heights)) if known.any() else 0.0
    rows, cols = hm.heights.shape
    print(
        f"{args.drone}: version {hm.version}, {rows}x{cols} cells of {hm.res} m at ({hm.x0}, {hm.y0}); "
        f"{known.mean():.0%} known, max {top:.1f} m, mean confidence {float(hm.confidence.mean()):.2f}"
    )
    wrote = []
    if args.png:
        save_png(hm, args.png)
        wrote.append(args.png)
    if args.npz:
        save_npz(hm, args.npz)
        wrote.append(args.npz)
    if args.tif:
        save_geotiff(hm, args.tif)
        wrote.append(args.tif)
    if wrote:
        print("wrote " + ", ".join(wrote))
    return 0


def _watch(args) -> int:
    import zenoh

    from proto import HeightMapTile, ProtoError, decode, keys

    session = _session(args.connect, args.zenoh_config)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stats = {"tiles": 0, "bad": 0, "cells": 0, "version": -1, "last": None}
    lock = threading.Lock()

    def on_tile(sample: zenoh.Sample) -> None:
        try:
            t = decode(sample.payload.to_bytes(), HeightMapTile)
        except ProtoError:
            with lock:
                stats["bad"] += 1
            return
        with lock:
            stats["tiles"] += 1
            stats["cells"] += t.heights.size
            stats["version"] = max(stats["version"], t.version)
            stats["last"] = t

    sub = session.declare_subscriber(keys.update_key(args.drone), on_tile)
    print(f"watching {keys.update_key(args.drone)} (Ctrl-C to stop)", flush=True)
    t0 = time.monotonic()
    n_prev = 0
    try:
        while not stop.wait(args.interval):
            with lock:
                s = dict(stats)
            rate = (s["tiles"] - n_prev) / args.interval
            n_prev = s["tiles"]
            line = (
                f"[{time.monotonic() - t0:6.1f}s] tiles={s['tiles']} ({rate:.1f}/s) "
                f"version={s['version']} bad={s['bad']}"
            )
            t = s["last"]
            if t is not None:
                h = t.heights
                line += (
                    f" last: rows {t.row0}-{t.row0 + h.shape[0] - 1} cols {t.col0}-{t.col0 + h.shape[1] - 1}"
                    f" max {np.nanmax(h) if np.isfinite(h).any() else float('nan'):.1f} m"
                    f" conf {float(t.confidence.mean()):.2f}"
                )
            print(line, flush=True)
            if args.count and s["tiles"] >= args.count:
                break
    finally:
        sub.undeclare()
        session.close()
    return 0


def main_map(argv: list[str] | None = None) -> int:
    """``vgf map get|watch ...``."""
    p = argparse.ArgumentParser(prog="vgf map", description="Query or watch a drone's height map.")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("get", help="query the whole map (or a region) and save it")
    g.add_argument("drone")
    g.add_argument("--png", help="picture of heights and confidence")
    g.add_argument("--npz", help="numbers: heights, confidence, origin, res, version")
    g.add_argument("--tif", help="float32 GeoTIFF (north-up, NaN nodata)")
    g.add_argument("--region", default="", help='query parameters, e.g. "r0=0;r1=50;c0=0;c1=50"')
    g.add_argument("--timeout", type=float, default=5.0)
    w = sub.add_parser("watch", help="live summary of the map tiles")
    w.add_argument("drone")
    w.add_argument("--interval", type=float, default=1.0, help="seconds between summary lines")
    w.add_argument("--count", type=int, default=0, help="stop after this many tiles (0 = never)")
    for sp in (g, w):
        sp.add_argument("--connect", default=DEFAULT_CONNECT, help="router endpoint")
        sp.add_argument("--zenoh-config", default="", help="zenoh json5 file (credentials, TLS)")
    args = p.parse_args(argv)
    from proto.keys import validate_drone_id

    try:
        validate_drone_id(args.drone)
    except Exception as e:  # noqa: BLE001 - print the reason, not a traceback
        print(f"vgf map: {e}", file=sys.stderr)
        return 2
    return _get(args) if args.cmd == "get" else _watch(args)


if __name__ == "__main__":
    raise SystemExit(main_map())
