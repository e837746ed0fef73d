"""``vgf record OUT.mcap DRONE``: a drone's maps, paths and keypoints (and optionally its camera) from
Zenoh into an MCAP file of ROS 2 messages that Foxglove opens.

::

    vgf record flight.mcap d1                      # until Ctrl-C / SIGTERM
    vgf record flight.mcap d1 --duration-s 60 --frames --altitude 20

The file has the ``ros2`` profile, ``ros2msg`` schemas and ``cdr`` messages (:mod:`common.ros2.msgs`
makes them), all in the ``map`` frame (ENU, the project's world):

* ``/vgf/<drone>/map/grid_map`` (``grid_map_msgs/msg/GridMap``, layers ``elevation`` and
  ``confidence``) and ``/vgf/<drone>/map/occupancy`` (``nav_msgs/msg/OccupancyGrid`` at ``--altitude``):
  the whole map, at most every ``--map-every-s`` while tiles arrive, and once more at the end;
* ``/vgf/<drone>/plan/path`` (``nav_msgs/msg/Path``): every planned path (not the ``unchanged`` ones);
* ``/vgf/<drone>/slam/keypoints`` (``sensor_msgs/msg/PointCloud2``): every keypoint message;
* ``/vgf/<drone>/pose`` (``geometry_msgs/msg/PoseStamped``): the drone's poses;
* with ``--frames``: ``/vgf/<drone>/camera/image/compressed`` (``sensor_msgs/msg/CompressedImage``),
  ``/vgf/<drone>/camera/camera_info`` and ``/vgf/<drone>/camera/pose`` (the camera's optical frame).

The map is kept from the mapper's tiles (``map/update``); the whole map is asked for on
``map/height`` at the start and whenever a tile of an unknown grid arrives. Log times are the times the
messages arrived; publish times their stamps. The file is finished (summary, index) on exit.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import cv2
import numpy as np
import zenoh
from mcap.writer import CompressionType, Writer

from common.configcli import parse_config
from common.ros2 import msgs as rosmsgs
from common.ros2.types import msg_definition, ros_class, to_cdr
from proto import Frame, HeightMap, HeightMapTile, Keypoints, Message, Pose, ProtoError, decode, keys
from proto import Path as PathMsg
from proto.keys import validate_drone_id
from services.logtools.frames import rigid
from services.runtime.config import DEFAULT_ROUTER, RuntimeConfig, open_session
from services.runtime.log import setup_logging
from services.runtime.service import get_messages

log = logging.getLogger("vgf.record")

TYPES = {
    "grid_map": "grid_map_msgs/msg/GridMap",
    "occupancy": "nav_msgs/msg/OccupancyGrid",
    "path": "nav_msgs/msg/Path",
    "keypoints": "sensor_msgs/msg/PointCloud2",
    "pose": "geometry_msgs/msg/PoseStamped",
    "image": "sensor_msgs/msg/CompressedImage",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "camera_pose": "geometry_msgs/msg/PoseStamped",
}
"""Channel name -> ROS 2 message type."""
SUFFIXES = {
    "grid_map": "map/grid_map",
    "occupancy": "map/occupancy",
    "path": "plan/path",
    "keypoints": "slam/keypoints",
    "pose": "pose",
    "image": "camera/image/compressed",
    "camera_info": "camera/camera_info",
    "camera_pose": "camera/pose",
}
"""Channel name -> topic after ``/vgf/<drone>/``."""
CAMERA_FRAME = "camera_optical_frame"


@dataclass(kw_only=True)
class RecordConfig:
    """``vgf record OUT.mcap DRONE``: write a drone's maps, paths and keypoints to an MCAP file."""

    out: str = field(metadata={"positional": True})
    """The MCAP file to write (replaced)."""
    drone: str = field(metadata={"positional": True})
    """The drone id (the <drone> of the keys)."""
    duration_s: float = 0.0
    """Stop after this many seconds (0 = at Ctrl-C / SIGTERM)."""
    frames: bool = False
    """Record the camera frames too (CompressedImage, CameraInfo, the camera's pose)."""
    map_every_s: float = 1.0
    """Write the whole map at most this often while it changes, seconds (and once at the end)."""
    altitude: float = 20.0
    """Flight altitude of the OccupancyGrid, metres: a cell higher than altitude - margin is occupied."""
    margin: float = 2.0
    """Clearance of the OccupancyGrid, metres."""
    query_map: bool = True
    """Ask the mapper for the whole map at the start and when a tile of an unknown grid arrives."""
    frame_id: str = "map"
    """frame_id of every world-frame message."""
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    """Chunk compression of the MCAP file."""
    json: bool = False
    """Print the counts as one JSON line at the end."""
    connect: str = DEFAULT_ROUTER
    """Router endpoint to join (client mode)."""
    zenoh_config: str = ""
    """Zenoh json5 file (credentials, TLS) instead of --connect."""

    def __post_init__(self) -> None:
        validate_drone_id(self.drone)
        if self.duration_s < 0:
            raise ValueError(f"duration_s must be >= 0, got {self.duration_s}")
        if not self.map_every_s > 0:
            raise ValueError(f"map_every_s must be > 0, got {self.map_every_s}")
        if not (math.isfinite(self.altitude) and math.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(
                f"altitude / margin must be finite, margin >= 0 (got {self.altitude}, {self.margin})"
            )


def compressed_image_to_ros(frame: Frame, frame_id: str = CAMERA_FRAME) -> Any:
    """``sensor_msgs/msg/CompressedImage`` of a Frame's image: JPEG / PNG bytes as they are, ``rgb8``
    encoded as PNG (lossless)."""
    img = frame.image
    if img.encoding in ("jpeg", "png"):
        fmt, data = img.encoding, img.data
    else:
        rgb = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width, 3)
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
        if not ok:
            raise ValueError("cannot encode the frame as PNG")
        fmt, data = "png", buf.tobytes()
    return ros_class("sensor_msgs/msg/CompressedImage")(
        header=rosmsgs.header(frame.stamp, frame_id), format=fmt, data=np.frombuffer(data, np.uint8)
    )


