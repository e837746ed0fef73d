"""A second, independent CDR implementation for the bridge's tests: mcap_ros2's dynamic decoder and
encoder, driven by ``.msg`` definitions written out here from the ROS 2 Jazzy interface packages
(common_interfaces, rcl_interfaces, ANYbotics/grid_map), not taken from rosbags; and a REP-2011 type
hash of those definitions (:func:`rihs01`), independent of rosbags' one.

``decode(typename, payload)`` -> a ``SimpleNamespace`` tree; ``encode(typename, dict)`` -> CDR bytes.
"""

from __future__ import annotations

import hashlib
import json
from functools import cache
from types import SimpleNamespace
from typing import Any

import numpy as np
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

SEP = "=" * 80

DEFS: dict[str, str] = {
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\nPose pose",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance",
    "geometry_msgs/Twist": "Vector3 linear\nVector3 angular",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist"
    ),
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses",
    "nav_msgs/MapMetaData": (
        "builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\nuint32 height\n"
        "geometry_msgs/Pose origin"
    ),
    "nav_msgs/OccupancyGrid": "std_msgs/Header header\nMapMetaData info\nint8[] data",
    "sensor_msgs/PointField": (
        "uint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\nuint8 UINT16 = 4\nuint8 INT32 = 5\n"
        "uint8 UINT32 = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n"
        "string name\nuint32 offset\nuint8 datatype\nuint32 count"
    ),
    "sensor_msgs/PointCloud2": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n"
        "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense"
    ),
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify"
    ),
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "RegionOfInterest roi"
    ),
    "std_msgs/MultiArrayDimension": "string label\nuint32 size\nuint32 stride",
    "std_msgs/MultiArrayLayout": "MultiArrayDimension[] dim\nuint32 data_offset",
    "std_msgs/Float32MultiArray": "MultiArrayLayout layout\nfloat32[] data",
    "grid_map_msgs/GridMapInfo": (
        "float64 resolution\nfloat64 length_x\nfloat64 length_y\ngeometry_msgs/Pose pose"
    ),
    "grid_map_msgs/GridMap": (
        "std_msgs/Header header\nGridMapInfo info\nstring[] layers\nstring[] basic_layers\n"
        "std_msgs/Float32MultiArray[] data\nuint16 outer_start_index\nuint16 inner_start_index"
    ),
}

_POSE = ["geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion"]
DEPS: dict[str, list[str]] = {
    "geometry_msgs/PoseStamped": ["std_msgs/Header", *_POSE],
    "nav_msgs/Odometry": [
        "std_msgs/Header", "geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose", "geometry_msgs/Point",
        "geometry_msgs/Quaternion", "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist",
        "geometry_msgs/Vector3",
    ],
    "nav_msgs/Path": ["std_msgs/Header", "geometry_msgs/PoseStamped", *_POSE],
    "nav_msgs/OccupancyGrid": ["std_msgs/Header", "nav_msgs/MapMetaData", *_POSE],
    "sensor_msgs/PointCloud2": ["std_msgs/Header", "sensor_msgs/PointField"],
    "sensor_msgs/Image": ["std_msgs/Header"],
    "sensor_msgs/CompressedImage": ["std_msgs/Header"],
    "sensor_msgs/CameraInfo": ["std_msgs/Header", "sensor_msgs/RegionOfInterest"],
    "grid_map_msgs/GridMap": [
        "std_msgs/Header", "grid_map_msgs/GridMapInfo", "geometry_msgs/Pose", "geometry_msgs/Point",
        "geometry_msgs/Quaternion", "std_msgs/Float32MultiArray", "std_msgs/MultiArrayLayout",
        "std_msgs/MultiArrayDimension",
    ],
}  # fmt: skip


def short(typename: str) -> str:
    """``nav_msgs/msg/Path`` -> ``nav_msgs/Path``."""
    pkg, _, name = typename.split("/")
    return f"{pkg}/{name}"


def schema_text(typename: str) -> str:
    """The concatenated definition (main type, then ``MSG:`` blocks) mcap_ros2 reads."""
    name = short(typename)
    blocks = [DEFS[name]] + [f"{SEP}\nMSG: {dep}\n{DEFS[dep]}" for dep in DEPS.get(name, [])]
    return "\n".join(blocks)


@cache
def _decoder(typename: str) -> Any:
    return generate_dynamic(short(typename), schema_text(typename))[short(typename)]


