"""The ROS 2 types of ``common.ros2.types``: RIHS01 hashes against the values ROS 2 Jazzy publishes,
DDS names, the CDR header, and garbage refused."""

from __future__ import annotations

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic

from common.ros2 import types as T
from tests.ros2 import schemas

# Published RIHS01 hashes: /opt/ros/jazzy/share/<pkg>/msg/<Type>.json ("type_hashes"), as they appear in
# rmw_zenoh data keys (e.g. ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...1a18`` of the
# rmw_zenoh talker demo) and in the known-type tables of several public rmw_zenoh clients.
R = "RIHS01_"
PUBLISHED = {
    "std_msgs/msg/String": R + "df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "nav_msgs/msg/Path": R + "1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b",
    "nav_msgs/msg/OccupancyGrid": R + "8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7",
    "nav_msgs/msg/Odometry": R + "3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "sensor_msgs/msg/PointCloud2": R + "9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5",
    "sensor_msgs/msg/Image": R + "d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/CompressedImage": R + "15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a",
    "sensor_msgs/msg/CameraInfo": R + "b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    "geometry_msgs/msg/PoseStamped": R + "10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "geometry_msgs/msg/Twist": R + "9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "sensor_msgs/msg/Imu": R + "7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
}


@pytest.mark.parametrize("typename", sorted(PUBLISHED))
def test_type_hash_is_the_published_one(typename):
    assert T.type_hash(typename) == PUBLISHED[typename]


@pytest.mark.parametrize(
    "typename", sorted(set(PUBLISHED) - {"geometry_msgs/msg/Twist", "sensor_msgs/msg/Imu"})
)
def test_an_independent_rep_2011_hash_gives_the_published_values(typename):
    """The test-side REP-2011 implementation (tests/ros2/schemas.py) is right where a value is published."""
    assert schemas.rihs01(typename) == PUBLISHED[typename]


def test_grid_map_hash_agrees_with_the_independent_rep_2011_hash():
    """No GridMap hash is published; two implementations from the same .msg text agree."""
    assert T.type_hash("grid_map_msgs/msg/GridMap") == schemas.rihs01("grid_map_msgs/msg/GridMap")
    assert T.type_hash("grid_map_msgs/msg/GridMapInfo") == schemas.rihs01("grid_map_msgs/msg/GridMapInfo")


def test_grid_map_types_are_registered_and_hashed_from_their_definition():
    h = T.type_hash("grid_map_msgs/msg/GridMap")
    assert h.startswith("RIHS01_") and len(h) == 7 + 64
    assert h != T.type_hash("grid_map_msgs/msg/GridMapInfo")
    # The hash covers the field layout: a GridMap whose data were float64 hashes differently.
    store = T._make_typestore()
    text = T.GRID_MAP_MSG.replace("Float32MultiArray", "Float64MultiArray").replace(
        "GridMapInfo info", "grid_map_msgs/GridMapInfo info"
    )
    other = T.get_types_from_msg(text, "x_msgs/msg/G")
    store.register(other)
    assert store.hash_rihs01("x_msgs/msg/G") != h


def test_dds_names_round_trip():
    assert T.dds_type_name("nav_msgs/msg/Path") == "nav_msgs::msg::dds_::Path_"
    assert T.typename_from_dds("grid_map_msgs::msg::dds_::GridMap_") == "grid_map_msgs/msg/GridMap"
    for bad in ("Path", "nav_msgs/Path", "a//b"):
        with pytest.raises(ValueError):
            T.dds_type_name(bad)
    with pytest.raises(ValueError):
        T.typename_from_dds("nav_msgs::msg::Path")


def test_cdr_is_little_endian_with_header_and_decodes_independently():
    msg = T.ros_class("std_msgs/msg/String")(data="hello")
    data = T.to_cdr(msg, "std_msgs/msg/String")
    assert data[:4] == T.CDR_LE_HEADER
    assert int.from_bytes(data[4:8], "little") == 6  # string length with its NUL
    Path = T.ros_class("nav_msgs/msg/Path")
    path = Path(
        header=T.ros_class("std_msgs/msg/Header")(
            stamp=T.ros_class("builtin_interfaces/msg/Time")(sec=7, nanosec=5), frame_id="map"
        ),
        poses=[],
    )
    got = schemas.decode("nav_msgs/msg/Path", T.to_cdr(path, "nav_msgs/msg/Path"))
    assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id, got.poses) == (
        7,
        5,
        "map",
        [],
    )


def test_garbage_is_refused_with_value_error():
    good = T.to_cdr(T.ros_class("std_msgs/msg/String")(data="hi"), "std_msgs/msg/String")
    for bad in (b"", b"\x00\x01", b"\x07\x07\x00\x00abcd", good[:6], good + b"\x00" * 8):
        with pytest.raises(ValueError):
            T.from_cdr(bad, "std_msgs/msg/String")
    with pytest.raises(ValueError):
        T.from_cdr(np.zeros(3, np.uint8).tobytes(), "nav_msgs/msg/Path")


def test_msg_definition_names_every_dependency_and_decodes_with_mcap_ros2():
    text = T.msg_definition("grid_map_msgs/msg/GridMap")
    for dep in (
        "MSG: grid_map_msgs/GridMapInfo",
        "MSG: std_msgs/Float32MultiArray",
        "MSG: geometry_msgs/Pose",
    ):
        assert dep in text
    assert "builtin_interfaces/Time stamp" in text  # ROS 2 names, not ROS 1's "time stamp"
    Header, Time = T.ros_class("std_msgs/msg/Header"), T.ros_class("builtin_interfaces/msg/Time")
    path = T.ros_class("nav_msgs/msg/Path")(
        header=Header(stamp=Time(sec=3, nanosec=4), frame_id="map"), poses=[]
    )
    decoder = generate_dynamic("nav_msgs/Path", T.msg_definition("nav_msgs/msg/Path"))["nav_msgs/Path"]
    decoded = decoder(T.to_cdr(path, "nav_msgs/msg/Path"))
    assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec, decoded.header.frame_id) == (3, 4, "map")
