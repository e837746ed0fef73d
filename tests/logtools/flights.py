"""Simulated flights written as ROS 2 bags (rosbags' writer, MCAP or sqlite3 storage) for the log tests.

The flight is analytic: a straight line at ``speed`` m/s with a slow turn of the body (``yaw_rate``),
posed at ``pose_hz`` and photographed at ``camera_hz`` (the images rendered by ``sim.render`` at their
own stamp), so an image's true camera pose is known exactly, between the logged poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from services.logtools.frames import (
    ENU_T_NED,
    FRD_T_FLU,
    LINK_T_OPTICAL,
    invert,
    matrix_to_quat,
    mount_transform,
    rigid,
)
from sim import render

TS = get_typestore(Stores.ROS2_HUMBLE)
MAP_T_ODOM = rigid(
    np.array([[math.cos(0.1), -math.sin(0.1), 0.0], [math.sin(0.1), math.cos(0.1), 0.0], [0.0, 0.0, 1.0]]),
    (5.0, -3.0, 0.5),
)
"""``pose="tf"`` bags: where the odometry frame sits in the map."""
T0 = 1_760_000_000.0
"""The flight's first stamp, seconds (Unix epoch)."""


@dataclass
class Flight:
    start: tuple[float, float]
    heading: float
    """Radians, CCW from east: the direction flown (and the body's first yaw)."""
    altitude: float = 30.0
    duration_s: float = 3.0
    speed: float = 5.0
    yaw_rate: float = 0.05
    """Body turn, rad/s (the track stays straight)."""
    pitch: float = math.radians(35.0)
    """The camera's tilt below the body's x axis (not the replay's default 30 degrees)."""
    camera_xyz: tuple[float, float, float] = (0.2, 0.0, -0.1)
    camera_hz: float = 10.0
    pose_hz: float = 50.0
    size: tuple[int, int] = (224, 224)
    """Image width, height."""
    hfov_deg: float = 90.0
    ground_z: float = 0.0
    """The log's z of the ground (-12: the log's zero is a take-off point 12 m above the ground)."""
    image_stamps: list[float] = field(default_factory=list)

    def body(self, t: float) -> np.ndarray:
        """world_T_body as logged (FLU, ENU world, z up from the log's zero) at ``t`` seconds after T0."""
        d = self.speed * t
        x = self.start[0] + d * math.cos(self.heading)
        y = self.start[1] + d * math.sin(self.heading)
        yaw = self.heading + self.yaw_rate * t
        c, s = math.cos(yaw), math.sin(yaw)
        return rigid(
            np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), (x, y, self.altitude + self.ground_z)
        )

    def mount(self) -> np.ndarray:
        return mount_transform(self.pitch, self.camera_xyz)

    def camera(self, t: float) -> np.ndarray:
        """The true world_T_camera (optical) in the project's world (ground at 0)."""
        T = self.body(t) @ self.mount()
        T[2, 3] -= self.ground_z
        return T

    def intrinsics(self) -> np.ndarray:
        w, h = self.size
        fx = (w / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        return np.array([fx, fx, (w - 1) / 2.0, (h - 1) / 2.0])

    def image_times(self) -> np.ndarray:
        n = int(self.duration_s * self.camera_hz)
        return 0.003 + np.arange(n) / self.camera_hz  # 3 ms after a pose: interpolated

    def pose_times(self) -> np.ndarray:
        return np.arange(int(self.duration_s * self.pose_hz) + 2) / self.pose_hz


def _header(t: float, frame: str):
    sec = int(math.floor(t))
    return TS.types["std_msgs/msg/Header"](
        stamp=TS.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9))),
        frame_id=frame,
    )