@cache
def _encoder(typename: str) -> Any:
    return serialize_dynamic(short(typename), schema_text(typename))[short(typename)]


def decode(typename: str, payload: bytes) -> SimpleNamespace:
    """mcap_ros2's decoding of a CDR payload (with its 4-byte header)."""
    return _decoder(typename)(payload)


def encode(typename: str, value: dict[str, Any]) -> bytes:
    """mcap_ros2's CDR encoding of a message given as nested dicts."""
    return bytes(_encoder(typename)(value))


def time_dict(t: float) -> dict[str, int]:
    sec = int(t)
    return {"sec": sec, "nanosec": int(round((t - sec) * 1e9))}


def header_dict(t: float, frame_id: str) -> dict[str, Any]:
    return {"stamp": time_dict(t), "frame_id": frame_id}


def pose_dict(T: Any) -> dict[str, Any]:
    """A geometry_msgs/Pose dict of a rigid (4, 4) transform (quaternion by Shepperd's method)."""
    R = np.asarray(T, dtype=float)[:3, :3]
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * (tr + 1.0) ** 0.5
        w, x, y, z = s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * (1.0 + R[0, 0] - R[1, 1] - R[2, 2]) ** 0.5
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * (1.0 + R[1, 1] - R[0, 0] - R[2, 2]) ** 0.5
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * (1.0 + R[2, 2] - R[0, 0] - R[1, 1]) ** 0.5
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4
    t = np.asarray(T, dtype=float)[:3, 3]
    return {
        "position": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
        "orientation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)},
    }


# ------------------------------------------------------------- REP-2011 type hashes, independently
DEFS["builtin_interfaces/Time"] = "int32 sec\nuint32 nanosec"
DEFS["std_msgs/String"] = "string data"

_PRIMITIVE_IDS = {
    "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
    "float32": 10, "float64": 11, "char": 13, "bool": 15, "byte": 16, "string": 17, "wstring": 18,
}  # fmt: skip
"""type_description_interfaces/msg/FieldType ids; an array adds 48, a bounded sequence 96, a sequence 144."""
_NESTED = 1


def _full(name: str, pkg: str) -> str:
    """``Pose`` in ``geometry_msgs`` -> ``geometry_msgs/msg/Pose``; ``std_msgs/Header`` ->
    ``std_msgs/msg/Header``."""
    if "/" in name:
        p, n = name.split("/")[0], name.split("/")[-1]
        return f"{p}/msg/{n}"
    return f"{pkg}/msg/{name}"


def _fields(typename: str) -> list[dict[str, Any]]:
    pkg = typename.split("/")[0]
    out = []
    for line in DEFS[short(typename)].splitlines():
        line = line.split("#")[0].strip()
        if not line or "=" in line.split()[1] or (len(line.split()) > 2 and line.split()[2] == "="):
            continue  # a blank line or a constant (constants are not part of the hash)
        ftype, fname = line.split()[:2]
        base, capacity, offset = ftype, 0, 0
        if ftype.endswith("[]"):
            base, offset = ftype[:-2], 144
        elif ftype.endswith("]"):
            base, n = ftype[:-1].split("[")
            capacity, offset = int(n), 48
        if base in _PRIMITIVE_IDS:
            tid, nested = _PRIMITIVE_IDS[base], ""
        else:
            tid, nested = _NESTED, _full(base, pkg)
        out.append({"name": fname, "type": {"type_id": tid + offset, "capacity": capacity,
                                              "string_capacity": 0, "nested_type_name": nested}})  # fmt: skip
    return out


def rihs01(typename: str) -> str:
    """REP-2011 RIHS01 hash of ``typename`` from the .msg text of :data:`DEFS`, written out here
    (rosidl_generator_type_description: the type and every type it references, sorted, as JSON with
    ``", "`` / ``": "`` separators, default values and constants left out, SHA-256)."""
    refs: dict[str, list[dict[str, Any]]] = {}
    todo = [typename]
    while todo:
        for f in _fields(todo.pop()):
            nested = f["type"]["nested_type_name"]
            if nested and nested not in refs:
                refs[nested] = _fields(nested)
                todo.append(nested)
    desc = {
        "type_description": {"type_name": typename, "fields": _fields(typename)},
        "referenced_type_descriptions": [{"type_name": n, "fields": refs[n]} for n in sorted(refs)],
    }
    text = json.dumps(desc, separators=(", ", ": "))
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()
