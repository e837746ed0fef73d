"""The bridge's pure core (``services.ros2.core``): pairing images with poses and camera info, goals,
the merged map and what goes out to ROS. ROS inputs are encoded with mcap_ros2 (tests/ros2/schemas.py)
and decoded by the bridge's rosbags path; outputs are decoded back with mcap_ros2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.ros2 import types as T
from proto import (
    Frame,
    Goal,
    HeightMapTile,
    Intrinsics,
    Keypoints,
    Path,
    Pose,
    decode_image,
    encode_image,
    keys,
)
from services.ros2.config import CameraConfig, Ros2Config
from services.ros2.core import PENDING_IMAGES, BridgeCore, Refused, downscale_frame
from services.runtime.config import RuntimeConfig
from sim import render
from tests.ros2 import schemas as S


def config(**camera) -> Ros2Config:
    return Ros2Config(
        runtime=RuntimeConfig(service="ros2", instance="t", drone_id="d1"),
        camera=CameraConfig(**camera),
        flight_altitude=25.0,
    )


def body(x, y, z, yaw):
    Tb = np.eye(4)
    Tb[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    Tb[:3, 3] = (x, y, z)
    return Tb


def pose_msg(Tb, t, frame="map"):
    raw = S.encode(
        "geometry_msgs/msg/PoseStamped", {"header": S.header_dict(t, frame), "pose": S.pose_dict(Tb)}
    )
    return T.from_cdr(raw, "geometry_msgs/msg/PoseStamped")


def image_msg(t, w=32, h=24, value=128):
    raw = S.encode("sensor_msgs/msg/Image", {
        "header": S.header_dict(t, "camera_optical_frame"), "height": h, "width": w, "encoding": "bgr8",
        "is_bigendian": 0, "step": 3 * w, "data": bytes([value, 0, 255]) * (w * h),
    })  # fmt: skip
    return T.from_cdr(raw, "sensor_msgs/msg/Image")


def info_msg(w=32, h=24):
    raw = S.encode("sensor_msgs/msg/CameraInfo", {
        "header": S.header_dict(0.0, "camera_optical_frame"), "height": h, "width": w,
        "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": [40.0, 0, 15.5, 0, 40.0, 11.5, 0, 0, 1],
        "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [0.0] * 12, "binning_x": 0, "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "width": 0, "height": 0, "do_rectify": False},
    })  # fmt: skip
    return T.from_cdr(raw, "sensor_msgs/msg/CameraInfo")


def test_image_pairs_with_nearest_pose_and_mount():
    core = BridgeCore(config(pose_frame="base", pitch_deg=30.0), session=77)
    with pytest.raises(Refused) as e:
        core.on_image(image_msg(10.0))
    assert e.value.counter == "frames_without_camera_info"
    core.on_camera_info(info_msg())
    out = core.on_pose(pose_msg(body(10.0, 20.0, 25.0, 0.5), 9.95))
    out += core.on_pose(pose_msg(body(11.0, 20.0, 25.0, 0.6), 10.30))
    assert [k for k, _ in out] == [keys.pose_key("d1")] * 2
    pose = out[0][1]
    assert isinstance(pose, Pose) and (pose.x, pose.y, pose.z, pose.session) == (10.0, 20.0, 25.0, 77)
    assert pose.yaw == pytest.approx(0.5)
    [(key, frame)] = core.on_image(image_msg(10.0))
    assert key == keys.frame_key("d1") and isinstance(frame, Frame)
    # the pose at 9.95 s is nearer 10.0 s than the one at 10.30 s
    np.testing.assert_allclose(
        frame.world_T_camera, render.camera_pose(10.0, 20.0, 25.0, 0.5, math.radians(30)), atol=1e-9
    )
    np.testing.assert_allclose(frame.drone_pose, [10.0, 20.0, 25.0, 0.5], atol=1e-12)
    rgb = np.frombuffer(frame.image.data, np.uint8).reshape(24, 32, 3)
    assert rgb[0, 0].tolist() == [255, 0, 128]  # bgr8 -> rgb8
    assert (frame.stamp, frame.seq, frame.session) == (10.0, 0, 77)


def test_image_newer_than_every_pose_waits_for_the_next():
    core = BridgeCore(config(pose_frame="optical", max_pose_dt_s=0.05))
    core.on_camera_info(info_msg())
    core.on_pose(pose_msg(render.camera_pose(0, 0, 20, 0, 0.3), 1.0))
    assert core.on_image(image_msg(1.5)) == []  # waits
    out = core.on_pose(pose_msg(render.camera_pose(5, 0, 20, 0, 0.3), 1.52))
    frames = [m for _, m in out if isinstance(m, Frame)]
    assert len(frames) == 1 and frames[0].world_T_camera[0, 3] == 5.0
    assert frames[0].drone_pose is None
    # an image older than the newest pose with no pose near it cannot pair any more
    with pytest.raises(Refused) as e:
        core.on_image(image_msg(1.3))
    assert e.value.counter == "frames_without_pose"
    for i in range(PENDING_IMAGES + 2):  # the waiting line is bounded: the oldest are dropped, counted
        core.on_image(image_msg(2.0 + i))
    assert len(core.pending) == PENDING_IMAGES and core.counts["frames_without_pose"] == 2


def test_poses_in_another_frame_or_out_of_order_are_refused():
    core = BridgeCore(config())
    with pytest.raises(Refused) as e:
        core.on_pose(pose_msg(body(0, 0, 0, 0), 1.0, frame="odom"))
    assert e.value.counter == "wrong_frame"
    core.on_pose(pose_msg(body(0, 0, 0, 0), 2.0))
    with pytest.raises(Refused) as e:
        core.on_pose(pose_msg(body(0, 0, 0, 0), 1.0))
    assert e.value.counter == "poses_out_of_order"


def test_goals_get_new_ids_and_are_confirmed_by_a_path():
    core = BridgeCore(config())
    [(key, g1)] = core.on_goal(pose_msg(body(50.0, 60.0, 0.0, 0.0), 1.0))
    [(_, g2)] = core.on_goal(pose_msg(body(70.0, 60.0, 30.0, 0.0), 2.0))
    assert key == keys.goal_key("d1") and isinstance(g1, Goal) and isinstance(g2, Goal)
    assert (g1.goal_id, g1.x, g1.y, g1.z) == (1, 50.0, 60.0, 25.0)
    assert (g2.goal_id, g2.z) == (2, 30.0)
    assert core.pending_goal is g2
    unchanged = Path(
        drone_id="d1", goal_id=2, plan_seq=3, status="unchanged", cost=0.0, waypoints=np.zeros((0, 3))
    )
    assert core.on_path(unchanged) == []  # nothing new for ROS, but the goal is answered
    assert core.pending_goal is None
    nopath = Path(
        drone_id="d1", goal_id=2, plan_seq=4, status="no-path", cost=math.inf, waypoints=np.zeros((0, 3))
    )
    [(topic, typename, msg)] = core.on_path(nopath)
    assert (topic, typename) == ("/vgf/path", "nav_msgs/msg/Path")
    assert S.decode(typename, T.to_cdr(msg, typename)).poses == []


def tile(row0, col0, h, w, value, version, epoch=1, rows=8, cols=10):
    return HeightMapTile(
        drone_id="d1", version=version, epoch=epoch, x0=-10.0, y0=5.0, res=2.0, grid_rows=rows,
        grid_cols=cols, row0=row0, col0=col0, heights=np.full((h, w), value, np.float32),
        confidence=np.full((h, w), 0.5, np.float32),
    )  # fmt: skip


def test_tiles_merge_into_one_map_published_when_changed():
    core = BridgeCore(config())
    core.on_tile(tile(0, 0, 2, 3, 10.0, version=1))
    core.on_tile(tile(5, 6, 3, 4, 40.0, version=2))
    outs = core.map_outputs()
    assert [(t, n) for t, n, _ in outs] == [
        ("/vgf/grid_map", "grid_map_msgs/msg/GridMap"), ("/vgf/occupancy", "nav_msgs/msg/OccupancyGrid")
    ]  # fmt: skip
    assert core.map_outputs() == []  # unchanged since
    og = S.decode("nav_msgs/msg/OccupancyGrid", T.to_cdr(outs[1][2], "nav_msgs/msg/OccupancyGrid"))
    data = np.asarray(og.data).reshape(8, 10)
    assert int((data == 100).sum()) == 12  # the 40 m tile rises above 25 - 2 m
    assert int((data == 0).sum()) == 6 and int((data == -1).sum()) == 80 - 18
    assert data[5:8, 6:10].min() == 100 and data[0:2, 0:3].max() == 0
    gm = S.decode("grid_map_msgs/msg/GridMap", T.to_cdr(outs[0][2], "grid_map_msgs/msg/GridMap"))
    elev = np.asarray(gm.data[0].data)
    assert int(np.isfinite(elev).sum()) == 18 and float(np.nansum(elev)) == 6 * 10.0 + 12 * 40.0
    core.on_tile(tile(0, 0, 1, 1, 99.0, version=1))  # older than the map: dropped
    assert core.counts["tiles_stale"] == 1 and core.map_outputs() == []
    core.on_tile(tile(0, 0, 4, 4, 1.0, version=1, epoch=2, rows=4, cols=4))  # a new mapper epoch, new grid
    assert core.map is not None and core.map.shape == (4, 4) and core.map_outputs()


def test_keypoints_become_a_cloud():
    core = BridgeCore(config())
    kp = Keypoints(drone_id="d1", frame_seq=1, points=[[1, 2, 3]], track_ids=[5], obs_counts=[2], sigma=[0.5])
    [(topic, typename, msg)] = core.on_keypoints(kp)
    pc = S.decode(typename, T.to_cdr(msg, typename))
    assert topic == "/vgf/keypoints" and pc.width == 1
    assert np.frombuffer(bytes(pc.data), "<f4").tolist() == [1.0, 2.0, 3.0]


def test_config_refuses_bad_names_and_resolves_relative_topics():
    cfg = Ros2Config(runtime=RuntimeConfig(service="ros2", instance="t", drone_id="d1"), namespace="/drone1")
    assert cfg.resolve("camera/image_raw") == "/drone1/camera/image_raw"
    assert cfg.resolve("/map") == "/map"
    with pytest.raises(ValueError):
        Ros2Config(runtime=RuntimeConfig(service="ros2", instance="t", drone_id="d1"), node_name="bad name")
    with pytest.raises(ValueError):
        Ros2Config(runtime=RuntimeConfig(service="ros2", instance="t", drone_id="d1"), domain_id=500)
    with pytest.raises(ValueError):
        Ros2Config(runtime=RuntimeConfig(service="ros2", instance="t"))


def test_large_images_are_shrunk_with_their_intrinsics():
    rgb = np.zeros((1000, 2000, 3), np.uint8)
    rgb[:, :1000] = (255, 0, 0)  # left half red
    big = Frame(
        drone_id="d1", seq=1, image=encode_image(rgb, "rgb8"),
        intrinsics=Intrinsics(fx=1000.0, fy=1000.0, cx=999.5, cy=499.5), world_T_camera=np.eye(4),
    )  # fmt: skip
    small = downscale_frame(big, 500)
    assert (small.image.width, small.image.height, small.image.encoding) == (500, 250, "rgb8")
    k = small.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy) == (250.0, 250.0, 249.5, 124.5)  # the principal point stays central
    # a ray through original pixel u hits the small image at (u + 0.5) / 4 - 0.5
    X = np.array([0.3, -0.1, 1.0])
    u_big = big.intrinsics.fx * X[0] / X[2] + big.intrinsics.cx
    u_small = k.fx * X[0] / X[2] + k.cx
    assert u_small == pytest.approx((u_big + 0.5) / 4 - 0.5)
    px = decode_image(small.image)
    assert px[:, :249].tolist() == [[[255, 0, 0]] * 249] * 250 and px[:, 251:].max() == 0
    assert downscale_frame(small, 500) is small and downscale_frame(big, 0) is big


def test_a_waiting_image_that_fails_later_costs_the_pose_nothing():
    core = BridgeCore(config(pose_frame="optical", max_pose_dt_s=0.05))
    core.on_camera_info(info_msg())
    core.on_pose(pose_msg(render.camera_pose(0, 0, 20, 0, 0.3), 1.0))
    bad = image_msg(1.5)
    bad.encoding = "yuv422"
    assert core.on_image(bad) == []  # waits for its pose; the encoding is only read then
    out = core.on_pose(pose_msg(render.camera_pose(5, 0, 20, 0, 0.3), 1.5))
    assert [type(m) for _, m in out] == [Pose]
    assert (core.counts["rejected"], core.counts["bad_messages"]) == (1, 1)
