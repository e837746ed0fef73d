"""Reading a ROS 2 bag (rosbag2, MCAP or sqlite3 storage) for ``vgf replay``: which topics, their poses,
camera intrinsics, static transforms and images, as plain numpy (no Zenoh here).

Messages are deserialised by rosbags (:class:`rosbags.highlevel.AnyReader`) with the type definitions
the bag carries, falling back to the ROS 2 Humble type store for bags without them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from services.logtools.frames import PoseTrack, StaticTransforms, pose_matrix

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
"""Camera image types (a camera's compressed twin is preferred to its raw topic)."""
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
"""Pose types, the preferred one first."""
TF = "/tf"
TF_STATIC = "/tf_static"
TF_TYPE = "tf2_msgs/msg/TFMessage"
SLOW_EDGE_GAP_S = 5.0
"""/tf poses: how far a transform above the body's own (``map -> odom``, often 1 Hz or slower) may be
from the time it is wanted at, seconds."""

log = logging.getLogger("vgf.replay")

RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3}
"""``sensor_msgs/Image`` encodings replayed (8-bit colour or grey); others are refused."""


class BagError(ValueError):
    """The bag cannot be replayed as asked (no such topic, an ambiguous choice, an unknown encoding)."""


@dataclass
class Topics:
    """The topics a replay reads (empty = none)."""

    image: str
    image_type: str
    info: str = ""
    pose: str = ""
    """A pose topic, or ``/tf`` (the body's pose through the transform tree)."""
    pose_type: str = ""
    tf_static: bool = False


def _pick(kind: str, found: list[tuple[str, str]], types: tuple[str, ...]) -> tuple[str, str]:
    """The one topic of ``found`` [(topic, type)] of the first type in ``types`` that has any; several of
    that type = ambiguous."""
    for t in types:
        cands = [f for f in found if f[1] == t]
        if len(cands) == 1:
            return cands[0]
        if len(cands) > 1:
            names = ", ".join(f[0] for f in cands)
            raise BagError(f"several {kind} topics ({names}): choose one with --{kind}-topic")
    return "", ""


def _info_beside(image: str, found: list[tuple[str, str]]) -> tuple[str, str]:
    """The CameraInfo of camera topic ``image``: the one whose namespace holds ``image`` (the deepest
    when several do, ``/cam/camera_info`` for ``/cam/image_raw/compressed``), else the bag's only one."""
    infos = [f for f in found if f[1] == INFO_TYPE]
    beside = [f for f in infos if image.startswith(f[0].rsplit("/", 1)[0] + "/")]
    if beside:
        return max(beside, key=lambda f: len(f[0].rsplit("/", 1)[0]))
    return _pick("info", infos, (INFO_TYPE,))


def select_topics(available: dict[str, str], image: str = "", info: str = "", pose: str = "") -> Topics:
    """The topics to replay from ``available`` (topic -> message type): the ones named, else found by
    type (module constants): the only camera (a raw topic with a ``<topic>/compressed`` twin counts as
    that twin), its CameraInfo beside it, the only pose topic of the first pose type present, else
    ``/tf``."""

    def named(topic: str, kind: str, types: tuple[str, ...]) -> tuple[str, str]:
        if topic not in available:
            have = ", ".join(f"{t} ({m})" for t, m in sorted(available.items()))
            raise BagError(f"no topic {topic!r} in the bag; it has: {have}")
        if available[topic] not in types:
            raise BagError(f"--{kind}-topic {topic}: type {available[topic]}, expected one of {list(types)}")
        return topic, available[topic]

    items = sorted(available.items())
    if image:
        img, img_t = named(image, "image", IMAGE_TYPES)
    else:  # a raw camera with its compressed twin (image_transport's <topic>/compressed) is one camera
        cams = [
            (t, m)
            for t, m in items
            if m in IMAGE_TYPES and available.get(t + "/compressed") != IMAGE_TYPES[0]
        ]
        if len(cams) > 1:
            names = ", ".join(t for t, _ in cams)
            raise BagError(f"several image topics ({names}): choose one with --image-topic")
        img, img_t = cams[0] if cams else ("", "")
    if not img:
        raise BagError("the bag has no sensor_msgs/Image or CompressedImage topic")
    inf = named(info, "info", (INFO_TYPE,))[0] if info else _info_beside(img, items)[0]
    pos, pos_t = named(pose, "pose", (*POSE_TYPES, TF_TYPE)) if pose else _pick("pose", items, POSE_TYPES)
    if not pos and available.get(TF) == TF_TYPE:
        pos, pos_t = TF, TF_TYPE  # no pose topic: the body's pose from /tf
    return Topics(img, img_t, inf, pos, pos_t, available.get(TF_STATIC) == TF_TYPE)


