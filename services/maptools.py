"""``vgf map``: look at a drone's height map from the command line.

::

    vgf map get d1 --png map.png              # query the whole map (vgf/d1/map/height), save a picture
    vgf map get d1 --npz map.npz --tif map.tif  # ... or the numbers (npz: heights, confidence, origin, res,
                                              # crs; GeoTIFF: band 1 height, band 2 confidence, its CRS)
    vgf map get d1 --region "r0=10;c0=0;h=50;w=40" --png part.png   # cells; or "x0=..;y0=..;x1=..;y1=.."
    vgf map watch d1                          # live summary of the tiles on vgf/d1/map/update
    vgf map prior d1 city.tif [--prior-id 7]  # send a prior (GeoTIFF with its CRS, or .npz), re-sent until
                                              # confirmed
    vgf map goal d1 120 -40 20 [--goal-id 2]  # send a goal (x y z metres), re-sent until a Path names it

``prior`` and ``goal`` put reliably and re-send every ``--resend-s`` until the mapper's ``map/info``
names the prior's id (the planner's Path the goal's id), then print the confirmation; exit 1 when none
comes within ``--timeout``. All join the router at ``--connect`` (default ``tcp/127.0.0.1:7447``) in
client mode; ``--zenoh-config`` gives a file with credentials / TLS instead.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import zenoh

from common.configcli import run_command
from common.geotiff import check_metric_crs, write_geotiff
from proto import Goal, HeightMap, HeightMapTile, MapInfo, ProtoError, decode, encode, keys
from proto import Path as PathMsg
from proto.keys import validate_drone_id
from services.mapper.persist import load_prior_file
from services.runtime.config import RuntimeConfig, open_session
from services.runtime.delivery import Unconfirmed, declare_publisher
from services.runtime.service import get_messages

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def _session(connect: str, zenoh_config: str | None):
    rc = RuntimeConfig(service="maptool", mode="client", connect=[connect], zenoh_config=zenoh_config or None)
    return open_session(rc)


def query_map(session, drone: str, region: str = "", timeout: float = 5.0):
    """The drone's current ``HeightMap`` from the mapper (``vgf/<drone>/map/height``), or raise."""
    selector = keys.height_key(drone) + (f"?{region}" if region else "")
    replies, errors = get_messages(session, selector, HeightMap, timeout)
    if not replies:
        raise LookupError(f"no map for {drone!r} ({'; '.join(errors) or 'no mapper answered'})")
    return max(replies, key=lambda m: m.version)


def save_png(hm, path: str | Path, title: str = "") -> None:
    """Heights (colour, NaN grey) and confidence side by side, in world metres."""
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
    """Save ``heights``, ``confidence`` (float32 (H, W)), ``origin``, ``res``, ``version``, ``drone_id``
    and ``crs`` ("" for none): a file ``vgf map prior`` takes back."""
    np.savez_compressed(
        path,
        heights=hm.heights,
        confidence=hm.confidence,
        origin=np.array([hm.x0, hm.y0]),
        res=np.float64(hm.res),
        version=np.int64(hm.version),
        drone_id=np.array(hm.drone_id),
        crs=np.array(hm.crs or ""),
    )


def save_geotiff(hm, path: str | Path) -> None:
    """The map as a north-up float32 GeoTIFF (:func:`common.geotiff.write_geotiff`): band 1 the heights
    (NaN unknown), band 2 the confidence, bounds ``x0, y0`` to ``x0 + W * res, y0 + H * res`` in the
    map's CRS (written when the map has one)."""
    write_geotiff(path, hm.heights, (hm.x0, hm.y0), hm.res, crs=hm.crs, confidence=hm.confidence)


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
        + (f", CRS {hm.crs if len(hm.crs) <= 40 else hm.crs[:40] + '...'}" if hm.crs else "")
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


def _send_until_confirmed(args, key: str, data: bytes, confirm_key: str, msg_type, confirmed) -> int:
    """Put ``data`` on ``key`` until a ``msg_type`` message on ``confirm_key`` makes ``confirmed(msg)``
    return a text (printed)."""
    session = _session(args.connect, args.zenoh_config)
    done = threading.Event()
    answer: list[str] = []

    def on_reply(sample) -> None:  # type: ignore[no-untyped-def]
        try:
            text = confirmed(decode(sample.payload.to_bytes(), msg_type))
        except ProtoError:
            return
        if text:
            answer.append(text)
            done.set()

    sub = session.declare_subscriber(confirm_key, on_reply)
    pub = declare_publisher(session, key)
    pending = Unconfirmed(args.resend_s)
    try:
        pending.send("state", lambda: pub.put(data))
        deadline = time.monotonic() + args.timeout
        while not done.wait(0.05):
            if time.monotonic() > deadline:
                print(f"vgf map: no confirmation on {confirm_key} after {args.timeout:.0f} s "
                      f"({pending.sends('state')} puts on {key})", file=sys.stderr)  # fmt: skip
                return 1
            pending.tick()
        print(f"{answer[0]} (after {pending.sends('state')} put(s) on {key})", flush=True)
        return 0
    finally:
        sub.undeclare()
        session.close()


