"""The bridge's pure core: ROS 2 messages (rosbags objects, decoded from CDR by the node) in, project
messages out, and project messages in, ROS 2 messages out. No transport; the node
(:mod:`services.ros2.node`) decodes, routes and publishes.

In (ROS -> project, each returns ``[(vgf key, Message)]``):

* ``CameraInfo``: kept for the images that follow (the newest one counts).
* a pose (``PoseStamped`` / ``Odometry`` in the map frame): kept in a buffer of the last
  :data:`POSE_BUFFER` poses for pairing with images, and published as the drone's ``Pose`` (body x, y,
  z, yaw; with a camera pose, the camera's position and the heading of its forward axis).
* an image (``Image`` / ``CompressedImage``), shrunk to ``camera.max_side`` (:func:`downscale_frame`):
  paired with the buffered pose nearest its stamp (at most
  ``camera.max_pose_dt_s`` apart) and the newest CameraInfo, and published as a ``Frame``. An image
  newer than every pose waits (up to :data:`PENDING_IMAGES` of them) for the pose after it.
* a goal (``PoseStamped`` in the map frame): a ``Goal`` with a new ``goal_id``; re-sent by the node
  until a ``Path`` names it (:attr:`BridgeCore.pending_goal`).

Out (project -> ROS, each returns ``[(ROS topic, type name, rosbags message)]``):

* ``HeightMapTile`` / ``HeightMap``: merged into the drone's whole map; :meth:`BridgeCore.map_outputs`
  gives the GridMap and the OccupancyGrid when it changed (the node calls it at most every
  ``map_period_s``).
* ``Path``: a ``nav_msgs/Path`` (``no-path``: an empty one; ``unchanged``: nothing, the last holds).
* ``Keypoints``: a ``PointCloud2``.

Refusals raise :class:`Refused` with the counter to bump; malformed ROS messages raise
``RosConversionError`` / ``ProtoError``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from common.ros2 import msgs as rm
from proto import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Image,
    Intrinsics,
    Keypoints,
    Message,
    Path,
    Pose,
    decode_image,
    encode_image,
    keys,
)
from services.ros2.config import Ros2Config

POSE_BUFFER = 256
"""Poses kept for pairing with images (a 100 Hz pose stream covers 2.5 s)."""
PENDING_IMAGES = 4
"""Images newer than every pose kept waiting for the next pose."""

T_GRID_MAP = "grid_map_msgs/msg/GridMap"
T_OCCUPANCY = "nav_msgs/msg/OccupancyGrid"
T_PATH = "nav_msgs/msg/Path"
T_POINTS = "sensor_msgs/msg/PointCloud2"
T_IMAGE = "sensor_msgs/msg/Image"
T_COMPRESSED = "sensor_msgs/msg/CompressedImage"
T_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
T_POSE = "geometry_msgs/msg/PoseStamped"
T_ODOMETRY = "nav_msgs/msg/Odometry"

RosOut = tuple[str, str, Any]
"""(fully qualified ROS topic, ROS type name, rosbags message)."""
ProjectOut = list[tuple[str, Message]]


def downscale_frame(frame: Frame, max_side: int) -> Frame:
    """``frame`` with its image shrunk (area interpolation) so that its longer side is ``max_side``
    pixels, intrinsics scaled to match (pixel centres: ``c' = (c + 0.5) s - 0.5``); unchanged when it
    is not larger. A shrunk JPEG stays JPEG (quality 90), anything else becomes rgb8."""
    img = frame.image
    side = max(img.width, img.height)
    if max_side <= 0 or side <= max_side:
        return frame
    w, h = max(1, round(img.width * max_side / side)), max(1, round(img.height * max_side / side))
    sx, sy = w / img.width, h / img.height
    rgb = cv2.resize(decode_image(img), (w, h), interpolation=cv2.INTER_AREA)
    small: Image = encode_image(rgb, "jpeg" if img.encoding == "jpeg" else "rgb8")
    k = frame.intrinsics
    intr = Intrinsics(fx=k.fx * sx, fy=k.fy * sy, cx=(k.cx + 0.5) * sx - 0.5, cy=(k.cy + 0.5) * sy - 0.5)
    return Frame(
        drone_id=frame.drone_id,
        seq=frame.seq,
        image=small,
        intrinsics=intr,
        world_T_camera=frame.world_T_camera,
        stamp=frame.stamp,
        drone_pose=frame.drone_pose,
        session=frame.session,
    )


class Refused(Exception):
    """A well-formed ROS message the bridge cannot use now; ``counter`` names the Status counter."""

    def __init__(self, counter: str, reason: str) -> None:
        super().__init__(reason)
        self.counter = counter
        self.reason = reason


@dataclass
class _StampedPose:
    stamp: float
    T: np.ndarray
    """float64 (4, 4) world_T_<pose frame>."""


class BridgeCore:
    """One drone's bridge state: camera info, pose buffer, counters of ids, the merged map."""

    def __init__(self, cfg: Ros2Config, session: int | None = None) -> None:
        self.cfg = cfg
        assert cfg.runtime.drone_id is not None
        self.drone: str = cfg.runtime.drone_id
        self.session = int(time.time() * 1000) if session is None else session
        """The drone session id put on Frames and Poses (a new bridge start is a new epoch)."""
        cam = cfg.camera
        self.base_T_optical = (
            rm.mount_transform(math.radians(cam.pitch_deg), (cam.offset[0], cam.offset[1], cam.offset[2]))
            if cam.pose_frame == "base"
            else None
        )
        self.camera_info: Any = None
        self.distorted = False
        """The newest CameraInfo has non-zero distortion (not applied: the node warns once)."""
        self.poses: deque[_StampedPose] = deque(maxlen=POSE_BUFFER)
        self.pending: deque[Any] = deque()
        self.frame_seq = 0
        self.pose_seq = 0
        self.next_goal_id = 1
        self.pending_goal: Goal | None = None
        """The last goal put, until a Path names its goal_id."""
        self.map: HeightMap | None = None
        self._map_order: tuple[int, int] = (-1, -1)
        """(epoch, version) of the map held."""
        self.map_dirty = False
        self.counts: dict[str, int] = {}
        """Counters the node adds to the Status (``tiles_stale``, ``maps_stale``, ``frames_without_pose`` of
        waiting images dropped, ``rejected`` / ``bad_messages`` of waiting images that fail later)."""

    def _count(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    # --------------------------------------------------------------------------- ROS -> project
    def _check_frame(self, msg: Any) -> None:
        try:
            rm.check_frame_id(msg, self.cfg.map_frame)
        except rm.RosConversionError as e:
            raise Refused("wrong_frame", str(e)) from e

    def on_camera_info(self, msg: Any) -> ProjectOut:
        """Keep the newest CameraInfo."""
        self.camera_info = msg
        self.distorted = rm.has_distortion(msg)
        return []

    def on_pose(self, msg: Any) -> ProjectOut:
        """Buffer a pose for the images and publish the drone's ``Pose``; then the images waiting for it."""
        self._check_frame(msg)
        T = rm.pose_matrix_from_ros(msg)
        stamp = rm.stamp_from_ros(msg.header.stamp)
        if self.poses and stamp < self.poses[-1].stamp:
            raise Refused("poses_out_of_order", f"pose at {stamp:.3f} s is older than the last one")
        self.poses.append(_StampedPose(stamp, T))
        forward = T[:3, 2] if self.cfg.camera.pose_frame == "optical" else T[:3, 0]
        yaw = math.atan2(float(forward[1]), float(forward[0]))
        pose = Pose(
            drone_id=self.drone,
            seq=self.pose_seq,
            x=float(T[0, 3]),
            y=float(T[1, 3]),
            z=float(T[2, 3]),
            yaw=yaw,
            stamp=stamp,
            session=self.session,
        )
        self.pose_seq += 1
        out: ProjectOut = [(keys.pose_key(self.drone), pose)]
        waiting, self.pending = self.pending, deque()
        for image in waiting:  # a waiting image that fails now must not cost this pose its output
            try:
                out.extend(self.on_image(image))
            except Refused as e:
                self._count("rejected")
                self._count(e.counter)
            except ValueError:  # RosConversionError and ProtoError are ValueErrors
                self._count("rejected")
                self._count("bad_messages")
        return out

    def _camera_pose(self, T: np.ndarray) -> np.ndarray:
        pf = self.cfg.camera.pose_frame
        if pf == "optical":
            return T
        if pf == "link":
            return T @ rm.LINK_T_OPTICAL
        assert self.base_T_optical is not None
        return T @ self.base_T_optical

    def _nearest_pose(self, stamp: float) -> _StampedPose | None:
        best = min(self.poses, key=lambda p: abs(p.stamp - stamp), default=None)
        if best is None or abs(best.stamp - stamp) > self.cfg.camera.max_pose_dt_s:
            return None
        return best

    def on_image(self, msg: Any) -> ProjectOut:
        """A ``Frame`` of an image paired with its pose and the newest CameraInfo (module docstring)."""
        if self.camera_info is None:
            raise Refused("frames_without_camera_info", "no CameraInfo yet")
        stamp = rm.stamp_from_ros(msg.header.stamp)
        pose = self._nearest_pose(stamp)
        if pose is None:
            newest = self.poses[-1].stamp if self.poses else -math.inf
            if newest < stamp:  # poses come in order: the one after this image may still pair with it
                if len(self.pending) >= PENDING_IMAGES:
                    self.pending.popleft()
                    self._count("frames_without_pose")
                self.pending.append(msg)
                return []
            raise Refused(
                "frames_without_pose", f"no pose within {self.cfg.camera.max_pose_dt_s} s of {stamp:.3f}"
            )
        drone_pose = None
        if self.cfg.camera.pose_frame == "base":
            T = pose.T
            drone_pose = np.array([T[0, 3], T[1, 3], T[2, 3], rm.yaw_from_rotation(T[:3, :3])])
        frame = rm.frame_from_ros(
            msg,
            self.camera_info,
            self._camera_pose(pose.T),
            drone_id=self.drone,
            seq=self.frame_seq,
            drone_pose=drone_pose,
            session=self.session,
        )
        self.frame_seq += 1
        return [(keys.frame_key(self.drone), downscale_frame(frame, self.cfg.camera.max_side))]

    def on_goal(self, msg: Any) -> ProjectOut:
        """A ``Goal`` with a new id at the flight altitude (z of the message when above 0)."""
        self._check_frame(msg)
        goal = rm.goal_from_ros(msg, self.drone, self.next_goal_id, self.cfg.flight_altitude)
        self.next_goal_id += 1
        self.pending_goal = goal
        return [(keys.goal_key(self.drone), goal)]

    # --------------------------------------------------------------------------- project -> ROS
    def on_tile(self, tile: HeightMapTile) -> None:
        """Merge a map tile into the whole map (a new grid geometry starts a new map, unknown = NaN)."""
        order = (tile.epoch, tile.version)
        if order < self._map_order:
            self._count("tiles_stale")
            return
        shape = (tile.grid_rows, tile.grid_cols)
        m = self.map
        same = m is not None and m.shape == shape and (m.x0, m.y0, m.res) == (tile.x0, tile.y0, tile.res)
        if m is not None and same:
            heights, conf = m.heights.copy(), m.confidence.copy()
        else:
            heights = np.full(shape, np.nan, np.float32)
            conf = np.zeros(shape, np.float32)
        h, w = tile.heights.shape
        heights[tile.row0 : tile.row0 + h, tile.col0 : tile.col0 + w] = tile.heights
        conf[tile.row0 : tile.row0 + h, tile.col0 : tile.col0 + w] = tile.confidence
        self.map = HeightMap(
            drone_id=self.drone,
            version=tile.version,
            x0=tile.x0,
            y0=tile.y0,
            res=tile.res,
            heights=heights,
            confidence=conf,
            stamp=tile.stamp,
            epoch=tile.epoch,
        )
        self._map_order = order
        self.map_dirty = True

    def on_map(self, hm: HeightMap) -> None:
        """Take a whole map (the mapper's ``map/height`` reply) unless the map held is newer."""
        order = (hm.epoch or 0, hm.version)
        if order < self._map_order:
            self._count("maps_stale")
            return
        self.map = hm
        self._map_order = order
        self.map_dirty = True

    def map_outputs(self) -> list[RosOut]:
        """The GridMap and OccupancyGrid of the map when it changed since the last call, else nothing."""
        if self.map is None or not self.map_dirty:
            return []
        self.map_dirty = False
        out: list[RosOut] = []
        t = self.cfg.topics
        if t.grid_map:
            out.append(
                (
                    self.cfg.resolve(t.grid_map),
                    T_GRID_MAP,
                    rm.gridmap_from_heightmap(self.map, self.cfg.map_frame),
                )
            )
        if t.occupancy:
            og = rm.occupancy_from_heightmap(
                self.map, self.cfg.flight_altitude, self.cfg.occupancy_margin, self.cfg.map_frame
            )
            out.append((self.cfg.resolve(t.occupancy), T_OCCUPANCY, og))
        return out

    def on_path(self, path: Path) -> list[RosOut]:
        """A ``nav_msgs/Path`` of a plan (confirms the pending goal it names)."""
        if self.pending_goal is not None and path.goal_id == self.pending_goal.goal_id:
            self.pending_goal = None
        if path.status == "unchanged" or not self.cfg.topics.path:
            return []
        return [(self.cfg.resolve(self.cfg.topics.path), T_PATH, rm.path_to_ros(path, self.cfg.map_frame))]

    def on_keypoints(self, kp: Keypoints) -> list[RosOut]:
        """A ``PointCloud2`` of SLAM keypoints."""
        if not self.cfg.topics.keypoints:
            return []
        pc = rm.pointcloud_from_keypoints(kp, self.cfg.map_frame)
        return [(self.cfg.resolve(self.cfg.topics.keypoints), T_POINTS, pc)]


__all__ = ["PENDING_IMAGES", "POSE_BUFFER", "BridgeCore", "Refused", "RosOut", "downscale_frame"]