def stamp_s(header: Any, log_time_ns: int) -> float:
    """A message's time, seconds: its header stamp, or the time it was logged when the stamp is 0."""
    t = float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)
    return t if t > 0 else 1e-9 * log_time_ns


@dataclass
class CameraModel:
    """A ``sensor_msgs/CameraInfo``: the pinhole ``K`` and the distortion of images ``width x height``."""

    width: int
    height: int
    K: np.ndarray
    """float64 (3, 3)."""
    distortion_model: str = ""
    D: np.ndarray = field(default_factory=lambda: np.zeros(0))
    frame_id: str = ""

    @property
    def distorted(self) -> bool:
        return bool(self.D.size) and bool(np.any(np.abs(self.D) > 0))

    @classmethod
    def from_msg(cls, msg: Any) -> CameraModel:
        K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise BagError(
                f"CameraInfo of {msg.header.frame_id!r} has no focal length (K = {K.ravel().tolist()})"
            )
        return cls(
            width=int(msg.width),
            height=int(msg.height),
            K=K,
            distortion_model=str(msg.distortion_model),
            D=np.asarray(msg.d, dtype=np.float64).reshape(-1),
            frame_id=str(msg.header.frame_id),
        )

    def scaled_to(self, width: int, height: int) -> CameraModel:
        """The model of the same camera at another image size (binning, a resize)."""
        if (width, height) == (self.width, self.height) or not (self.width and self.height):
            return self
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return CameraModel(width, height, K, self.distortion_model, self.D, self.frame_id)

    def undistort(self, rgb: np.ndarray) -> np.ndarray:
        """The image as the pinhole ``K`` would see it (same size, same ``K``); unchanged if undistorted.

        ``plumb_bob`` / ``rational_polynomial`` with :func:`cv2.undistort`, ``equidistant`` with
        :func:`cv2.fisheye.undistortImage`; another model raises BagError."""
        if not self.distorted:
            return rgb
        model = self.distortion_model.lower()
        if model in ("plumb_bob", "rational_polynomial", ""):
            return np.asarray(cv2.undistort(rgb, self.K, self.D))
        if model in ("equidistant", "fisheye"):
            return np.asarray(cv2.fisheye.undistortImage(rgb, self.K, self.D[:4], Knew=self.K))
        raise BagError(f"camera distortion model {self.distortion_model!r} is not supported")


@dataclass
class BagImage:
    """One camera image of the bag."""

    t: float
    """Seconds (header stamp, or log time)."""
    log_ns: int
    """The time it was logged, nanoseconds."""
    frame_id: str
    width: int
    height: int
    rgb: np.ndarray | None = None
    """uint8 (H, W, 3), or None when ``jpeg`` holds the image."""
    jpeg: bytes | None = None
    """The JPEG file bytes of a CompressedImage (decoded lazily: :meth:`pixels`)."""

    def pixels(self) -> np.ndarray:
        """uint8 (H, W, 3) RGB."""
        if self.rgb is not None:
            return self.rgb
        assert self.jpeg is not None
        bgr = cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise BagError(f"image at {self.t:.3f} s does not decode")
        return np.ascontiguousarray(bgr[:, :, ::-1])


