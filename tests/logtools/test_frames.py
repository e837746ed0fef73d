"""The frame conventions of the log tools: quaternions, the pitched mount, NED, interpolation, /tf_static."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.logtools.frames import (
    ENU_T_NED,
    PoseTrack,
    StaticTransforms,
    heading,
    invert,
    matrix_to_quat,
    mount_transform,
    ned_to_enu,
    quat_to_matrix,
    rigid,
)
from sim.render import camera_pose


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_quaternion_round_trip_and_known_rotation():
    # 90 degrees about z: x -> y
    R = quat_to_matrix(0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_matrix(*q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(quat_to_matrix(*matrix_to_quat(R)), R, atol=1e-12)
    with pytest.raises(ValueError, match="no rotation"):
        quat_to_matrix(0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
@pytest.mark.parametrize("pitch_deg", [0.0, 30.0, 90.0])
def test_mount_transform_on_a_level_body_is_the_simulators_camera(yaw, pitch_deg):
    pitch = math.radians(pitch_deg)
    body = rigid(rot_z(yaw), (3.0, -4.0, 20.0))
    np.testing.assert_allclose(
        body @ mount_transform(pitch), camera_pose(3.0, -4.0, 20.0, yaw, pitch), atol=1e-12
    )
    assert heading(body[:3, :3]) == pytest.approx(yaw)
    if pitch_deg < 90:  # the optical axis points where the body heads
        assert heading((body @ mount_transform(pitch))[:3, :3], axis=2) == pytest.approx(yaw)


def test_ned_pose_is_the_same_flight_in_enu():
    # a body heading north-east (NED yaw 45 deg from north), 10 m up (z_ned = -10), 3 m north 5 m east
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    ned = rigid(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), (3.0, 5.0, -10.0))
    enu = ned_to_enu(ned)
    np.testing.assert_allclose(enu[:3, 3], [5.0, 3.0, 10.0])
    assert heading(enu[:3, :3]) == pytest.approx(math.pi / 4)  # north-east is 45 deg from east too
    np.testing.assert_allclose(enu[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)  # FLU z up
    # a body heading east in NED (yaw 90 deg from north) heads east: yaw 0 from east
    ned_east = rigid(rot_z(math.pi / 2), (0.0, 0.0, -1.0))
    assert heading(ned_to_enu(ned_east)[:3, :3]) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(ENU_T_NED @ ENU_T_NED, np.eye(4))


def test_pose_track_interpolates_position_and_rotation():
    times = [0.0, 1.0, 2.0, 10.0]
    poses = [rigid(rot_z(0.1 * i), (i, 2.0 * i, 0.0)) for i in range(3)] + [
        rigid(np.eye(3), (50.0, 0.0, 0.0))
    ]
    track = PoseTrack(times[::-1], poses[::-1])  # sorted on construction
    g = 0.6  # poses 1 s apart are within 2 g: interpolated; the 8 s from 2 to 10 s are a hole
    mid = track.at(0.5, max_gap_s=g)
    assert mid is not None
    np.testing.assert_allclose(mid[:3, 3], [0.5, 1.0, 0.0])
    np.testing.assert_allclose(mid[:3, :3], rot_z(0.05), atol=1e-12)
    np.testing.assert_allclose(track.at(0.1, g)[:3, :3], rot_z(0.01), atol=1e-12)  # type: ignore[index]
    assert track.at(-0.5, g) is not None and track.at(-0.7, g) is None  # before the track
    assert track.at(2.5, g) is not None and track.at(5.0, g) is None  # in the hole
    np.testing.assert_allclose(track.at(2.5, g)[:3, 3], [2.0, 4.0, 0.0])  # type: ignore[index]  # nearest
    assert track.at(10.7, g) is None and track.at(10.5, g) is not None
    assert track.at(0.5, 0.4) is None  # poses 1 s apart, more than 2 x 0.4: a hole


def test_static_transforms_chain_and_inverse():
    tf = StaticTransforms()
    a = rigid(rot_z(0.3), (1.0, 0.0, 0.0))
    b = rigid(rot_z(-0.1), (0.0, 2.0, 0.5))
    c = rigid(np.eye(3), (0.0, 0.0, 3.0))
    tf.add("base_link", "camera_link", a)
    tf.add("/camera_link", "camera_optical_frame", b)
    tf.add("base_link", "imu", c)
    np.testing.assert_allclose(tf.lookup("base_link", "camera_optical_frame"), a @ b, atol=1e-12)
    np.testing.assert_allclose(tf.lookup("camera_optical_frame", "base_link"), invert(a @ b), atol=1e-12)
    np.testing.assert_allclose(tf.lookup("imu", "camera_optical_frame"), invert(c) @ a @ b, atol=1e-12)
    np.testing.assert_allclose(tf.lookup("imu", "imu"), np.eye(4))
    assert tf.lookup("base_link", "lidar") is None