class MapKeeper:
    """The drone's whole map from the mapper's tiles (and whole-map answers), as a HeightMap."""

    def __init__(self, drone: str) -> None:
        self.drone = drone
        self.heights: np.ndarray | None = None
        self.confidence: np.ndarray | None = None
        self.geometry: tuple[Any, ...] | None = None
        """(epoch, x0, y0, res, rows, cols) of the grid held."""
        self.version = -1
        self.stamp = 0.0
        self.prior_id: int | None = None
        self.crs: str | None = None
        self.changed = False
        self.complete = False
        """True once the whole grid came (a whole-grid tile or a ``map/height`` answer)."""
        self.recent: deque[HeightMapTile] = deque(maxlen=256)
        """The last tiles taken (re-applied over a whole map that is older than them)."""

    def tile(self, t: HeightMapTile) -> None:
        """Take a tile (of a new grid: the rest of that grid unknown until :meth:`whole`)."""
        geo = (t.epoch, t.x0, t.y0, t.res, t.grid_rows, t.grid_cols)
        h, w = t.heights.shape
        whole = t.row0 == 0 and t.col0 == 0 and (h, w) == (t.grid_rows, t.grid_cols)
        known = geo == self.geometry
        if not known and self.geometry is not None and t.epoch < self.geometry[0]:
            return  # a tile of an older mapper epoch: ignored
        if not known:
            self.geometry = geo
            self.complete = False
            self.heights = np.full((t.grid_rows, t.grid_cols), np.nan, np.float32)
            self.confidence = np.zeros((t.grid_rows, t.grid_cols), np.float32)
            self.version = -1
            self.recent.clear()
        assert self.heights is not None and self.confidence is not None
        if h and w:
            self.heights[t.row0 : t.row0 + h, t.col0 : t.col0 + w] = t.heights
            self.confidence[t.row0 : t.row0 + h, t.col0 : t.col0 + w] = t.confidence
            self.changed = True
        if t.version > self.version:
            self.version, self.stamp = t.version, t.stamp
        self.prior_id, self.crs = t.prior_id, t.crs
        self.complete = self.complete or whole
        self.recent.append(t)

    def whole(self, hm: HeightMap) -> None:
        """Take the mapper's whole map (``map/height``), then the tiles newer than it again."""
        if hm.epoch is not None and self.geometry is not None and hm.epoch < self.geometry[0]:
            return
        newer = [t for t in self.recent if t.version > hm.version and t.epoch == hm.epoch]
        rows, cols = hm.shape
        self.geometry = (hm.epoch if hm.epoch is not None else 0, hm.x0, hm.y0, hm.res, rows, cols)
        self.heights = hm.heights.astype(np.float32).copy()
        self.confidence = hm.confidence.astype(np.float32).copy()
        self.version, self.stamp, self.prior_id, self.crs = hm.version, hm.stamp, hm.prior_id, hm.crs
        self.recent.clear()
        self.changed = True
        self.complete = True
        for t in newer:
            self.tile(t)

    def message(self) -> HeightMap | None:
        if self.heights is None or self.confidence is None or self.geometry is None:
            return None
        _, x0, y0, res, _, _ = self.geometry
        return HeightMap(
            drone_id=self.drone,
            version=max(self.version, 0),
            x0=x0,
            y0=y0,
            res=res,
            heights=self.heights.copy(),
            confidence=self.confidence.copy(),
            stamp=self.stamp or time.time(),
            prior_id=self.prior_id,
            epoch=self.geometry[0],
            crs=self.crs,
        )