def raw_rgb(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` as uint8 (H, W, 3) RGB (8-bit encodings of :data:`RAW_CHANNELS`)."""
    enc = str(msg.encoding)
    ch = RAW_CHANNELS.get(enc)
    if ch is None:
        raise BagError(
            f"image encoding {enc!r} is not replayed (8-bit colour or grey only: {list(RAW_CHANNELS)})"
        )
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if step < w * ch or data.size < h * step:
        raise BagError(f"image {w}x{h} {enc}: step {step} / {data.size} bytes are too few")
    img = data[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if ch == 1:
        img = np.repeat(img, 3, axis=2)
    elif enc.startswith("bgr"):
        img = img[:, :, 2::-1]
    else:
        img = img[:, :, :3]
    return np.ascontiguousarray(img)


def compressed(msg: Any, t: float, log_ns: int) -> BagImage:
    """A ``sensor_msgs/CompressedImage`` (JPEG kept as bytes, PNG decoded)."""
    data = bytes(msg.data)
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise BagError(f"compressed depth images ({msg.format!r}) are not camera images")
    frame = str(msg.header.frame_id)
    if data.startswith(b"\xff\xd8\xff"):
        h, w = _jpeg_size(data)
        return BagImage(t, log_ns, frame, w, h, jpeg=data)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise BagError(f"compressed image {msg.format!r} at {t:.3f} s does not decode")
    rgb = np.ascontiguousarray(img[:, :, ::-1])
    return BagImage(t, log_ns, frame, rgb.shape[1], rgb.shape[0], rgb=rgb)


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """(height, width) from a JPEG's SOF marker (no decode)."""
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg = int.from_bytes(data[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
        i += 2 + seg
    raise BagError("JPEG without a frame header")


@dataclass
class PoseLog:
    """The pose topic: its track and frames."""

    track: PoseTrack
    frame_id: str
    """The world frame the poses are in."""
    child_frame_id: str
    """What they are the pose of (Odometry's child frame; a PoseStamped names none: empty)."""


def _transform_matrix(tr: Any) -> np.ndarray:
    """float64 (4, 4) ``parent_T_child`` of a ``geometry_msgs/TransformStamped``."""
    t, q = tr.transform.translation, tr.transform.rotation
    return pose_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w))


def tf_poses(
    dynamic: dict[str, tuple[str, PoseTrack]], static: StaticTransforms, body: str, world: str = ""
) -> PoseLog:
    """The poses of ``body`` in ``world`` (empty: the root of its tree) through the ``/tf`` tree:
    ``dynamic`` child -> (parent, track), with the static transforms, at every time of the body's
    nearest moving transform (the edges above it interpolated, :data:`SLOW_EDGE_GAP_S`)."""
    path: list[tuple[str, str]] = []  # (kind, child frame) from the body up
    frame, seen = body, {body}
    while frame != world:
        if frame in dynamic:
            path.append(("dynamic", frame))
            parent = dynamic[frame][0]
        elif frame in static.parent:
            path.append(("static", frame))
            parent = static.parent[frame][0]
        elif not world:
            break  # the root
        else:
            raise BagError(
                f"/tf does not connect {body!r} to {world!r} (frames: {sorted({*dynamic, *static.parent})})"
            )
        if parent in seen:
            raise BagError(f"/tf has a loop through {parent!r}")
        seen.add(parent)
        frame = parent
    moving = [c for kind, c in path if kind == "dynamic"]
    if not moving:
        raise BagError(f"/tf has no moving transform above {body!r}: name the body with --camera.body-frame")
    base = dynamic[moving[0]][1]
    times, poses = [], []
    for t in base.times:
        T = np.eye(4)
        for kind, c in reversed(path):  # world -> ... -> body
            E = static.parent[c][1] if kind == "static" else dynamic[c][1].at(t, SLOW_EDGE_GAP_S)
            if E is None:
                break
            T = T @ E
        else:
            times.append(t)
            poses.append(T)
    return PoseLog(PoseTrack(times, np.array(poses).reshape(-1, 4, 4)), frame, body)


class Bag:
    """An open bag: ``topics``, and after :meth:`load` the ``poses``, ``camera`` and ``static``; then
    :meth:`images` streams the images. A context manager."""

    def __init__(self, path: str | Path, image: str = "", info: str = "", pose: str = "") -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"no bag at {self.path}")
        self.reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        self.reader.open()
        try:
            available = {c.topic: c.msgtype for c in self.reader.connections}
            self.topics = select_topics(available, image, info, pose)
        except Exception:
            self.reader.close()
            raise
        self.poses: PoseLog | None = None
        self.camera: CameraModel | None = None
        self.static = StaticTransforms()
        self.bad_images = 0
        """Images :meth:`images` skipped: an unknown encoding, data too short, a compressed one that does
        not decode."""

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.reader.close()

    def _conns(self, topic: str) -> list[Any]:
        return [c for c in self.reader.connections if c.topic == topic]

    @property
    def n_images(self) -> int:
        return sum(int(c.msgcount) for c in self._conns(self.topics.image))

    @property
    def duration_s(self) -> float:
        return 1e-9 * float(self.reader.duration)

    def load(self, body_frame: str = "base_link", world_frame: str = "") -> None:
        """Read the poses, the first CameraInfo and ``/tf_static`` (everything but the images). Poses from
        ``/tf`` are those of ``body_frame`` in ``world_frame`` (empty: the root of the body's tree)."""
        tp = self.topics
        conns = self._conns(tp.pose) + self._conns(tp.info)
        if tp.tf_static and tp.pose != TF_STATIC:
            conns += self._conns(TF_STATIC)
        times: list[float] = []
        poses: list[np.ndarray] = []
        dynamic: dict[str, tuple[str, list[float], list[np.ndarray]]] = {}
        frame_id = child = ""
        for conn, log_ns, raw in self.reader.messages(connections=conns):
            msg: Any = self.reader.deserialize(raw, conn.msgtype)
            if conn.topic == tp.pose and tp.pose_type == TF_TYPE:
                for tr in msg.transforms:
                    edge = dynamic.setdefault(
                        tr.child_frame_id.lstrip("/"), (tr.header.frame_id.lstrip("/"), [], [])
                    )
                    edge[1].append(stamp_s(tr.header, log_ns))
                    edge[2].append(_transform_matrix(tr))
            elif conn.topic == tp.pose:
                p = msg.pose.pose if conn.msgtype != POSE_TYPES[0] else msg.pose
                T = pose_matrix(
                    (p.position.x, p.position.y, p.position.z),
                    (p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w),
                )
                if not np.all(np.isfinite(T)):
                    continue
                times.append(stamp_s(msg.header, log_ns))
                poses.append(T)
                frame_id = str(msg.header.frame_id)
                child = str(getattr(msg, "child_frame_id", ""))
            elif conn.topic == tp.info and self.camera is None:
                self.camera = CameraModel.from_msg(msg)
            elif conn.topic == TF_STATIC:
                for tr in msg.transforms:
                    self.static.add(tr.header.frame_id, tr.child_frame_id, _transform_matrix(tr))
        if tp.pose_type == TF_TYPE:
            tracks = {
                c: (parent, PoseTrack(t, np.array(T).reshape(-1, 4, 4)))
                for c, (parent, t, T) in dynamic.items()
            }
            self.poses = tf_poses(tracks, self.static, body_frame.lstrip("/"), world_frame.lstrip("/"))
        elif tp.pose:
            self.poses = PoseLog(PoseTrack(times, np.array(poses).reshape(-1, 4, 4)), frame_id, child)

    def images(self, start_s: float = 0.0, end_s: float = math.inf) -> Iterator[BagImage]:
        """The camera images in log order, ``start_s`` .. ``end_s`` seconds after the bag's start (one that
        cannot be read is logged and counted in ``bad_images``)."""
        t0 = int(self.reader.start_time)
        kw: dict[str, int] = {}
        if start_s > 0:
            kw["start"] = t0 + int(start_s * 1e9)
        if math.isfinite(end_s):
            kw["stop"] = t0 + int(end_s * 1e9)
        for conn, log_ns, raw in self.reader.messages(connections=self._conns(self.topics.image), **kw):
            msg: Any = self.reader.deserialize(raw, conn.msgtype)
            t = stamp_s(msg.header, log_ns)
            try:
                if conn.msgtype == "sensor_msgs/msg/CompressedImage":
                    yield compressed(msg, t, log_ns)
                    continue
                rgb = raw_rgb(msg)
            except BagError as e:
                self.bad_images += 1
                if self.bad_images <= 5:
                    log.warning("image at %.3f s skipped: %s", t, e)
                continue
            yield BagImage(t, log_ns, str(msg.header.frame_id), rgb.shape[1], rgb.shape[0], rgb=rgb)
