"""``vgf replay LOG``: a ROS 2 bag's camera and poses as a drone's Frames and Poses over Zenoh.

::

    vgf replay flight.mcap --drone d1 --prior city.tif --goal 120 -40 20      # at the recorded rate
    vgf replay flight_bag/ --rate 2.0                                         # twice as fast
    vgf replay flight.mcap --as-fast-as-possible --prior city.tif             # each frame once mapped
    vgf replay flight.mcap --image-topic /cam/image_raw/compressed --pose-topic /odom \\
        --camera.mount pitch --camera.pitch-deg 45 --world.offset 0 0 -12

The bag (a rosbag2 folder, or its ``.mcap`` / ``.db3`` file) is read with rosbags; its camera topic
(``sensor_msgs/Image`` or ``CompressedImage``), ``CameraInfo`` and pose topic (``PoseStamped``,
``Odometry`` or ``PoseWithCovarianceStamped``) are found by type unless named. Each image becomes one
``Frame`` on ``vgf/<drone>/camera/frame`` with the pose interpolated at its stamp, the camera mount of
``--camera.mount`` and the frame conventions of :mod:`services.logtools.frames`; each Frame is followed by
the drone's ``Pose`` on ``vgf/<drone>/pose``. Frames go out at the recorded rate times ``--rate``, or with
``--as-fast-as-possible`` one at a time, the next as soon as the mapper's tile (or SLAM's keypoints)
names the last one. A prior (GeoTIFF or the mapper's ``.npz``) and a goal are put reliably and re-sent
until the mapper's ``MapInfo`` (the planner's ``Path``) confirms them; the replay waits for the prior's
confirmation before the first frame. See ``docs/LOGS.md``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import zenoh
from tqdm import tqdm

from common.configcli import parse_config
from common.geotiff import check_metric_crs, read_geotiff
from proto import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Image,
    Intrinsics,
    Keypoints,
    MapInfo,
    Pose,
    ProtoError,
    decode,
    encode,
    encode_image,
    keys,
)
from proto import Path as PathMsg
from proto.keys import validate_drone_id
from services.logtools.bag import Bag, BagError, BagImage, CameraModel
from services.logtools.frames import ENU_T_NED, heading, mount_transform, ned_to_enu
from services.runtime.config import DEFAULT_ROUTER, RuntimeConfig, open_session
from services.runtime.delivery import Unconfirmed, declare_publisher
from services.runtime.log import setup_logging

log = logging.getLogger("vgf.replay")


@dataclass
class CameraConfig:
    """Where the camera sits on the drone, and what is sent of its images."""

    mount: Literal["auto", "tf", "pitch", "pose"] = "auto"
    """How the camera sits on the posed body: "tf" = the bag's /tf_static from the body frame to the
    image's frame_id; "pitch" = looking forward, pitch_deg below the body's x axis, at xyz; "pose" = the
    poses are those of the camera's optical frame itself; "auto" = tf when /tf_static connects the two
    frames, pose when the pose's child frame is the image's, else pitch."""
    body_frame: str = "base_link"
    """The posed body's frame: for "tf" when the pose topic names none (PoseStamped), and the frame
    whose pose /tf gives."""
    pitch_deg: float = 30.0
    """"pitch": the camera's tilt below the body's forward axis, degrees (the simulator flies 30)."""
    xyz: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """"pitch": the camera's position in the body frame (x forward, y left, z up), metres."""
    intrinsics: list[float] = field(default_factory=list)
    """fx fy cx cy (pixels, of the recorded image size) when the bag has no CameraInfo."""
    undistort: bool = True
    """Undistort images whose CameraInfo has distortion (plumb_bob, rational_polynomial, equidistant)."""
    image_size: int = 224
    """Side of the square image sent, pixels (the mapper's input; intrinsics scaled to match); 0 = as
    recorded (the mapper resizes it itself)."""
    jpeg_quality: int = 90
    """Quality of the JPEG sent when an image is re-encoded."""

    def __post_init__(self) -> None:
        if len(self.xyz) != 3:
            raise ValueError(f"camera.xyz: three numbers (x y z metres), got {self.xyz}")
        if self.intrinsics and len(self.intrinsics) != 4:
            raise ValueError(f"camera.intrinsics: four numbers (fx fy cx cy), got {self.intrinsics}")
        if self.intrinsics and not (self.intrinsics[0] > 0 and self.intrinsics[1] > 0):
            raise ValueError(f"camera.intrinsics: fx and fy must be > 0, got {self.intrinsics}")
        if not -90.0 <= self.pitch_deg <= 90.0:
            raise ValueError(f"camera.pitch_deg must be in [-90, 90], got {self.pitch_deg}")
        if self.image_size < 0 or 0 < self.image_size < 16 or self.image_size > 4096:
            raise ValueError(f"camera.image_size: 0 or 16-4096 pixels, got {self.image_size}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"camera.jpeg_quality must be in 1-100, got {self.jpeg_quality}")


@dataclass
class WorldConfig:
    """How the log's world frame becomes the project's (x east, y north, z up, ground at 0)."""

    convention: Literal["enu", "ned"] = "enu"
    """The log's world: "enu" (REP 105 map / odom, FLU body) or "ned" (PX4 style, FRD body)."""
    offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """Added to every position after the conversion, metres east, north, up: puts the log's world on
    the prior's (e.g. 0 0 12 for a log whose z = 0 is the take-off point 12 m above the ground)."""

    def __post_init__(self) -> None:
        if len(self.offset) != 3 or not all(math.isfinite(v) for v in self.offset):
            raise ValueError(f"world.offset: three finite numbers (east north up metres), got {self.offset}")


@dataclass(kw_only=True)
class ReplayConfig:
    """``vgf replay LOG``: publish a ROS 2 bag's camera and poses as a drone's Frames and Poses."""

    log: str = field(metadata={"positional": True})
    """The bag: a rosbag2 folder, or its .mcap / .db3 file."""
    drone: str = "d1"
    """The drone id the frames are published for (the <drone> of the keys)."""
    image_topic: str = ""
    """Camera topic (sensor_msgs/Image or CompressedImage); empty = found by type."""
    info_topic: str = ""
    """CameraInfo topic; empty = the one beside the image topic."""
    pose_topic: str = ""
    """Pose topic (PoseStamped, Odometry, PoseWithCovarianceStamped, or /tf); empty = found by type, else
    /tf."""
    tf_world_frame: str = ""
    """Poses from /tf: the world frame the body (camera.body_frame) is posed in; empty = the root of the
    body's transform tree (map, or odom without one)."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    rate: float = 1.0
    """Speed: 1.0 = the recorded rate, 2.0 = twice as fast."""
    as_fast_as_possible: bool = False
    """Send each frame as soon as the last one is acknowledged (--ack), ignoring the recorded rate."""
    ack: Literal["auto", "tile", "keypoints"] = "auto"
    """What acknowledges a frame: the mapper's tile naming it, or SLAM's keypoints; auto = the tile when
    a mapper is up (falling back to keypoints while it has no map), else the keypoints."""
    ack_timeout_s: float = 10.0
    """--as-fast-as-possible: go on without the acknowledgement after this many seconds."""
    start_s: float = 0.0
    """Skip the first seconds of the bag."""
    duration_s: float = 0.0
    """Replay this many seconds of the bag (0 = to the end)."""
    every: int = 1
    """Send every n-th image only."""
    max_pose_gap_s: float = 0.2
    """An image more than this from any pose (or in a hole of the pose topic) is skipped."""
    stamps: Literal["now", "log"] = "now"
    """Frame stamps: "now" = the time they are sent (latencies stay meaningful), "log" = the recorded."""
    prior: str = ""
    """Prior map to send first: a GeoTIFF (.tif) or the mapper's .npz (heights, origin or x0/y0, res)."""
    prior_id: int | None = None
    """The prior's id (default: from its content, so a second replay keeps the mapper's map)."""
    goal: list[float] = field(default_factory=list)
    """Goal x y z (metres, world frame) to send to the planner."""
    goal_id: int = 1
    resend_s: float = 1.0
    """Re-send the prior and the goal this often until confirmed."""
    wait_s: float = 30.0
    """How long to wait for the services (a frame subscriber, the prior's confirmation)."""
    linger_s: float = 3.0
    """After the last frame, wait up to this long for its acknowledgement and the goal's confirmation."""
    progress: bool = True
    """Show a progress bar on stderr."""
    json: bool = False
    """Print the result as one JSON line."""
    connect: str = DEFAULT_ROUTER
    """Router endpoint to join (client mode)."""
    zenoh_config: str = ""
    """Zenoh json5 file (credentials, TLS) instead of --connect."""

    def __post_init__(self) -> None:
        validate_drone_id(self.drone)
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"rate must be > 0, got {self.rate}")
        if self.goal and len(self.goal) != 3:
            raise ValueError(f"goal: three numbers (x y z metres), got {self.goal}")
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        for name in ("ack_timeout_s", "resend_s", "wait_s", "max_pose_gap_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("start_s", "duration_s", "linger_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


# =====================================================================================================
# Bag images -> Frames and Poses (pure: no Zenoh)
# =====================================================================================================


def load_prior(path: str | Path, drone: str, prior_id: int | None = None) -> HeightMap:
    """A prior ``HeightMap`` from a GeoTIFF or an ``.npz`` (``heights``, ``origin`` or ``x0``/``y0``,
    ``res``, optional ``confidence`` and ``crs``; the format ``vgf map get --npz`` writes), with the
    file's CRS (refused unless in metres, :func:`common.geotiff.check_metric_crs`). ``prior_id``
    defaults to a hash of the heights (the same file always gets the same id)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"prior file not found: {p}")
    conf = None
    crs = ""
    if p.suffix.lower() in (".tif", ".tiff"):
        g = read_geotiff(str(p))
        heights, origin, res, crs = g.heights, g.origin, g.res, g.crs
    else:
        with np.load(p, allow_pickle=False) as z:
            if "heights" not in z or "res" not in z:
                raise ValueError(f"{p}: a prior npz needs 'heights' and 'res' (has {sorted(z.files)})")
            heights = z["heights"]
            if "origin" in z:
                o = z["origin"].astype(np.float64).reshape(-1)
                origin = (float(o[0]), float(o[1]))
            elif "x0" in z and "y0" in z:
                origin = (float(z["x0"]), float(z["y0"]))
            else:
                raise ValueError(f"{p}: a prior npz needs 'origin' or 'x0'/'y0'")
            res = float(z["res"])
            conf = z["confidence"] if "confidence" in z else None
            crs = str(z["crs"]) if "crs" in z else ""
    check_metric_crs(crs)
    h = np.asarray(heights, dtype=np.float32)
    if conf is None:
        conf = np.isfinite(h).astype(np.float32)
    if prior_id is None:
        digest = hashlib.blake2b(np.ascontiguousarray(h).tobytes(), digest_size=8).digest()
        prior_id = int.from_bytes(digest, "little") >> 1
    return HeightMap(
        drone_id=drone,
        version=0,
        x0=origin[0],
        y0=origin[1],
        res=res,
        heights=h,
        confidence=np.asarray(conf, dtype=np.float32),
        prior_id=prior_id,
        crs=crs or None,
    )


class FrameMaker:
    """Turns the bag's images into Frames and Poses of one drone (``make``), with the bag's poses,
    camera model and mount (``CameraConfig``) and the world conversion (``WorldConfig``)."""

    def __init__(self, cfg: ReplayConfig, bag: Bag) -> None:
        self.cfg = cfg
        self.bag = bag
        if bag.poses is None or len(bag.poses.track) == 0:
            raise BagError("the bag has no poses (PoseStamped, Odometry or PoseWithCovarianceStamped)")
        self.poses = bag.poses
        cam = bag.camera
        if cam is None:
            if not cfg.camera.intrinsics:
                raise BagError("the bag has no CameraInfo: give --camera.intrinsics fx fy cx cy")
            fx, fy, cx, cy = cfg.camera.intrinsics
            cam = CameraModel(0, 0, np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]))
        self.camera_model = cam
        self.mounts: dict[str, tuple[str, np.ndarray]] = {}
        """image frame_id -> (how, body_T_camera)."""

    def mount(self, image_frame: str) -> tuple[str, np.ndarray]:
        """``(how, body_T_camera)`` for images of ``image_frame`` (how: tf, pitch or pose)."""
        if image_frame in self.mounts:
            return self.mounts[image_frame]
        c = self.cfg.camera
        body = self.poses.child_frame_id or c.body_frame
        how = c.mount
        T = None
        if how in ("auto", "tf") and image_frame:
            T = self.bag.static.lookup(body, image_frame)
            if T is not None:
                how = "tf"
            elif how == "tf":
                raise BagError(f"--camera.mount tf: /tf_static does not connect {body!r} to {image_frame!r}")
        if how == "auto":
            same = image_frame and self.poses.child_frame_id.lstrip("/") == image_frame.lstrip("/")
            how = "pose" if same else "pitch"
        if how == "pose":
            T = np.eye(4)
        elif how == "pitch":
            T = mount_transform(math.radians(c.pitch_deg), (c.xyz[0], c.xyz[1], c.xyz[2]))
        assert T is not None
        log.info(
            "camera %r on body %r: mount %s, body_T_camera %s", image_frame, body, how, T.round(3).tolist()
        )
        self.mounts[image_frame] = (how, T)
        return how, T

    def camera_pose(self, t: float, image_frame: str) -> tuple[np.ndarray, np.ndarray] | None:
        """``(world_T_camera, drone_pose [x, y, z, yaw])`` in the project's world at ``t``, or None when the
        bag has no pose near ``t``."""
        P = self.poses.track.at(t, self.cfg.max_pose_gap_s)
        if P is None:
            return None
        how, body_T_cam = self.mount(image_frame)
        ned = self.cfg.world.convention == "ned"
        off = np.asarray(self.cfg.world.offset, dtype=np.float64)
        if how == "pose":  # the poses are the optical frame's: only the world changes
            W_T_cam = ENU_T_NED @ P if ned else P.copy()
            W_T_cam[:3, 3] += off
            yaw = heading(W_T_cam[:3, :3], axis=2)
            pos = W_T_cam[:3, 3]
        else:
            W_T_body = ned_to_enu(P) if ned else P.copy()
            W_T_body[:3, 3] += off
            W_T_cam = W_T_body @ body_T_cam
            yaw = heading(W_T_body[:3, :3], axis=0)
            pos = W_T_body[:3, 3]
        # re-orthonormalise (interpolation and float32 quaternions leave ~1e-7 errors)
        u, _, vt = np.linalg.svd(W_T_cam[:3, :3])
        W_T_cam[:3, :3] = u @ vt
        return W_T_cam, np.array([pos[0], pos[1], pos[2], yaw], dtype=np.float64)

    def image(self, img: BagImage) -> tuple[Image, Intrinsics]:
        """The image to send (``camera.image_size``, undistorted) and its intrinsics."""
        c = self.cfg.camera
        cam = (
            self.camera_model.scaled_to(img.width, img.height)
            if self.camera_model.width
            else self.camera_model
        )
        side = c.image_size
        resize = side > 0 and (img.width, img.height) != (side, side)
        undistort = c.undistort and cam.distorted
        if img.jpeg is not None and not resize and not undistort:
            out = Image(encoding="jpeg", width=img.width, height=img.height, data=img.jpeg)
        else:
            rgb = img.pixels()
            if undistort:
                rgb = cam.undistort(rgb)
            if resize:
                shrink = img.width > side or img.height > side
                interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
                rgb = np.asarray(cv2.resize(rgb, (side, side), interpolation=interp))
                cam = CameraModel(img.width, img.height, cam.K).scaled_to(side, side)
            out = encode_image(np.ascontiguousarray(rgb), "jpeg", jpeg_quality=c.jpeg_quality)
        K = cam.K
        return out, Intrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]))

    def make(self, img: BagImage, seq: int, stamp: float, session: int) -> tuple[Frame, Pose] | None:
        """The Frame and Pose of ``img`` (None: no pose near its stamp)."""
        got = self.camera_pose(img.t, img.frame_id or self.camera_model.frame_id)
        if got is None:
            return None
        W_T_cam, dp = got
        image, intr = self.image(img)
        d = self.cfg.drone
        frame = Frame(
            drone_id=d,
            seq=seq,
            stamp=stamp,
            image=image,
            intrinsics=intr,
            world_T_camera=W_T_cam,
            drone_pose=dp,
            session=session,
        )
        pose = Pose(
            drone_id=d,
            seq=seq,
            x=float(dp[0]),
            y=float(dp[1]),
            z=float(dp[2]),
            yaw=float(dp[3]),
            stamp=stamp,
            session=session,
        )
        return frame, pose


# =====================================================================================================
# Publishing over Zenoh
# =====================================================================================================


class Acks:
    """What the services said about the replayed frames: the frames each stream named (by seq and stamp)
    and the newest map; thread-safe (filled from Zenoh callbacks)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.sent: dict[int, float] = {}
        """seq -> stamp of every frame sent."""
        self.named: dict[str, set[int]] = {"tile": set(), "keypoints": set()}
        self.tiles = 0
        self.map_version = -1
        self.keypoints = 0
        self.paths = 0
        self.last_path: PathMsg | None = None
        self.no_map = False

    def note(self, stream: str, seq: int | None, stamp: float | None) -> None:
        with self.lock:
            if seq is not None and self.sent.get(seq) == stamp:
                self.named[stream].add(seq)


class Replayer:
    """Publishes a bag's frames over a Zenoh session (``run``), sends the prior and the goal."""

    def __init__(self, cfg: ReplayConfig, session: zenoh.Session) -> None:
        self.cfg = cfg
        self.session = session
        d = cfg.drone
        self.acks = Acks()
        self.pending = Unconfirmed(cfg.resend_s)
        self.confirmed: dict[str, float] = {}
        self.prior: HeightMap | None = load_prior(cfg.prior, d, cfg.prior_id) if cfg.prior else None
        self.goal = (
            Goal(drone_id=d, goal_id=cfg.goal_id, x=cfg.goal[0], y=cfg.goal[1], z=cfg.goal[2])
            if cfg.goal
            else None
        )
        self._prior_wanted = threading.Event()
        self.session_id = int(time.time() * 1000)
        self.pub_frame = declare_publisher(session, keys.frame_key(d))
        self.pub_pose = declare_publisher(session, keys.pose_key(d))
        self.pub_prior = declare_publisher(session, keys.prior_key(d))
        self.pub_goal = declare_publisher(session, keys.goal_key(d))
        self.stop = threading.Event()
        self._subs = [
            session.declare_subscriber(keys.update_key(d), self._on_tile),
            session.declare_subscriber(keys.keypoints_key(d), self._on_keypoints),
            session.declare_subscriber(keys.info_key(d), self._on_info),
            session.declare_subscriber(keys.path_key(d), self._on_path),
        ]

    # ------------------------------------------------------------------ callbacks (Zenoh threads)
    @staticmethod
    def _decoded(sample: zenoh.Sample, msg_type: Any) -> Any:
        try:
            return decode(sample.payload.to_bytes(), msg_type)
        except ProtoError:
            return None

    def _on_tile(self, sample: zenoh.Sample) -> None:
        t = self._decoded(sample, HeightMapTile)
        if t is None:
            return
        with self.acks.lock:
            self.acks.tiles += 1
            self.acks.map_version = max(self.acks.map_version, t.version)
        self.acks.note("tile", t.frame_seq, t.frame_stamp)

    def _on_keypoints(self, sample: zenoh.Sample) -> None:
        k = self._decoded(sample, Keypoints)
        if k is None:
            return
        with self.acks.lock:
            self.acks.keypoints += 1
        self.acks.note("keypoints", k.frame_seq, k.stamp)

    def _on_info(self, sample: zenoh.Sample) -> None:
        info = self._decoded(sample, MapInfo)
        if info is None:
            return
        self.acks.no_map = info.state == "no-map"
        if self.prior is None:
            return
        if info.state == "mapping" and info.prior_id == self.prior.prior_id:
            if self.pending.confirm("prior"):
                self.confirmed.setdefault("prior", time.monotonic())
        elif "prior" not in self.pending.pending():
            self._prior_wanted.set()  # the mapper lost our prior (restart): the loop sends it again

    def _on_path(self, sample: zenoh.Sample) -> None:
        p = self._decoded(sample, PathMsg)
        if p is None:
            return
        with self.acks.lock:
            self.acks.paths += 1
            self.acks.last_path = p
        if self.goal is not None and p.goal_id == self.goal.goal_id and self.pending.confirm("goal"):
            self.confirmed.setdefault("goal", time.monotonic())

    # ------------------------------------------------------------------ sending
    def send_state(self) -> None:
        if self.prior is not None:
            data = encode(self.prior)
            self.pending.send("prior", lambda: self.pub_prior.put(data))
        if self.goal is not None:
            gdata = encode(self.goal)
            self.pending.send("goal", lambda: self.pub_goal.put(gdata))

    def tick(self) -> None:
        if self._prior_wanted.is_set() and self.prior is not None:
            self._prior_wanted.clear()
            data = encode(self.prior)
            self.pending.send("prior", lambda: self.pub_prior.put(data))
        self.pending.tick()

    def _wait(self, pred: Any, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline or self.stop.is_set():
                return bool(pred())
            self.tick()
            time.sleep(0.02)
        return True

    def _alive(self, service: str) -> bool:
        replies = self.session.liveliness().get(f"vgf/alive/{service}/**", timeout=1.0)
        return any(r.ok is not None for r in replies)

    def _acked(self, stream: str, seq: int) -> bool:
        """Frame ``seq`` named by ``stream`` (by SLAM's keypoints instead while the mapper, chosen by
        ``--ack auto``, says it has no map for the drone)."""
        with self.acks.lock:
            named = self.acks.named
            if seq in named[stream]:
                return True
            fallback = stream == "tile" and self.cfg.ack == "auto" and self.acks.no_map
            return fallback and seq in named["keypoints"]

    def ack_stream(self) -> str:
        """The stream that acknowledges frames (``--ack``)."""
        if self.cfg.ack != "auto":
            return self.cfg.ack
        return "tile" if self.prior is not None or self._alive("mapper") else "keypoints"

    def run(self, bag: Bag) -> dict[str, Any]:
        """Replay the bag; returns the counts (``frames``, ``acked``, ``skipped_no_pose``, ...)."""
        cfg = self.cfg
        t_start = time.monotonic()
        maker = FrameMaker(cfg, bag)
        result: dict[str, Any] = {"drone": cfg.drone, "log": cfg.log, "images": bag.n_images}
        if not self._wait(
            lambda: bool(getattr(self.pub_frame.matching_status, "matching", False)), cfg.wait_s
        ):
            raise TimeoutError(f"no subscriber for {keys.frame_key(cfg.drone)} within {cfg.wait_s:.0f} s")
        self.send_state()
        if self.prior is not None and not self._wait(lambda: "prior" in self.confirmed, cfg.wait_s):
            log.warning("the mapper has not confirmed the prior within %.0f s: replaying anyway", cfg.wait_s)
        ack = self.ack_stream() if cfg.as_fast_as_possible else "none"
        result["ack"] = ack
        n_sent = n_acked = no_pose = bad = 0
        seq = 0
        first_log: float | None = None
        wall0 = time.monotonic()
        end = cfg.start_s + cfg.duration_s if cfg.duration_s else math.inf
        bar = tqdm(total=bag.n_images, unit="img", file=sys.stderr, disable=not cfg.progress, desc=cfg.drone)
        try:
            for i, img in enumerate(bag.images(cfg.start_s, end)):
                bar.update(1)
                if self.stop.is_set():
                    break
                if i % cfg.every:
                    continue
                if not cfg.as_fast_as_possible:  # the recorded rate, times --rate
                    first_log = img.t if first_log is None else first_log
                    due = wall0 + (img.t - first_log) / cfg.rate
                    while (left := due - time.monotonic()) > 0 and not self.stop.is_set():
                        self.tick()
                        time.sleep(min(left, 0.02))
                stamp = time.time() if cfg.stamps == "now" else img.t
                try:
                    made = maker.make(img, seq + 1, stamp, self.session_id)
                except (BagError, ValueError, cv2.error) as e:  # ProtoError is a ValueError
                    bad += 1
                    if bad <= 5:
                        log.warning("image at %.3f s skipped: %s", img.t, e)
                    continue
                if made is None:
                    no_pose += 1
                    continue
                seq += 1
                frame, pose = made
                with self.acks.lock:
                    self.acks.sent[seq] = frame.stamp
                self.pub_frame.put(encode(frame))
                self.pub_pose.put(encode(pose))
                n_sent += 1
                self.tick()
                if cfg.as_fast_as_possible:
                    got = self._wait(lambda q=seq: self._acked(ack, q), cfg.ack_timeout_s)  # type: ignore[misc]
                    n_acked += int(got)
                    if not got:
                        log.warning(
                            "frame %d not acknowledged (%s) within %.1f s", seq, ack, cfg.ack_timeout_s
                        )
                bar.set_postfix(sent=n_sent, map_v=self.acks.map_version, refresh=False)
        finally:
            bar.close()
        replay_s = time.monotonic() - wall0
        # the last frames' answers and the goal's confirmation
        stream = ack if ack != "none" else ("tile" if self.acks.tiles else "keypoints")
        self._wait(
            lambda: (
                (seq == 0 or seq in self.acks.named[stream])
                and (self.goal is None or "goal" in self.confirmed)
            ),
            cfg.linger_s,
        )
        with self.acks.lock:
            a = self.acks
            named_tile, named_kp = len(a.named["tile"]), len(a.named["keypoints"])
            result.update(
                frames=n_sent,
                acked=n_acked if cfg.as_fast_as_possible else None,
                skipped_no_pose=no_pose,
                skipped_bad_image=bad + bag.bad_images,
                frames_mapped=named_tile,
                frames_with_keypoints=named_kp,
                tiles=a.tiles,
                map_version=a.map_version,
                paths=a.paths,
                last_path_status=a.last_path.status if a.last_path is not None else None,
            )
        result.update(
            replay_s=round(replay_s, 3),
            total_s=round(time.monotonic() - t_start, 3),
            prior_confirmed="prior" in self.confirmed if self.prior is not None else None,
            goal_confirmed="goal" in self.confirmed if self.goal is not None else None,
            mounts={k: v[0] for k, v in maker.mounts.items()},
            session=self.session_id,
        )
        return result

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass


def main_replay(argv: list[str] | None = None) -> int:
    """``vgf replay LOG [options]``; prints a summary (or ``--json``) and returns 0, 1 when no frame went
    out (no service subscribed within ``--wait-s``, or no image had a pose), 2 on a bad bag or option."""
    cfg = parse_config(ReplayConfig, argv, prog="vgf replay", description=(__doc__ or "").split("\n")[0])
    setup_logging("replay", cfg.drone)
    rc = RuntimeConfig(
        service="replay",
        drone_id=cfg.drone,
        mode="client",
        connect=[cfg.connect] if cfg.connect else [],
        zenoh_config=cfg.zenoh_config or None,
    )
    try:
        bag = Bag(cfg.log, cfg.image_topic, cfg.info_topic, cfg.pose_topic)
    except (BagError, OSError, ValueError) as e:
        print(f"vgf replay: {e}", file=sys.stderr)
        return 2
    session = open_session(rc)
    replayer = None
    try:
        with bag:
            bag.load(cfg.camera.body_frame, cfg.tf_world_frame)
            replayer = Replayer(cfg, session)
            stop = replayer.stop
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
            result = replayer.run(bag)
    except TimeoutError as e:  # no service to send to
        print(f"vgf replay: {e}", file=sys.stderr)
        return 1
    except (BagError, OSError, ValueError) as e:
        print(f"vgf replay: {e}", file=sys.stderr)
        return 2
    finally:
        if replayer is not None:
            replayer.close()
        session.close()
    if cfg.json:
        print(json.dumps(result), flush=True)
    else:
        print(
            f"replayed {result['frames']} frames of {result['images']} images to {cfg.drone} in "
            f"{result['replay_s']:.1f} s ({result['skipped_no_pose']} without a pose); "
            f"{result['frames_mapped']} mapped, map version {result['map_version']}, {result['paths']} paths",
            flush=True,
        )
    return 0 if result["frames"] else 1