class McapLog:
    """An MCAP file of ROS 2 messages (profile ``ros2``, ``ros2msg`` schemas, ``cdr`` messages): one
    channel per topic, registered on first use. Not thread-safe: one writer thread."""

    def __init__(self, stream: IO[bytes], compression: str = "zstd") -> None:
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self.writer = Writer(stream, compression=kind[compression])
        self.writer.start(profile="ros2", library="vgf record")
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def write(self, topic: str, typename: str, msg: Any, log_ns: int, publish_ns: int) -> None:
        if typename not in self.schemas:
            self.schemas[typename] = self.writer.register_schema(
                name=typename, encoding="ros2msg", data=msg_definition(typename).encode()
            )
        if topic not in self.channels:
            self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self.schemas[typename]
            )
        n = self.counts.get(topic, 0)
        self.writer.add_message(
            channel_id=self.channels[topic],
            log_time=log_ns,
            data=to_cdr(msg, typename),
            publish_time=publish_ns,
            sequence=n,
        )
        self.counts[topic] = n + 1

    def finish(self) -> None:
        self.writer.finish()


def _ns(t: float) -> int:
    return max(int(round(t * 1e9)), 0)


class Recorder:
    """The drone's messages to an :class:`McapLog` (``handle(stream, msg, arrived)``; ``flush_map``);
    the Zenoh side (:func:`record`) feeds it from one thread."""

    def __init__(self, cfg: RecordConfig, out: McapLog) -> None:
        self.cfg = cfg
        self.out = out
        self.map = MapKeeper(cfg.drone)
        self.prefix = f"/vgf/{cfg.drone}/"
        self.last_map_write = -math.inf
        self.maps_written = 0
        self.bad = 0

    def topic(self, channel: str) -> str:
        return self.prefix + SUFFIXES[channel]

    def _write(self, channel: str, msg: Any, arrived: float, stamp: float) -> None:
        self.out.write(self.topic(channel), TYPES[channel], msg, _ns(arrived), _ns(stamp))

    def handle(self, msg: Message, arrived: float) -> None:
        """Write one message (a tile or a whole map goes into the map, written by :meth:`flush_map`)."""
        fid = self.cfg.frame_id
        if isinstance(msg, HeightMapTile):
            self.map.tile(msg)
        elif isinstance(msg, HeightMap):
            self.map.whole(msg)
        elif isinstance(msg, PathMsg):
            if msg.status != "unchanged":
                self._write("path", rosmsgs.path_to_ros(msg, fid), arrived, msg.stamp)
        elif isinstance(msg, Keypoints):
            self._write("keypoints", rosmsgs.pointcloud_from_keypoints(msg, fid), arrived, msg.stamp)
        elif isinstance(msg, Pose):
            c, s = math.cos(msg.yaw), math.sin(msg.yaw)
            T = rigid(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), (msg.x, msg.y, msg.z))
            self._write("pose", rosmsgs.pose_to_ros(T, msg.stamp, fid), arrived, msg.stamp)
        elif isinstance(msg, Frame):
            self._write("image", compressed_image_to_ros(msg), arrived, msg.stamp)
            info = rosmsgs.camera_info_to_ros(msg.intrinsics, msg.image.width, msg.image.height, msg.stamp)
            self._write("camera_info", info, arrived, msg.stamp)
            self._write(
                "camera_pose", rosmsgs.pose_to_ros(msg.world_T_camera, msg.stamp, fid), arrived, msg.stamp
            )

    def flush_map(self, now: float, force: bool = False) -> bool:
        """Write the whole map (GridMap, OccupancyGrid) when it changed and ``map_every_s`` has passed
        since the last time (or ``force``); True when written."""
        if not self.map.changed or (not force and now - self.last_map_write < self.cfg.map_every_s):
            return False
        hm = self.map.message()
        if hm is None:
            return False
        fid = self.cfg.frame_id
        self._write("grid_map", rosmsgs.gridmap_from_heightmap(hm, fid), now, hm.stamp)
        occ = rosmsgs.occupancy_from_heightmap(hm, self.cfg.altitude, self.cfg.margin, fid)
        self._write("occupancy", occ, now, hm.stamp)
        self.map.changed = False
        self.last_map_write = now
        self.maps_written += 1
        return True


