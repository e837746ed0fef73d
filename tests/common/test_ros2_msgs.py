"""Project <-> ROS 2 conversions (``common.ros2.msgs``). What the bridge writes is decoded with a second
CDR implementation (mcap_ros2, from .msg text in ``tests/ros2/schemas.py``); what it reads is encoded
with that one too. Geometry is checked cell by cell against each format's own indexing rule."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.ros2 import msgs as M
from common.ros2 import types as T
from proto import HeightMap, Intrinsics, Keypoints, Path, ProtoError
from sim import render
from tests.ros2 import schemas as S

X0, Y0, RES = 100.0, -40.0, 2.0


def heightmap() -> HeightMap:
    """5 rows x 7 cols; height = 10 r + c, one unknown cell, a 99 m tower at (r, c) = (3, 5)."""
    r, c = np.mgrid[0:5, 0:7]
    h = (10.0 * r + c).astype(np.float32)
    h[3, 5] = 99.0
    h[0, 1] = np.nan
    conf = np.where(np.isnan(h), 0.0, 0.25 + 0.1 * (c % 3)).astype(np.float32)
    return HeightMap(drone_id="d1", version=3, x0=X0, y0=Y0, res=RES, heights=h, confidence=conf, stamp=12.5)


def project_cell(x: float, y: float) -> tuple[int, int]:
    """(row, col) of the project cell containing world (x, y) (docs/CONTRACTS.md: rows grow with y)."""
    return math.floor((y - Y0) / RES), math.floor((x - X0) / RES)


def roundtrip(msg, typename):
    """CDR bytes of ``msg`` (rosbags), decoded by mcap_ros2."""
    data = T.to_cdr(msg, typename)
    assert data[:4] == b"\x00\x01\x00\x00"
    return S.decode(typename, data)


# ------------------------------------------------------------------------------------------ GridMap
def test_gridmap_cells_sit_where_grid_map_puts_them():
    hm = heightmap()
    g = roundtrip(M.gridmap_from_heightmap(hm), "grid_map_msgs/msg/GridMap")
    assert g.header.frame_id == "map" and (g.header.stamp.sec, g.header.stamp.nanosec) == (12, 500_000_000)
    assert g.layers == ["elevation", "confidence"] and g.basic_layers == ["elevation"]
    info = g.info
    assert (info.resolution, info.length_x, info.length_y) == (2.0, 14.0, 10.0)
    assert (info.pose.position.x, info.pose.position.y) == (X0 + 7.0, Y0 + 5.0)
    assert (g.outer_start_index, g.inner_start_index) == (0, 0)
    size_x, size_y = 7, 5
    for arr in g.data:
        d0, d1 = arr.layout.dim
        assert (d0.label, d0.size, d0.stride, d1.label, d1.size, d1.stride) == (
            "column_index", size_y, size_x * size_y, "row_index", size_x, size_x
        )  # fmt: skip
    elev = np.asarray(g.data[0].data, np.float32)
    conf = np.asarray(g.data[1].data, np.float32)
    assert elev.size == 35
    # grid_map: index (i, j) (column-major: data[i + j * size_x]) is centred at
    # centre + (length_x / 2 - (i + 0.5) res, length_y / 2 - (j + 0.5) res) (GridMapMath getPositionFromIndex)
    for i in range(size_x):
        for j in range(size_y):
            x = info.pose.position.x + info.length_x / 2 - (i + 0.5) * RES
            y = info.pose.position.y + info.length_y / 2 - (j + 0.5) * RES
            r, c = project_cell(x, y)
            want = hm.heights[r, c]
            got = elev[i + j * size_x]
            assert (np.isnan(want) and np.isnan(got)) or got == want, (i, j, r, c)
            assert conf[i + j * size_x] == hm.confidence[r, c]
    tower = int(np.nanargmax(elev))
    i, j = tower % size_x, tower // size_x
    assert project_cell(
        info.pose.position.x + 7 - (i + 0.5) * 2, info.pose.position.y + 5 - (j + 0.5) * 2
    ) == (3, 5)


def test_gridmap_reads_back_also_with_a_shifted_circular_buffer():
    hm = heightmap()
    msg = M.gridmap_from_heightmap(hm)
    back = M.heightmap_layers_from_gridmap(
        T.from_cdr(T.to_cdr(msg, "grid_map_msgs/msg/GridMap"), "grid_map_msgs/msg/GridMap")
    )
    assert (back.x0, back.y0, back.res, back.frame_id, back.stamp) == (X0, Y0, RES, "map", 12.5)
    np.testing.assert_array_equal(back.layers["elevation"], hm.heights)
    np.testing.assert_array_equal(back.layers["confidence"], hm.confidence)
    # grid_map_ros after a map move: buffer start (2, 1), buffer[k] holds unwrapped index k - start
    for arr in msg.data:
        m = np.asarray(arr.data).reshape(5, 7).T  # (size_x, size_y)
        arr.data = np.ascontiguousarray(np.roll(m, (2, 1), axis=(0, 1)).T).ravel()
    msg.outer_start_index, msg.inner_start_index = 2, 1
    shifted = M.heightmap_layers_from_gridmap(msg)
    np.testing.assert_array_equal(shifted.layers["elevation"], hm.heights)


def test_gridmap_with_wrong_sizes_is_refused():
    msg = M.gridmap_from_heightmap(heightmap())
    msg.data[0].data = msg.data[0].data[:-1]
    with pytest.raises(M.RosConversionError, match="values for"):
        M.heightmap_layers_from_gridmap(msg)
    msg = M.gridmap_from_heightmap(heightmap())
    msg.info.pose.orientation = M.quaternion_from_yaw(0.3)
    with pytest.raises(M.RosConversionError, match="rotated"):
        M.heightmap_layers_from_gridmap(msg)


# ----------------------------------------------------------------------------------- OccupancyGrid
def test_occupancy_marks_cells_above_altitude_minus_margin():
    hm = heightmap()
    og = roundtrip(M.occupancy_from_heightmap(hm, altitude=35.0, margin=2.0), "nav_msgs/msg/OccupancyGrid")
    info = og.info
    assert (info.width, info.height, info.resolution) == (7, 5, 2.0)
    assert (info.origin.position.x, info.origin.position.y, info.origin.orientation.w) == (X0, Y0, 1.0)
    data = np.asarray(og.data, np.int8)
    # heights > 33 m: row 3 cols 4, 5, 6 (34, the 99 m tower, 36); row 4 (40..46) all 7 cells
    assert int((data == 100).sum()) == 3 + 7
    assert int((data == -1).sum()) == 1 and int((data == 0).sum()) == 35 - 10 - 1
    # OccupancyGrid cell (row, col) = data[row * width + col], centred at origin + ((col, row) + 0.5) res
    for row in range(5):
        for col in range(7):
            x = info.origin.position.x + (col + 0.5) * RES
            y = info.origin.position.y + (row + 0.5) * RES
            h = hm.heights[project_cell(x, y)]
            want = -1 if np.isnan(h) else (100 if h > 33.0 else 0)
            assert data[row * 7 + col] == want


def test_occupancy_with_tower_below_and_above_altitude():
    hm = heightmap()
    low = M.occupancy_values(hm.heights, altitude=20.0, margin=0.0)
    assert low[3, 5] == 100 and low[2, 0] == 0  # the tower is above 20 m; a 20 m cell is not
    assert low[1, 9 - 3] == 0 and low[0, 1] == -1


# ---------------------------------------------------------------------------------- Path, points
def test_path_poses_and_headings():
    p = Path(drone_id="d1", goal_id=4, plan_seq=9, status="ok", cost=24.0, stamp=3.25,
             waypoints=[[0, 0, 20], [10, 0, 20], [10, 10, 22], [0, 10, 22]])  # fmt: skip
    got = roundtrip(M.path_to_ros(p), "nav_msgs/msg/Path")
    assert got.header.frame_id == "map" and len(got.poses) == 4
    xyz = [(q.pose.position.x, q.pose.position.y, q.pose.position.z) for q in got.poses]
    assert xyz == [(0, 0, 20), (10, 0, 20), (10, 10, 22), (0, 10, 22)]
    yaws = [2 * math.atan2(q.pose.orientation.z, q.pose.orientation.w) for q in got.poses]
    np.testing.assert_allclose(yaws, [0.0, math.pi / 2, math.pi, math.pi], atol=1e-12)
    empty = Path(
        drone_id="d1", goal_id=4, plan_seq=10, status="no-path", cost=math.inf, waypoints=np.zeros((0, 3))
    )
    assert roundtrip(M.path_to_ros(empty), "nav_msgs/msg/Path").poses == []
    np.testing.assert_array_equal(M.waypoints_from_ros(M.path_to_ros(p)), p.waypoints)


def test_pointcloud_of_keypoints_is_xyz_float32():
    pts = np.array([[1.5, -2.0, 3.25], [100.0, 200.0, 7.0], [-1e3, 0.5, 0.0]], np.float32)
    kp = Keypoints(drone_id="d1", frame_seq=2, points=pts, track_ids=[1, 2, 3], obs_counts=[1, 2, 3],
                   sigma=[0.1, 0.2, 0.3], stamp=5.0)  # fmt: skip
    pc = roundtrip(M.pointcloud_from_keypoints(kp), "sensor_msgs/msg/PointCloud2")
    assert [(f.name, f.offset, f.datatype, f.count) for f in pc.fields] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)
    ]  # fmt: skip
    assert (pc.height, pc.width, pc.point_step, pc.row_step, pc.is_bigendian, pc.is_dense) == (
        1,
        3,
        12,
        36,
        False,
        True,
    )
    np.testing.assert_array_equal(np.frombuffer(bytes(pc.data), "<f4").reshape(3, 3), pts)


def test_points_read_from_a_padded_float64_cloud():
    pts = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    rec = np.zeros(2, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f4"), ("pad", "V4")])
    rec["x"], rec["y"], rec["z"] = pts.T
    fields = [{"name": n, "offset": 8 * i, "datatype": 8, "count": 1} for i, n in enumerate("xyz")]
    fields.append({"name": "intensity", "offset": 24, "datatype": 7, "count": 1})
    data = S.encode("sensor_msgs/msg/PointCloud2", {
        "header": S.header_dict(1.0, "map"), "height": 1, "width": 2, "fields": fields, "is_bigendian": False,
        "point_step": 32, "row_step": 64, "data": rec.tobytes(), "is_dense": True,
    })  # fmt: skip
    got = M.points_from_pointcloud(T.from_cdr(data, "sensor_msgs/msg/PointCloud2"))
    np.testing.assert_array_equal(got, pts.astype(np.float32))


# ------------------------------------------------------------------------------------- images in
def ros_image(px: np.ndarray, encoding: str, pad: int = 0):
    h, w = px.shape[:2]
    ch = 1 if px.ndim == 2 else px.shape[2]
    rows = np.zeros((h, w * ch + pad), np.uint8)
    rows[:, : w * ch] = px.reshape(h, w * ch)
    data = S.encode("sensor_msgs/msg/Image", {
        "header": S.header_dict(7.5, "cam"), "height": h, "width": w, "encoding": encoding, "is_bigendian": 0,
        "step": w * ch + pad, "data": rows.tobytes(),
    })  # fmt: skip
    return T.from_cdr(data, "sensor_msgs/msg/Image")


def test_raw_images_become_rgb8():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 5, 3), dtype=np.uint8)
    for enc, px in (("rgb8", rgb), ("bgr8", rgb[:, :, ::-1])):
        img = M.image_from_ros(ros_image(px, enc, pad=3))
        assert (img.encoding, img.width, img.height) == ("rgb8", 5, 6)
        np.testing.assert_array_equal(np.frombuffer(img.data, np.uint8).reshape(6, 5, 3), rgb)
    grey = rgb[:, :, 0]
    img = M.image_from_ros(ros_image(grey, "mono8"))
    np.testing.assert_array_equal(
        np.frombuffer(img.data, np.uint8).reshape(6, 5, 3), np.repeat(grey[:, :, None], 3, 2)
    )
    with pytest.raises(M.RosConversionError, match="encoding"):
        M.image_from_ros(ros_image(grey, "16UC1"))
    short = ros_image(rgb, "rgb8")
    short.data = short.data[:-1]
    with pytest.raises(M.RosConversionError, match="bytes for"):
        M.image_from_ros(short)


def ros_compressed(data: bytes, fmt: str):
    raw = S.encode(
        "sensor_msgs/msg/CompressedImage", {"header": S.header_dict(2.0, "cam"), "format": fmt, "data": data}
    )
    return T.from_cdr(raw, "sensor_msgs/msg/CompressedImage")


def test_compressed_images_pass_through_or_are_decoded():
    rgb = np.zeros((8, 12, 3), np.uint8)
    rgb[:, :6] = (255, 0, 0)
    ok, jpg = cv2.imencode(".jpg", rgb[:, :, ::-1])
    img = M.image_from_ros(ros_compressed(jpg.tobytes(), "bgr8; jpeg compressed bgr8"))
    assert (img.encoding, img.width, img.height, img.data) == ("jpeg", 12, 8, jpg.tobytes())
    ok, png = cv2.imencode(".png", rgb[:, :, 0])  # a grey PNG: decoded and re-wrapped
    img = M.image_from_ros(ros_compressed(png.tobytes(), "png"))
    assert (img.encoding, img.width, img.height) == ("rgb8", 12, 8)
    assert np.frombuffer(img.data, np.uint8).reshape(8, 12, 3)[0, 0].tolist() == [255, 255, 255]
    with pytest.raises(M.RosConversionError, match="neither"):
        M.image_from_ros(ros_compressed(png.tobytes(), "tiff"))
    with pytest.raises(M.RosConversionError, match="not a png"):
        M.image_from_ros(ros_compressed(b"garbage", "png"))


def camera_info(
    w=64, h=48, k=(100.0, 0.0, 31.5, 0.0, 110.0, 23.5, 0.0, 0.0, 1.0), binning=0, roi=(0, 0, 0, 0)
):
    data = S.encode("sensor_msgs/msg/CameraInfo", {
        "header": S.header_dict(1.0, "cam"), "height": h, "width": w, "distortion_model": "plumb_bob",
        "d": [0.0] * 5, "k": list(k), "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [0.0] * 12,
        "binning_x": binning, "binning_y": binning,
        "roi": {"x_offset": roi[0], "y_offset": roi[1], "width": roi[2], "height": roi[3],
                "do_rectify": False},
    })  # fmt: skip
    return T.from_cdr(data, "sensor_msgs/msg/CameraInfo")


def test_intrinsics_from_camera_info():
    assert M.intrinsics_from_camera_info(camera_info(), 64, 48) == Intrinsics(
        fx=100.0, fy=110.0, cx=31.5, cy=23.5
    )
    binned = M.intrinsics_from_camera_info(camera_info(binning=2), 32, 24)
    assert (binned.fx, binned.fy, binned.cx, binned.cy) == (50.0, 55.0, 15.75, 11.75)
    cropped = M.intrinsics_from_camera_info(camera_info(roi=(10, 4, 40, 30)), 40, 30)
    assert (cropped.cx, cropped.cy) == (21.5, 19.5)
    with pytest.raises(M.RosConversionError, match="64x48"):
        M.intrinsics_from_camera_info(camera_info(), 32, 24)
    with pytest.raises(M.RosConversionError, match="focal"):
        M.intrinsics_from_camera_info(camera_info(k=(0.0,) * 9), 64, 48)
    assert not M.has_distortion(camera_info())


# ------------------------------------------------------------------------------------- poses in
def pose_stamped(T4: np.ndarray, frame: str = "map", t: float = 4.0):
    raw = S.encode(
        "geometry_msgs/msg/PoseStamped", {"header": S.header_dict(t, frame), "pose": S.pose_dict(T4)}
    )
    return T.from_cdr(raw, "geometry_msgs/msg/PoseStamped")


def body(x, y, z, yaw):
    Tb = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    Tb[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    Tb[:3, 3] = (x, y, z)
    return Tb


def test_body_pose_with_pitched_mount_is_the_simulator_camera():
    for yaw, pitch in ((0.0, 0.5), (2.0, math.radians(30)), (-2.5, 0.0)):
        msg = pose_stamped(body(12.0, -3.0, 20.0, yaw))
        got = M.camera_pose_from_ros(msg, "base", M.mount_transform(pitch))
        np.testing.assert_allclose(got, render.camera_pose(12.0, -3.0, 20.0, yaw, pitch), atol=1e-12)
        # optical z looks forward and down: east/north by the heading, down by the pitch
        np.testing.assert_allclose(
            got[:3, 2],
            [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)],
            atol=1e-12,
        )


def test_link_and_optical_camera_frames():
    link = pose_stamped(body(1.0, 2.0, 3.0, math.pi / 2))  # camera link facing north
    opt = M.camera_pose_from_ros(link, "link")
    np.testing.assert_allclose(opt[:3, 2], [0, 1, 0], atol=1e-12)  # optical z = forward (north)
    np.testing.assert_allclose(opt[:3, 0], [1, 0, 0], atol=1e-12)  # optical x = right (east)
    np.testing.assert_allclose(opt[:3, 1], [0, 0, -1], atol=1e-12)  # optical y = down
    np.testing.assert_allclose(M.camera_pose_from_ros(pose_stamped(opt), "optical"), opt, atol=1e-12)
    with pytest.raises(ValueError):
        M.camera_pose_from_ros(link, "base")


def test_pose_from_odometry_and_pose_stamped():
    od = S.encode("nav_msgs/msg/Odometry", {
        "header": S.header_dict(9.25, "map"), "child_frame_id": "base_link",
        "pose": {"pose": S.pose_dict(body(5.0, 6.0, 18.0, 0.75)), "covariance": [0.0] * 36},
        "twist": {"twist": {"linear": {"x": 0, "y": 0, "z": 0}, "angular": {"x": 0, "y": 0, "z": 0}},
                  "covariance": [0.0] * 36},
    })  # fmt: skip
    p = M.pose_from_ros(T.from_cdr(od, "nav_msgs/msg/Odometry"), "d1", 3)
    assert (p.x, p.y, p.z, p.seq, p.stamp) == (5.0, 6.0, 18.0, 3, 9.25)
    assert p.yaw == pytest.approx(0.75, abs=1e-12)
    q = M.pose_from_ros(pose_stamped(body(-1.0, 0.0, 2.0, -3.0)), "d1", 0)
    assert q.yaw == pytest.approx(-3.0, abs=1e-12)
    bad = pose_stamped(body(0, 0, 0, 0))
    bad.pose.orientation.w = 0.0
    with pytest.raises(M.RosConversionError, match="quaternion"):
        M.pose_from_ros(bad, "d1", 0)


def test_goal_takes_the_flight_altitude_when_given_at_ground():
    g = M.goal_from_ros(pose_stamped(body(40.0, 50.0, 0.0, 1.0)), "d1", 7, altitude=25.0)
    assert (g.x, g.y, g.z, g.goal_id) == (40.0, 50.0, 25.0, 7)
    assert M.goal_from_ros(pose_stamped(body(1.0, 2.0, 12.0, 0)), "d1", 8, 25.0).z == 12.0
    with pytest.raises(M.RosConversionError, match="frame_id 'odom'"):
        M.check_frame_id(pose_stamped(body(0, 0, 0, 0), frame="odom"), "map")
    M.check_frame_id(pose_stamped(body(0, 0, 0, 0), frame="/map"), "map")


def test_frame_from_ros_builds_a_valid_frame():
    rgb = np.full((48, 64, 3), 90, np.uint8)
    wTc = render.camera_pose(3.0, 4.0, 20.0, 0.3, 0.4)
    f = M.frame_from_ros(ros_image(rgb, "rgb8"), camera_info(), wTc, drone_id="d1", seq=5, session=11)
    assert (f.seq, f.stamp, f.session, f.image.width, f.image.height) == (5, 7.5, 11, 64, 48)
    assert (f.intrinsics.fx, f.intrinsics.cy) == (100.0, 23.5)
    np.testing.assert_array_equal(f.world_T_camera, wTc)
    with pytest.raises(ProtoError):  # not rigid: the project's Frame refuses it
        M.frame_from_ros(ros_image(rgb, "rgb8"), camera_info(), 2 * wTc, drone_id="d1", seq=6)


def test_stamps_round_trip_to_the_nanosecond():
    for t in (0.0, 1.5, 1_765_000_000.123456789, 2.9999999999):
        ros = M.stamp_to_ros(t)
        assert 0 <= ros.nanosec < 1_000_000_000
        assert M.stamp_from_ros(ros) == pytest.approx(t, abs=1e-9)
    with pytest.raises(M.RosConversionError):
        M.stamp_to_ros(-1.0)
