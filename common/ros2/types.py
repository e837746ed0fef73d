"""The ROS 2 message types the bridge speaks, their CDR encoding and their REP-2011 type hashes.

The CDR implementation is rosbags' (``rosbags.typesys``, the ROS 2 Jazzy store), with the two
``grid_map_msgs`` types (not in the store) registered from their ``.msg`` text
(``ANYbotics/grid_map``, ``grid_map_msgs/msg/GridMap.msg`` and ``GridMapInfo.msg``, ROS 2 branches).

Type hashes are RIHS01 (REP-2011): ``"RIHS01_"`` + the hex SHA-256 of the type description JSON
(the type and every type it references, field names, type ids, capacities, sorted). rosbags computes
them (``Typestore.hash_rihs01``); ``tests/common/test_ros2_types.py`` checks them against the values
published by ROS 2 Jazzy (``/opt/ros/jazzy/share/<pkg>/msg/<Type>.json``), e.g. ``std_msgs/msg/String``
= ``RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18``. rmw_zenoh puts the
hash in every data key, so a wrong hash means a ROS 2 node never matches the topic.

Payloads are CDR with the 4-byte encapsulation header ``00 01 00 00`` (CDR, little-endian), which is
what rmw_zenoh (Fast-CDR) writes and reads.
"""

from __future__ import annotations

from functools import cache
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

CDR_LE_HEADER = b"\x00\x01\x00\x00"
"""Encapsulation header of a little-endian CDR payload (representation id CDR_LE, options 0)."""

GRID_MAP_INFO_MSG = """\
# Resolution of the grid [m/cell].
float64 resolution
# Length in x-direction [m].
float64 length_x
# Length in y-direction [m].
float64 length_y
# Pose of the grid map center in the frame defined in `header` [m].
geometry_msgs/Pose pose
"""
"""``grid_map_msgs/msg/GridMapInfo`` (ANYbotics/grid_map, ROS 2)."""

GRID_MAP_MSG = """\
# Header (time and frame)
std_msgs/Header header
# Grid map header
GridMapInfo info
# Grid map layer names.
string[] layers
# Grid map basic layer names (optional).
string[] basic_layers
# Grid map data.
std_msgs/Float32MultiArray[] data
# Row start index (default 0).
uint16 outer_start_index
# Column start index (default 0).
uint16 inner_start_index
"""
"""``grid_map_msgs/msg/GridMap`` (ANYbotics/grid_map, ROS 2)."""

EXTRA_MSGS = {
    "grid_map_msgs/msg/GridMapInfo": GRID_MAP_INFO_MSG,
    "grid_map_msgs/msg/GridMap": GRID_MAP_MSG,
}
"""Types the Jazzy store lacks, as ``.msg`` text, registered in :data:`TYPESTORE`."""


def _make_typestore() -> Any:
    store = get_typestore(Stores.ROS2_JAZZY)  # a fresh store: registering changes no other user's
    types: dict[str, Any] = {}
    for name, text in EXTRA_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


TYPESTORE = _make_typestore()
"""The rosbags typestore: ROS 2 Jazzy plus :data:`EXTRA_MSGS`."""


def ros_class(typename: str) -> Any:
    """The rosbags message class of ``typename`` (``"nav_msgs/msg/Path"``); ``KeyError`` if unknown."""
    return TYPESTORE.types[typename]


def dds_type_name(typename: str) -> str:
    """The DDS-mangled name rmw_zenoh puts in keys and tokens: ``nav_msgs/msg/Path`` ->
    ``nav_msgs::msg::dds_::Path_``."""
    parts = typename.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"{typename!r} is not a ROS 2 type name like pkg/msg/Type")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def typename_from_dds(dds_name: str) -> str:
    """Inverse of :func:`dds_type_name`: ``nav_msgs::msg::dds_::Path_`` -> ``nav_msgs/msg/Path``."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or len(parts[3]) < 2:
        raise ValueError(f"{dds_name!r} is not a DDS type name like pkg::msg::dds_::Type_")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


@cache
def type_hash(typename: str) -> str:
    """The RIHS01 type hash (REP-2011) of ``typename``, e.g. ``"RIHS01_df66...1a18"``."""
    return str(TYPESTORE.hash_rihs01(typename))


@cache
def msg_definition(typename: str) -> str:
    """The concatenated ``.msg`` definition (the type, then ``MSG: pkg/Type`` blocks of every type it
    uses) with ROS 2 names (``builtin_interfaces/Time stamp`` in a Header), as MCAP's ``ros2msg``
    schema encoding and rosbag2 store it."""
    text, _ = TYPESTORE.generate_msgdef(typename, ros_version=2)
    return str(text)


def to_cdr(msg: Any, typename: str) -> bytes:
    """Serialize a rosbags message object to CDR bytes (little-endian, with :data:`CDR_LE_HEADER`)."""
    return bytes(TYPESTORE.serialize_cdr(msg, typename))


def from_cdr(data: bytes | memoryview, typename: str) -> Any:
    """Deserialize CDR bytes (either endianness) into a rosbags message object of ``typename``.

    Raises ``ValueError`` for a payload that is not CDR of that type (too short, bad header,
    truncated, trailing garbage beyond alignment padding)."""
    raw = bytes(data)
    if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
        raise ValueError(f"not a CDR payload (header {raw[:4].hex() or 'missing'})")
    try:
        return TYPESTORE.deserialize_cdr(raw, typename)
    except Exception as e:  # rosbags raises assorted errors (struct.error, IndexError, ...) on bad bytes
        raise ValueError(f"cannot decode {typename} from {len(raw)} bytes: {e}") from e


__all__ = [
    "CDR_LE_HEADER",
    "EXTRA_MSGS",
    "TYPESTORE",
    "dds_type_name",
    "from_cdr",
    "msg_definition",
    "ros_class",
    "to_cdr",
    "type_hash",
    "typename_from_dds",
]