def _pose_msg(T: np.ndarray):
    P = TS.types
    qx, qy, qz, qw = matrix_to_quat(T[:3, :3])
    return P["geometry_msgs/msg/Pose"](
        position=P["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=P["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )


def _transform(parent: str, child: str, T: np.ndarray, t: float):
    P = TS.types
    qx, qy, qz, qw = matrix_to_quat(T[:3, :3])
    return P["geometry_msgs/msg/TransformStamped"](
        header=_header(t, parent),
        child_frame_id=child,
        transform=P["geometry_msgs/msg/Transform"](
            translation=P["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=P["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )


def write_bag(
    path: Path,
    city,
    flight: Flight,
    storage: str = "mcap",
    image: str = "compressed",
    pose: str = "pose",
    tf: bool = True,
    world: str = "enu",
    extra_image_topic: bool = False,
    corrupt: tuple[int, ...] = (),
) -> Path:
    """Write the flight as a bag at ``path`` (a new folder); returns it.

    ``image``: "compressed" (JPEG CompressedImage) or "raw" (bgr8 Image); ``pose``: "pose" (PoseStamped
    of base_link, no child frame), "odom" (Odometry map -> base_link) or "camera" (PoseStamped of the
    optical frame: no /tf_static needed) or "tf" (no pose topic: /tf holds odom -> base_link at the pose
    rate and map -> odom at 1 Hz); ``tf``: base_link -> camera_link -> camera_optical_frame in
    /tf_static; ``world``: "ned" writes the poses as a NED world with an FRD body; the images of index
    ``corrupt`` are garbage (a truncated JPEG / a raw image of too few bytes)."""
    P = TS.types
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    w, h = flight.size
    fx, fy, cx, cy = flight.intrinsics()
    with Writer(path, version=9, storage_plugin=plugin) as wr:
        img_type = "sensor_msgs/msg/CompressedImage" if image == "compressed" else "sensor_msgs/msg/Image"
        img_topic = "/cam/image_raw/compressed" if image == "compressed" else "/cam/image_raw"
        c_img = wr.add_connection(img_topic, img_type, typestore=TS)
        c_info = wr.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo", typestore=TS)
        c_extra = (
            wr.add_connection("/other/image", "sensor_msgs/msg/Image", typestore=TS)
            if extra_image_topic
            else None
        )
        pose_type = {"odom": "nav_msgs/msg/Odometry", "tf": "tf2_msgs/msg/TFMessage"}.get(
            pose, "geometry_msgs/msg/PoseStamped"
        )
        pose_topic = {"odom": "/odom", "tf": "/tf"}.get(pose, "/drone/pose")
        c_pose = wr.add_connection(pose_topic, pose_type, typestore=TS)
        msgs: list[tuple[float, Any, Any, str]] = []
        if tf:
            c_tf = wr.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=TS)
            cp, sp = math.cos(flight.pitch), math.sin(flight.pitch)
            link = rigid(np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]]), flight.camera_xyz)
            tfs = [
                _transform("base_link", "camera_link", link, T0),
                _transform("camera_link", "camera_optical_frame", LINK_T_OPTICAL, T0),
            ]
            msgs.append(
                (T0 - 0.5, c_tf, P["tf2_msgs/msg/TFMessage"](transforms=tfs), "tf2_msgs/msg/TFMessage")
            )
        for t in flight.pose_times():
            T = flight.camera(t) if pose == "camera" else flight.body(t)
            if pose == "camera":
                T[2, 3] += flight.ground_z
            if world == "ned":
                T = ENU_T_NED @ T @ FRD_T_FLU  # ENU_T_NED is its own inverse
            hdr = _header(T0 + t, "map")
            if pose == "tf":  # odom -> base_link at the pose rate, map -> odom (a fixed offset) at 1 Hz
                tfs = [_transform("odom", "base_link", invert(MAP_T_ODOM) @ T, T0 + t)]
                if round(t * flight.pose_hz) % round(flight.pose_hz) == 0:
                    tfs.append(_transform("map", "odom", MAP_T_ODOM, T0 + t))
                msg = P["tf2_msgs/msg/TFMessage"](transforms=tfs)
            elif pose == "odom":
                cov = np.zeros(36)
                twist = P["geometry_msgs/msg/Twist"](
                    linear=P["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=P["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                )
                msg = P["nav_msgs/msg/Odometry"](
                    header=hdr,
                    child_frame_id="base_link",
                    pose=P["geometry_msgs/msg/PoseWithCovariance"](pose=_pose_msg(T), covariance=cov),
                    twist=P["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
                )
            else:
                msg = P["geometry_msgs/msg/PoseStamped"](header=hdr, pose=_pose_msg(T))
            msgs.append((T0 + t, c_pose, msg, pose_type))
        intr = np.array([fx, fy, cx, cy], np.float32)
        frame_id = "camera_optical_frame"
        for k, t in enumerate(flight.image_times()):
            rgb, _ = render.render(city, flight.camera(t), intr, w, h)
            hdr = _header(T0 + t, frame_id)
            if image == "compressed":
                ok, jpg = cv2.imencode(
                    ".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95]
                )
                assert ok
                data = jpg.reshape(-1)[:40] if k in corrupt else jpg.reshape(-1)
                msg = P["sensor_msgs/msg/CompressedImage"](header=hdr, format="jpeg", data=data)
            else:
                bgr = np.ascontiguousarray(rgb[:, :, ::-1]).reshape(-1)
                bgr = bgr[:100] if k in corrupt else bgr
                msg = P["sensor_msgs/msg/Image"](
                    header=hdr, height=h, width=w, encoding="bgr8", is_bigendian=0, step=w * 3, data=bgr
                )
            msgs.append((T0 + t, c_img, msg, img_type))
            if c_extra is not None:
                grey = P["sensor_msgs/msg/Image"](
                    header=hdr,
                    height=2,
                    width=2,
                    encoding="mono8",
                    is_bigendian=0,
                    step=2,
                    data=np.zeros(4, np.uint8),
                )
                msgs.append((T0 + t, c_extra, grey, "sensor_msgs/msg/Image"))
            info = P["sensor_msgs/msg/CameraInfo"](
                header=hdr,
                height=h,
                width=w,
                distortion_model="plumb_bob",
                d=np.zeros(5),
                k=np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]),
                r=np.eye(3).reshape(-1),
                p=np.array([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]),
                binning_x=0,
                binning_y=0,
                roi=P["sensor_msgs/msg/RegionOfInterest"](
                    x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
                ),
            )
            msgs.append((T0 + t, c_info, info, "sensor_msgs/msg/CameraInfo"))
        for t, conn, msg, typ in sorted(msgs, key=lambda m: m[0]):
            wr.write(conn, int(round(t * 1e9)), bytes(TS.serialize_cdr(msg, typ)))
    return path