def _prior(args) -> int:
    try:
        gmap = load_prior_file(args.file)
        check_metric_crs(gmap.crs)
        heights = gmap.heights.astype(np.float32)
        msg = HeightMap(
            drone_id=args.drone,
            version=0,
            x0=gmap.origin[0],
            y0=gmap.origin[1],
            res=gmap.res,
            heights=heights,
            confidence=np.isfinite(heights).astype(np.float32),
            prior_id=args.prior_id if args.prior_id is not None else int(time.time() * 1000),
            crs=gmap.crs or None,
        )
        data = encode(msg)
    except (OSError, ValueError) as e:  # ProtoError is a ValueError: say which field
        print(f"vgf map prior: {e}", file=sys.stderr)
        return 2

    def confirmed(info: MapInfo) -> str:
        if info.state == "mapping" and info.prior_id == msg.prior_id:
            crs = f", CRS {msg.crs if len(msg.crs) <= 40 else 'WKT'}" if msg.crs else ""
            return (f"prior {msg.prior_id} held by the mapper: {info.grid_rows}x{info.grid_cols} at "
                    f"{info.res:g} m, epoch {info.epoch}, version {info.version}{crs}")  # fmt: skip
        return ""

    return _send_until_confirmed(
        args, keys.prior_key(args.drone), data, keys.info_key(args.drone), MapInfo, confirmed
    )


def _goal(args) -> int:
    try:
        msg = Goal(drone_id=args.drone, goal_id=args.goal_id, x=args.x, y=args.y, z=args.z)
    except ProtoError as e:
        print(f"vgf map goal: {e}", file=sys.stderr)
        return 2

    def confirmed(path: PathMsg) -> str:
        if path.goal_id != msg.goal_id:
            return ""
        detail = f"{len(path.waypoints)} waypoints, {path.cost:.1f} m" if path.status == "ok" else path.reason
        return f"goal {msg.goal_id} taken by the planner: {path.status} ({detail})"

    return _send_until_confirmed(
        args, keys.goal_key(args.drone), encode(msg), keys.path_key(args.drone), PathMsg, confirmed
    )


@dataclass(kw_only=True)
class MapCommand:
    """What every ``vgf map`` sub-command takes."""

    drone: str = field(metadata={"positional": True})
    """The drone id (the ``<drone>`` of the keys)."""
    connect: str = DEFAULT_CONNECT
    """Router endpoint to join (client mode)."""
    zenoh_config: str = ""
    """Zenoh json5 file (credentials, TLS) instead of --connect."""

    def __post_init__(self) -> None:
        validate_drone_id(self.drone)  # the one rule (proto.keys), at the edge


@dataclass(kw_only=True)
class GetCommand(MapCommand):
    """``vgf map get``: query the whole map (or a region) and save it."""

    png: str = ""
    """Picture of heights and confidence."""
    npz: str = ""
    """Numbers: heights, confidence, origin, res, version, crs."""
    tif: str = ""
    """float32 GeoTIFF (north-up, NaN nodata): band 1 height, band 2 confidence, the map's CRS."""
    region: str = ""
    """Query parameters, e.g. "r0=0;c0=0;h=50;w=50" or "x0=..;y0=..;x1=..;y1=.."."""
    timeout: float = 5.0
    """Seconds to wait for the mapper's reply."""


@dataclass(kw_only=True)
class WatchCommand(MapCommand):
    """``vgf map watch``: a live summary of the map tiles."""

    interval: float = 1.0
    """Seconds between summary lines."""
    count: int = 0
    """Stop after this many tiles (0 = never)."""


@dataclass(kw_only=True)
class SendCommand(MapCommand):
    resend_s: float = 1.0
    """Seconds between re-sends."""
    timeout: float = 30.0
    """Give up after this many seconds (exit 1)."""


@dataclass(kw_only=True)
class PriorCommand(SendCommand):
    """``vgf map prior``: send a prior map (.npz or GeoTIFF) until the mapper confirms it."""

    file: str = field(metadata={"positional": True})
    """The prior: a GeoTIFF (its CRS is sent; it must be in metres) or .npz (heights, origin or x0/y0,
    res, optional confidence and crs)."""
    prior_id: int | None = None
    """The prior's id (default: now in ms)."""


@dataclass(kw_only=True)
class GoalCommand(SendCommand):
    """``vgf map goal``: send a goal until the planner confirms it."""

    x: float = field(metadata={"positional": True})
    """Goal x, metres (map frame)."""
    y: float = field(metadata={"positional": True})
    """Goal y, metres."""
    z: float = field(metadata={"positional": True})
    """Flight height, metres above ground."""
    goal_id: int = 1


COMMANDS: dict[str, tuple[type[MapCommand], Callable[[Any], int]]] = {
    "get": (GetCommand, _get),
    "watch": (WatchCommand, _watch),
    "prior": (PriorCommand, _prior),
    "goal": (GoalCommand, _goal),
}


def main_map(argv: list[str] | None = None) -> int:
    """``vgf map get|watch|prior|goal ...``: one typed config per sub-command."""
    return run_command(COMMANDS, argv, "vgf map", __doc__ or "")


if __name__ == "__main__":
    raise SystemExit(main_map())