STREAM_TYPES: dict[str, type[Message]] = {
    "update": HeightMapTile,
    "path": PathMsg,
    "keypoints": Keypoints,
    "pose": Pose,
    "frame": Frame,
}


def record(cfg: RecordConfig, session: zenoh.Session, stop: threading.Event) -> dict[str, Any]:
    """Record until ``stop`` is set or ``duration_s`` passes; returns the counts per topic."""
    d = cfg.drone
    inbox: queue.Queue[tuple[str, Message, float]] = queue.Queue(maxsize=10_000)
    dropped = [0, 0]  # (queue full, undecodable)

    def subscriber(stream: str) -> Any:
        msg_type = STREAM_TYPES[stream]

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), msg_type)
            except ProtoError:
                dropped[1] += 1
                return
            try:
                inbox.put_nowait((stream, msg, time.time()))
            except queue.Full:
                dropped[0] += 1

        return session.declare_subscriber(keys.drone_key(d, stream), on_sample)

    streams = [s for s in STREAM_TYPES if s != "frame" or cfg.frames]
    subs = [subscriber(s) for s in streams]
    path = Path(cfg.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    last_query = -math.inf
    with open(path, "wb") as stream:
        out = McapLog(stream, cfg.compression)
        rec = Recorder(cfg, out)
        print(f"recording {d} to {path} ({', '.join(streams)}); Ctrl-C to stop", flush=True)
        try:
            while not stop.is_set():
                if cfg.duration_s and time.monotonic() - t0 >= cfg.duration_s:
                    break
                if cfg.query_map and not rec.map.complete and time.monotonic() - last_query >= 2.0:
                    last_query = time.monotonic()  # the whole map: at the start, or of a new grid
                    replies, _ = get_messages(session, keys.height_key(d), HeightMap, 2.0)
                    if replies:
                        rec.handle(max(replies, key=lambda m: m.version), time.time())
                try:
                    s, msg, arrived = inbox.get(timeout=0.05)
                except queue.Empty:
                    rec.flush_map(time.time())
                    continue
                try:
                    rec.handle(msg, arrived)
                except (ValueError, ProtoError) as e:  # a message ROS cannot carry
                    rec.bad += 1
                    log.warning("%s message not recorded: %s", s, e)
                rec.flush_map(time.time())
        finally:
            for sub in subs:
                try:
                    sub.undeclare()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
            while True:  # what arrived before the subscribers went
                try:
                    s, msg, arrived = inbox.get_nowait()
                except queue.Empty:
                    break
                try:
                    rec.handle(msg, arrived)
                except (ValueError, ProtoError):
                    rec.bad += 1
            rec.flush_map(time.time(), force=True)
            out.finish()
    return {
        "out": str(path),
        "drone": d,
        "seconds": round(time.monotonic() - t0, 3),
        "messages": dict(sorted(out.counts.items())),
        "maps": rec.maps_written,
        "map_version": rec.map.version,
        "dropped_queue_full": dropped[0],
        "undecodable": dropped[1],
        "not_recorded": rec.bad,
    }


def main_record(argv: list[str] | None = None) -> int:
    """``vgf record OUT.mcap DRONE [options]``; 0 when the file was written."""
    cfg = parse_config(RecordConfig, argv, prog="vgf record", description=(__doc__ or "").split("\n")[0])
    setup_logging("record", cfg.drone)
    rc = RuntimeConfig(
        service="record",
        drone_id=cfg.drone,
        mode="client",
        connect=[cfg.connect] if cfg.connect else [],
        zenoh_config=cfg.zenoh_config or None,
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(rc)
    try:
        result = record(cfg, session, stop)
    except OSError as e:
        print(f"vgf record: {e}", file=sys.stderr)
        return 2
    finally:
        session.close()
    if cfg.json:
        print(json.dumps(result), flush=True)
    else:
        counts = ", ".join(f"{t} {n}" for t, n in result["messages"].items()) or "no messages"
        print(f"wrote {result['out']}: {counts}; map version {result['map_version']}", flush=True)
    return 0
