"""``Ros2Config``: the ROS 2 bridge's typed config (CLI options, ``--config`` file)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Literal

from common.ros2.msgs import POSE_FRAMES
from common.ros2.rmw import validate_domain, validate_namespace, validate_node_name, validate_topic
from services.runtime.config import RuntimeConfig

DOMAIN_ENV = "ROS_DOMAIN_ID"


def _default_domain() -> int:
    try:
        return int(os.environ.get(DOMAIN_ENV, "0"))
    except ValueError:
        return 0


@dataclass
class TopicsConfig:
    """ROS 2 topic names (relative names are under the node's namespace); empty = that topic is off."""

    image: str = "camera/image_raw"
    """In: sensor_msgs/msg/Image (rgb8, bgr8, mono8)."""
    compressed_image: str = "camera/image_raw/compressed"
    """In: sensor_msgs/msg/CompressedImage (jpeg, png)."""
    camera_info: str = "camera/camera_info"
    """In: sensor_msgs/msg/CameraInfo of the images (K; rectified images)."""
    pose: str = "pose"
    """In: geometry_msgs/msg/PoseStamped in the map frame, of the frame named by --camera.pose-frame."""
    odometry: str = ""
    """In: nav_msgs/msg/Odometry in the map frame (instead of or beside --topics.pose)."""
    goal: str = "goal_pose"
    """In: geometry_msgs/msg/PoseStamped goal in the map frame (RViz's 2D Goal Pose)."""
    grid_map: str = "vgf/grid_map"
    """Out: grid_map_msgs/msg/GridMap of the refined map (layers elevation, confidence)."""
    occupancy: str = "vgf/occupancy"
    """Out: nav_msgs/msg/OccupancyGrid of the refined map at the flight altitude."""
    path: str = "vgf/path"
    """Out: nav_msgs/msg/Path of the planned path."""
    keypoints: str = "vgf/keypoints"
    """Out: sensor_msgs/msg/PointCloud2 of the SLAM keypoints (x, y, z float32)."""


@dataclass
class CameraConfig:
    """What the poses that come with the images describe, and how images and poses are paired."""

    pose_frame: Literal["optical", "link", "base"] = "base"
    """The pose topic is the pose of: the camera optical frame (z forward, x right, y down), the camera
    link frame (x forward, y left, z up), or the drone body (REP 103), with the mount below."""
    pitch_deg: float = 30.0
    """With pose-frame base: the camera looks forward, pitched down by this many degrees."""
    offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """With pose-frame base: the camera's position in the body frame (x forward, y left, z up), metres."""
    max_side: int = 1024
    """Images with a longer side than this many pixels are shrunk to it (intrinsics scaled) before they
    become Frames, which keeps a Frame far below the 8 MiB message limit; 0 = as they come."""
    max_pose_dt_s: float = 0.2
    """An image is paired with the pose nearest its stamp when they are at most this far apart (seconds);
    else it waits for a newer pose (up to the pose buffer) or is refused (``frames_without_pose``)."""

    def __post_init__(self) -> None:
        if self.pose_frame not in POSE_FRAMES:
            raise ValueError(f"camera.pose_frame must be one of {POSE_FRAMES}, got {self.pose_frame!r}")
        if not (math.isfinite(self.pitch_deg) and -90.0 <= self.pitch_deg <= 90.0):
            raise ValueError(f"camera.pitch_deg must be in [-90, 90], got {self.pitch_deg!r}")
        if len(self.offset) != 3 or not all(math.isfinite(float(v)) for v in self.offset):
            raise ValueError(f"camera.offset must be 3 finite numbers, got {self.offset!r}")
        if not isinstance(self.max_side, int) or self.max_side < 0 or 0 < self.max_side < 16:
            raise ValueError(f"camera.max_side must be 0 or an int >= 16, got {self.max_side!r}")
        if not (math.isfinite(self.max_pose_dt_s) and self.max_pose_dt_s > 0):
            raise ValueError(f"camera.max_pose_dt_s must be > 0, got {self.max_pose_dt_s!r}")


@dataclass
class Ros2Config:
    """The ROS 2 bridge: the drone's refined map, path and keypoints out as ROS 2 messages, and its
    camera images, poses and goals in, over Zenoh with the rmw_zenoh conventions (no ROS install)."""

    runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="ros2", drone_id="d1"))
    """How to join Zenoh (the same network the ROS 2 nodes' rmw_zenoh router is on) and which drone."""
    domain_id: int = field(default_factory=_default_domain)
    """ROS 2 domain id (default: $ROS_DOMAIN_ID, else 0): the first chunk of every ROS key."""
    node_name: str = "vgf_bridge"
    """The ROS 2 node name the bridge shows in the graph (ros2 node list)."""
    namespace: str = "/"
    """The node's namespace; relative topic names are under it."""
    map_frame: str = "map"
    """frame_id of everything published; incoming poses and goals must be in it (no TF)."""
    flight_altitude: float = 20.0
    """Metres above ground: the OccupancyGrid's altitude and the z of goals given at z <= 0."""
    occupancy_margin: float = 2.0
    """A cell is occupied (100) when it is higher than flight_altitude minus this, metres."""
    map_period_s: float = 1.0
    """Publish the GridMap and the OccupancyGrid at most this often (seconds); tiles in between are
    merged into the next one."""
    map_query_s: float = 5.0
    """While there is no map yet, ask the mapper's map/height for the whole map this often (seconds)."""
    latched_maps: bool = True
    """Publish the maps transient-local (a late subscriber such as RViz gets the last map) with a
    Zenoh advanced publisher cache, as rmw_zenoh does for TRANSIENT_LOCAL."""
    topics: TopicsConfig = field(default_factory=TopicsConfig)
    """The ROS 2 topics."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """The poses that come with the images."""

    def __post_init__(self) -> None:
        if self.runtime.drone_id is None:
            raise ValueError("runtime.drone_id: the bridge serves one drone; name it (--runtime.drone-id)")
        validate_domain(self.domain_id)
        validate_node_name(self.node_name)
        self.namespace = validate_namespace(self.namespace)
        for name, value in vars(self.topics).items():
            if value:
                validate_topic(self.resolve(value))
            elif not isinstance(value, str):
                raise ValueError(f"topics.{name} must be a topic name or empty")
        if not self.map_frame:
            raise ValueError("map_frame must not be empty")
        for name in ("flight_altitude", "occupancy_margin", "map_period_s", "map_query_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.map_period_s <= 0:
            raise ValueError("map_period_s must be > 0")

    def resolve(self, topic: str) -> str:
        """The fully qualified name of ``topic`` (a relative name is under :attr:`namespace`)."""
        if topic.startswith("/"):
            return validate_topic(topic)
        return validate_topic(self.namespace.rstrip("/") + "/" + topic)
