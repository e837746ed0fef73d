"""Conversions between the project's wire messages (``proto.messages``) and ROS 2 messages
(rosbags message objects; :func:`common.ros2.types.to_cdr` / ``from_cdr`` turn them into CDR bytes).

Frames (REP 103, REP 105): the ROS ``map`` frame is the project's world frame, x east, y north, z up,
metres (ENU), so positions pass unchanged and a yaw is counter-clockwise from east in both. A drone
body frame (``base_link``, REP 103) is x forward, y left, z up. A camera *optical* frame
(``*_optical_frame``) is z forward, x right, y down: exactly the OpenCV camera of the project's
``world_T_camera``; a camera *link* frame (``camera_link``) is x forward, y left, z up, and
``world_T_optical = world_T_link @ LINK_T_OPTICAL``. A body pose with a camera mount pitched down by
``pitch`` radians gives ``world_T_optical = world_T_base @ mount_transform(pitch, offset)``, which is
the simulator's ``sim.render.camera_pose`` for a camera at the body.

Out (project -> ROS):

* :func:`gridmap_from_heightmap` ``HeightMap`` -> ``grid_map_msgs/msg/GridMap`` (layers ``elevation``,
  metres, NaN unknown, and ``confidence`` in [0, 1]); :func:`heightmap_layers_from_gridmap` reads one back.
* :func:`occupancy_from_heightmap` ``HeightMap`` -> ``nav_msgs/msg/OccupancyGrid`` at a flight altitude.
* :func:`path_to_ros` ``Path`` -> ``nav_msgs/msg/Path``; :func:`waypoints_from_ros` reads one back.
* :func:`pointcloud_from_keypoints` ``Keypoints`` -> ``sensor_msgs/msg/PointCloud2`` (x, y, z float32);
  :func:`points_from_pointcloud` reads x, y, z of any PointCloud2.

In (ROS -> project):

* :func:`frame_from_ros` ``sensor_msgs/msg/Image`` (rgb8, bgr8, mono8) or ``CompressedImage`` (jpeg,
  png) + ``CameraInfo`` + a camera pose -> ``Frame``; :func:`camera_pose_from_ros` makes that pose
  from a ``PoseStamped`` / ``Odometry`` of the optical frame, the camera link or the body.
* :func:`pose_from_ros` ``geometry_msgs/msg/PoseStamped`` or ``nav_msgs/msg/Odometry`` -> ``Pose``.
* :func:`goal_from_ros` ``geometry_msgs/msg/PoseStamped`` -> ``Goal``.

Every function raises :class:`RosConversionError` (a ``ValueError``) for a ROS message it cannot turn
into a valid project message, and lets ``proto.ProtoError`` through where the project message refuses
a value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.ros2.types import ros_class
from proto.image import image_header
from proto.messages import Frame, Goal, HeightMap, Image, Intrinsics, Keypoints, Path, Pose

MAP_FRAME = "map"
"""Default ``frame_id`` of everything in the world frame (REP 105)."""
ELEVATION = "elevation"
"""GridMap layer of the heights, metres above ground, NaN = unknown (grid_map's usual name)."""
CONFIDENCE = "confidence"
"""GridMap layer of the per-cell confidence in [0, 1] (0 where unknown)."""
OCCUPIED = 100
FREE = 0
UNKNOWN = -1
POINTFIELD_FLOAT32 = 7
POINTFIELD_FLOAT64 = 8

LINK_T_OPTICAL = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
"""float64 (4, 4): the optical frame (z forward, x right, y down) in a camera link / body frame
(x forward, y left, z up): optical x = -link y, optical y = -link z, optical z = link x."""

POSE_FRAMES = ("optical", "link", "base")
"""What the pose given with images is the pose of: the camera optical frame, the camera link frame,
or the drone body (with a camera mount, :func:`mount_transform`)."""


class RosConversionError(ValueError):
    """A ROS message that cannot become a project message (type, encoding, size, frame)."""

    def __init__(self, typename: str, reason: str) -> None:
        super().__init__(f"{typename}: {reason}")
        self.typename = typename
        self.reason = reason


# --------------------------------------------------------------------------------------- basics
def _cls(typename: str) -> Any:
    return ros_class(typename)


def _typename(msg: Any) -> str:
    return str(getattr(msg, "__msgtype__", type(msg).__name__))


def stamp_to_ros(t: float) -> Any:
    """Seconds since the Unix epoch -> ``builtin_interfaces/msg/Time`` (sec, nanosec)."""
    if not math.isfinite(t) or t < 0:
        raise RosConversionError("builtin_interfaces/msg/Time", f"stamp {t!r} is not a finite time >= 0")
    sec = math.floor(t)
    nsec = round((t - sec) * 1e9)
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return _cls("builtin_interfaces/msg/Time")(sec=int(sec), nanosec=int(nsec))


def stamp_from_ros(stamp: Any) -> float:
    """``builtin_interfaces/msg/Time`` -> seconds since the Unix epoch (float)."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def header(stamp: float, frame_id: str = MAP_FRAME) -> Any:
    """A ``std_msgs/msg/Header``."""
    return _cls("std_msgs/msg/Header")(stamp=stamp_to_ros(stamp), frame_id=frame_id)


def quaternion_from_yaw(yaw: float) -> Any:
    """A ``geometry_msgs/msg/Quaternion`` of a rotation by ``yaw`` radians about z (CCW from east)."""
    return _cls("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def rotation_from_quaternion(q: Any, typename: str = "geometry_msgs/msg/Quaternion") -> np.ndarray:
    """float64 (3, 3) rotation of a quaternion (normalised); refuses a zero or non-finite one."""
    v = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    n = float(np.linalg.norm(v))
    if not np.all(np.isfinite(v)) or n < 1e-6:
        raise RosConversionError(typename, f"orientation {v.tolist()} is not a rotation quaternion")
    x, y, z, w = v / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_from_rotation(R: np.ndarray) -> float:
    """Heading of the x axis of ``R`` (float (3, 3)) in the world, radians CCW from east."""
    return math.atan2(float(R[1, 0]), float(R[0, 0]))


def _pose_of(msg: Any) -> tuple[Any, Any, str]:
    """(geometry_msgs/Pose, header, typename) of a PoseStamped or an Odometry."""
    typename = _typename(msg)
    if typename == "geometry_msgs/msg/PoseStamped":
        return msg.pose, msg.header, typename
    if typename == "nav_msgs/msg/Odometry":
        return msg.pose.pose, msg.header, typename
    raise RosConversionError(
        typename, "a pose comes as geometry_msgs/msg/PoseStamped or nav_msgs/msg/Odometry"
    )


def pose_matrix_from_ros(msg: Any) -> np.ndarray:
    """float64 (4, 4) ``frame_T_child`` of a PoseStamped (or Odometry): the pose's frame in its
    ``header.frame_id`` frame."""
    pose, _, typename = _pose_of(msg)
    p = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise RosConversionError(typename, f"position {p.tolist()} is not finite")
    T = np.eye(4)
    T[:3, :3] = rotation_from_quaternion(pose.orientation, typename)
    T[:3, 3] = p
    return T


def check_frame_id(msg: Any, expected: str) -> None:
    """Refuse a stamped message whose ``header.frame_id`` is not ``expected`` (the bridge has no TF;
    a leading ``/`` is ignored, as tf2 does)."""
    got = str(msg.header.frame_id).lstrip("/")
    if got != expected.lstrip("/"):
        raise RosConversionError(_typename(msg), f"frame_id {got!r} is not the map frame {expected!r}")


# ------------------------------------------------------------------------------------- out: map
def _multiarray(layer: np.ndarray) -> Any:
    """``std_msgs/msg/Float32MultiArray`` of a grid_map layer matrix ``(size_x, size_y)``, column-major
    as grid_map_ros writes it (dim 0 ``column_index``, dim 1 ``row_index``)."""
    size_x, size_y = layer.shape
    dim = _cls("std_msgs/msg/MultiArrayDimension")
    layout = _cls("std_msgs/msg/MultiArrayLayout")(
        dim=[
            dim(label="column_index", size=size_y, stride=size_x * size_y),
            dim(label="row_index", size=size_x, stride=size_x),
        ],
        data_offset=0,
    )
    data = np.ascontiguousarray(layer.T, dtype=np.float32).ravel()  # column-major of (size_x, size_y)
    return _cls("std_msgs/msg/Float32MultiArray")(layout=layout, data=data)


def _to_gridmap_matrix(grid: np.ndarray) -> np.ndarray:
    """Project grid ``(H, W)`` (row r along +y from y0, column c along +x from x0) -> grid_map matrix
    ``(size_x=W, size_y=H)`` whose index (0, 0) is the cell of largest x and y (grid_map's index i
    grows towards -x, j towards -y)."""
    return np.asarray(grid)[::-1, ::-1].T


def _from_gridmap_matrix(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_to_gridmap_matrix`."""
    return np.asarray(m).T[::-1, ::-1]


def gridmap_from_heightmap(hm: HeightMap, frame_id: str = MAP_FRAME) -> Any:
    """``grid_map_msgs/msg/GridMap`` of a whole height map.

    Layers ``elevation`` (float32 metres above ground, NaN = unknown) and ``confidence`` ([0, 1]); the
    basic layer is ``elevation``. The map's centre is ``(x0 + W res / 2, y0 + H res / 2)``, its lengths
    ``length_x = W res`` (columns, east) and ``length_y = H res`` (rows, north), orientation identity.
    grid_map index ``(i, j)`` is project cell ``(r, c) = (H - 1 - j, W - 1 - i)`` (grid_map's first cell
    is the north-east corner); the data start indices are 0.
    """
    h, w = hm.shape
    Pose_ = _cls("geometry_msgs/msg/Pose")
    centre = _cls("geometry_msgs/msg/Point")(x=hm.x0 + w * hm.res / 2, y=hm.y0 + h * hm.res / 2, z=0.0)
    info = _cls("grid_map_msgs/msg/GridMapInfo")(
        resolution=float(hm.res),
        length_x=float(w * hm.res),
        length_y=float(h * hm.res),
        pose=Pose_(position=centre, orientation=quaternion_from_yaw(0.0)),
    )
    return _cls("grid_map_msgs/msg/GridMap")(
        header=header(hm.stamp, frame_id),
        info=info,
        layers=[ELEVATION, CONFIDENCE],
        basic_layers=[ELEVATION],
        data=[_multiarray(_to_gridmap_matrix(hm.heights)), _multiarray(_to_gridmap_matrix(hm.confidence))],
        outer_start_index=0,
        inner_start_index=0,
    )


@dataclass(frozen=True)
class GridLayers:
    """The layers of a GridMap on the project's grid (:func:`heightmap_layers_from_gridmap`)."""

    x0: float
    """World x of the grid's corner (column 0 edge), metres."""
    y0: float
    """World y of the grid's corner (row 0 edge), metres."""
    res: float
    """Cell size, metres."""
    layers: dict[str, np.ndarray]
    """Layer name -> float32 (H, W), row r along +y, column c along +x."""
    frame_id: str
    stamp: float


def heightmap_layers_from_gridmap(msg: Any) -> GridLayers:
    """Every layer of a ``grid_map_msgs/msg/GridMap`` on the project's grid (inverse of
    :func:`gridmap_from_heightmap`; takes column- or row-major layers and non-zero start indices of
    grid_map's circular buffer). Refuses a rotated map or sizes that disagree."""
    typename = "grid_map_msgs/msg/GridMap"
    info = msg.info
    res = float(info.resolution)
    if not (math.isfinite(res) and res > 0):
        raise RosConversionError(typename, f"resolution {res!r} is not > 0")
    size_x, size_y = round(info.length_x / res), round(info.length_y / res)
    if size_x < 1 or size_y < 1 or abs(size_x * res - info.length_x) > 1e-6 * max(1.0, info.length_x):
        raise RosConversionError(typename, f"lengths {info.length_x} x {info.length_y} are no whole cells")
    R = rotation_from_quaternion(info.pose.orientation, typename)
    if abs(yaw_from_rotation(R)) > 1e-6 or abs(R[2, 2] - 1.0) > 1e-6:
        raise RosConversionError(typename, "a rotated grid map cannot be put on the world grid")
    if len(msg.layers) != len(msg.data):
        raise RosConversionError(typename, f"{len(msg.layers)} layer names for {len(msg.data)} arrays")
    layers: dict[str, np.ndarray] = {}
    for name, arr in zip(msg.layers, msg.data):
        data = np.asarray(arr.data, dtype=np.float32)
        dims = arr.layout.dim
        if data.size - int(arr.layout.data_offset) != size_x * size_y or len(dims) != 2:
            raise RosConversionError(
                typename, f"layer {name!r}: {data.size} values for {size_x}x{size_y} cells"
            )
        data = data[int(arr.layout.data_offset) :]
        if dims[0].label == "row_index":  # row-major (size_x, size_y)
            m = data.reshape(size_x, size_y)
        else:  # grid_map_ros default: column-major
            m = data.reshape(size_y, size_x).T
        m = np.roll(m, (-int(msg.outer_start_index), -int(msg.inner_start_index)), axis=(0, 1))
        layers[str(name)] = np.ascontiguousarray(_from_gridmap_matrix(m), dtype=np.float32)
    p = info.pose.position
    return GridLayers(
        x0=float(p.x - info.length_x / 2),
        y0=float(p.y - info.length_y / 2),
        res=res,
        layers=layers,
        frame_id=str(msg.header.frame_id),
        stamp=stamp_from_ros(msg.header.stamp),
    )


def occupancy_values(heights: np.ndarray, altitude: float, margin: float) -> np.ndarray:
    """int8 (H, W) of ``heights`` (float (H, W) metres, NaN unknown): ``100`` where the cell rises above
    ``altitude - margin`` (the drone at ``altitude`` would hit it or pass closer than ``margin``),
    ``0`` where it is lower, ``-1`` where unknown."""
    h = np.asarray(heights, dtype=np.float32)
    out = np.where(h > altitude - margin, OCCUPIED, FREE).astype(np.int8)
    out[~np.isfinite(h)] = UNKNOWN
    return out


def occupancy_from_heightmap(
    hm: HeightMap, altitude: float, margin: float = 2.0, frame_id: str = MAP_FRAME
) -> Any:
    """``nav_msgs/msg/OccupancyGrid`` of a height map at a flight altitude (:func:`occupancy_values`).

    OccupancyGrid's cell ``(row, col)`` = ``data[row * width + col]`` with ``info.origin`` at the corner
    of cell (0, 0), rows along +y: the project's grid as it is (``origin = (x0, y0, 0)``, identity
    orientation, ``width = W``, ``height = H``).
    """
    if not (math.isfinite(altitude) and math.isfinite(margin) and margin >= 0):
        raise RosConversionError(
            "nav_msgs/msg/OccupancyGrid", f"altitude {altitude} / margin {margin} not finite"
        )
    h, w = hm.shape
    origin = _cls("geometry_msgs/msg/Pose")(
        position=_cls("geometry_msgs/msg/Point")(x=float(hm.x0), y=float(hm.y0), z=0.0),
        orientation=quaternion_from_yaw(0.0),
    )
    info = _cls("nav_msgs/msg/MapMetaData")(
        map_load_time=stamp_to_ros(hm.stamp), resolution=float(hm.res), width=w, height=h, origin=origin
    )
    data = occupancy_values(hm.heights, altitude, margin).ravel()
    return _cls("nav_msgs/msg/OccupancyGrid")(header=header(hm.stamp, frame_id), info=info, data=data)


# ------------------------------------------------------------------------------ out: path, points
def path_to_ros(path: Path, frame_id: str = MAP_FRAME) -> Any:
    """``nav_msgs/msg/Path`` of a planned path: one PoseStamped per waypoint (x, y, z metres), each
    facing the next waypoint (the last one the direction it was reached from; a single waypoint faces
    east). ``no-path`` gives an empty Path."""
    wps = np.asarray(path.waypoints, dtype=np.float64).reshape(-1, 3)
    hdr = header(path.stamp, frame_id)
    PoseStamped = _cls("geometry_msgs/msg/PoseStamped")
    Pose_ = _cls("geometry_msgs/msg/Pose")
    Point = _cls("geometry_msgs/msg/Point")
    poses = []
    yaw = 0.0
    for i, (x, y, z) in enumerate(wps):
        j = i + 1 if i + 1 < len(wps) else i
        k = j - 1 if j == i else i
        d = wps[j] - wps[k]
        if abs(d[0]) + abs(d[1]) > 1e-9:
            yaw = math.atan2(float(d[1]), float(d[0]))
        pose = Pose_(position=Point(x=float(x), y=float(y), z=float(z)), orientation=quaternion_from_yaw(yaw))
        poses.append(PoseStamped(header=hdr, pose=pose))
    return _cls("nav_msgs/msg/Path")(header=hdr, poses=poses)


def waypoints_from_ros(msg: Any) -> np.ndarray:
    """float64 (M, 3) positions of a ``nav_msgs/msg/Path``."""
    pts = [(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in msg.poses]
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


def pointcloud_from_keypoints(kp: Keypoints, frame_id: str = MAP_FRAME) -> Any:
    """``sensor_msgs/msg/PointCloud2`` of SLAM keypoints (world frame): fields x, y, z float32 at
    offsets 0, 4, 8, point_step 12, one row (height 1, width N), little-endian, dense."""
    pts = np.ascontiguousarray(kp.points, dtype="<f4").reshape(-1, 3)
    PointField = _cls("sensor_msgs/msg/PointField")
    fields = [
        PointField(name=n, offset=4 * i, datatype=POINTFIELD_FLOAT32, count=1) for i, n in enumerate("xyz")
    ]
    n = int(pts.shape[0])
    return _cls("sensor_msgs/msg/PointCloud2")(
        header=header(kp.stamp, frame_id),
        height=1,
        width=n,
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=12 * n,
        data=np.frombuffer(pts.tobytes(), dtype=np.uint8),
        is_dense=bool(np.all(np.isfinite(pts))),
    )


def points_from_pointcloud(msg: Any) -> np.ndarray:
    """float32 (N, 3) x, y, z of any ``sensor_msgs/msg/PointCloud2`` with float32 or float64 x, y, z
    fields (any offsets, padding, row step or endianness)."""
    typename = "sensor_msgs/msg/PointCloud2"
    by_name = {f.name: f for f in msg.fields}
    order = ">" if msg.is_bigendian else "<"
    h, w, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    raw = np.asarray(msg.data, dtype=np.uint8).tobytes()
    if row_step < w * step or len(raw) < h * row_step:
        raise RosConversionError(typename, f"{len(raw)} data bytes for {h} rows of {row_step}")
    out = np.empty((h * w, 3), dtype=np.float32)
    for k, name in enumerate("xyz"):
        f = by_name.get(name)
        if f is None or f.datatype not in (POINTFIELD_FLOAT32, POINTFIELD_FLOAT64):
            raise RosConversionError(typename, f"field {name!r} missing or not float32/float64")
        size = 4 if f.datatype == POINTFIELD_FLOAT32 else 8
        if f.offset + size > step:
            raise RosConversionError(typename, f"field {name!r} at {f.offset} beyond point_step {step}")
        dt = np.dtype(f"{order}f{size}")
        for r in range(h):
            row = np.frombuffer(raw, dtype=np.uint8, count=w * step, offset=r * row_step).reshape(w, step)
            out[r * w : (r + 1) * w, k] = row[:, f.offset : f.offset + size].copy().view(dt).ravel()
    return out


# ----------------------------------------------------------------------------- in: poses, goals
def pose_from_ros(msg: Any, drone_id: str, seq: int, session: int | None = None) -> Pose:
    """``Pose`` (x, y, z metres, yaw CCW from east) of a drone body ``PoseStamped`` / ``Odometry`` in
    the map frame; the stamp is the header's."""
    T = pose_matrix_from_ros(msg)
    _, hdr, _ = _pose_of(msg)
    return Pose(
        drone_id=drone_id,
        seq=seq,
        x=float(T[0, 3]),
        y=float(T[1, 3]),
        z=float(T[2, 3]),
        yaw=yaw_from_rotation(T[:3, :3]),
        stamp=stamp_from_ros(hdr.stamp),
        session=session,
    )


def goal_from_ros(msg: Any, drone_id: str, goal_id: int, altitude: float) -> Goal:
    """``Goal`` of a ``geometry_msgs/msg/PoseStamped`` (e.g. RViz's "2D Goal Pose") in the map frame:
    x, y from its position; z its position's z when above 0, else ``altitude`` (RViz puts goals at
    z = 0; the planner flies at its altitude). The orientation is ignored."""
    if _typename(msg) != "geometry_msgs/msg/PoseStamped":
        raise RosConversionError(_typename(msg), "a goal comes as geometry_msgs/msg/PoseStamped")
    T = pose_matrix_from_ros(msg)
    z = float(T[2, 3])
    return Goal(
        drone_id=drone_id,
        goal_id=goal_id,
        x=float(T[0, 3]),
        y=float(T[1, 3]),
        z=z if z > 0 else float(altitude),
        stamp=stamp_from_ros(msg.header.stamp),
    )


def mount_transform(pitch: float, offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """float64 (4, 4) ``base_T_optical`` of a camera on a drone body (REP 103 x forward, y left, z up),
    looking forward and pitched down by ``pitch`` radians, at ``offset`` metres in the body frame."""
    c, s = math.cos(pitch), math.sin(pitch)
    base_T_link = np.eye(4)
    base_T_link[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]  # about +y: positive = nose down
    base_T_link[:3, 3] = offset
    return base_T_link @ LINK_T_OPTICAL


def camera_pose_from_ros(
    msg: Any, pose_frame: str = "optical", base_T_optical: np.ndarray | None = None
) -> np.ndarray:
    """float64 (4, 4) ``world_T_camera`` (OpenCV / optical axes) from a ``PoseStamped`` / ``Odometry``
    in the map frame of

    * ``"optical"``: the camera optical frame (z forward, x right, y down) -- used as it is;
    * ``"link"``: the camera link frame (x forward, y left, z up) -- times :data:`LINK_T_OPTICAL`;
    * ``"base"``: the drone body -- times ``base_T_optical`` (:func:`mount_transform`).
    """
    T = pose_matrix_from_ros(msg)
    if pose_frame == "optical":
        return T
    if pose_frame == "link":
        return T @ LINK_T_OPTICAL
    if pose_frame == "base":
        if base_T_optical is None:
            raise ValueError('pose_frame "base" needs base_T_optical (mount_transform)')
        return T @ np.asarray(base_T_optical, dtype=np.float64)
    raise ValueError(f"pose_frame must be one of {POSE_FRAMES}, got {pose_frame!r}")


# ------------------------------------------------------------------------------------ in: images
_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
"""sensor_msgs/Image encodings taken (sensor_msgs/image_encodings.hpp names)."""


def _rgb8(rgb: np.ndarray) -> Image:
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    return Image(encoding="rgb8", width=int(rgb.shape[1]), height=int(rgb.shape[0]), data=rgb.tobytes())


def image_from_ros(msg: Any) -> Image:
    """The project ``Image`` of a ``sensor_msgs/msg/Image`` (rgb8 as is; bgr8 with R and B swapped;
    mono8 repeated into R, G, B; row padding of ``step`` removed) or a ``sensor_msgs/msg/CompressedImage``
    (``format`` naming jpeg or png, e.g. ``"jpeg"`` or image_transport's ``"bgr8; jpeg compressed bgr8"``:
    the file as it is when it decodes to 8-bit RGB, else decoded and re-wrapped as rgb8)."""
    typename = _typename(msg)
    if typename == "sensor_msgs/msg/Image":
        enc = str(msg.encoding).lower()
        if enc not in _RAW_CHANNELS:
            raise RosConversionError(
                typename, f"encoding {msg.encoding!r} is not one of {sorted(_RAW_CHANNELS)}"
            )
        ch, h, w, step = _RAW_CHANNELS[enc], int(msg.height), int(msg.width), int(msg.step)
        raw = np.asarray(msg.data, dtype=np.uint8)
        if h < 1 or w < 1 or step < w * ch or raw.size < h * step:
            raise RosConversionError(
                typename, f"{raw.size} bytes for {h} rows of step {step} ({w} px x {ch} channels)"
            )
        px = raw[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
        if enc == "bgr8":
            px = px[:, :, ::-1]
        elif enc == "mono8":
            px = np.repeat(px, 3, axis=2)
        return _rgb8(px)
    if typename == "sensor_msgs/msg/CompressedImage":
        fmt = str(msg.format).lower()
        if "png" in fmt:
            kind = "png"
        elif "jpeg" in fmt or "jpg" in fmt:
            kind = "jpeg"
        else:
            raise RosConversionError(typename, f"format {msg.format!r} names neither jpeg nor png")
        data = np.asarray(msg.data, dtype=np.uint8).tobytes()
        try:
            head = image_header(data, kind)
        except Exception as e:  # ProtoError: not a file of that kind
            raise RosConversionError(typename, f"data is not a {kind} file: {e}") from e
        if head.channels == 3 and head.bit_depth == 8:
            return Image(encoding=kind, width=head.width, height=head.height, data=data)
        import cv2  # deferred: only grey / RGBA / 16-bit compressed images need decoding here

        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise RosConversionError(typename, f"{kind} data does not decode")
        return _rgb8(bgr[:, :, ::-1])
    raise RosConversionError(
        typename, "an image comes as sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage"
    )


def intrinsics_from_camera_info(info: Any, width: int, height: int) -> Intrinsics:
    """``Intrinsics`` of an image of ``width x height`` pixels from its ``sensor_msgs/msg/CameraInfo``:
    ``K`` (row-major ``[fx 0 cx; 0 fy cy; 0 0 1]``), divided by the binning and shifted by the ROI when
    they are set. The CameraInfo's size must be the image's (after binning / ROI). Distortion ``D`` is
    not applied: feed rectified images (``image_rect``) or a camera without distortion."""
    typename = "sensor_msgs/msg/CameraInfo"
    k = np.asarray(info.k, dtype=np.float64).reshape(-1)
    if k.size != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
        raise RosConversionError(typename, f"K {k.tolist()} has no positive focal lengths")
    bx, by = max(1, int(info.binning_x)), max(1, int(info.binning_y))
    fx, fy, cx, cy = k[0] / bx, k[4] / by, k[2] / bx, k[5] / by
    iw, ih = int(info.width) // bx, int(info.height) // by
    roi = info.roi
    if int(roi.width) > 0 and int(roi.height) > 0:
        cx, cy = cx - int(roi.x_offset) / bx, cy - int(roi.y_offset) / by
        iw, ih = int(roi.width) // bx, int(roi.height) // by
    if (iw, ih) != (0, 0) and (iw, ih) != (width, height):
        raise RosConversionError(
            typename, f"camera info is for {iw}x{ih} pixels, the image is {width}x{height}"
        )
    return Intrinsics(fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy))


def has_distortion(info: Any) -> bool:
    """True when a CameraInfo's distortion coefficients are not all (near) zero."""
    d = np.asarray(info.d, dtype=np.float64)
    return bool(d.size and np.any(np.abs(d) > 1e-9))


def frame_from_ros(
    image_msg: Any,
    camera_info: Any,
    world_T_camera: np.ndarray,
    *,
    drone_id: str,
    seq: int,
    drone_pose: np.ndarray | None = None,
    session: int | None = None,
) -> Frame:
    """A ``Frame`` of a ROS image (:func:`image_from_ros`), its ``CameraInfo``
    (:func:`intrinsics_from_camera_info`) and the camera's ``world_T_camera`` (float64 (4, 4), optical
    axes, :func:`camera_pose_from_ros`), stamped with the image header's time. ``drone_pose`` (float64
    (4,) x, y, z, yaw) is passed on when known."""
    image = image_from_ros(image_msg)
    intr = intrinsics_from_camera_info(camera_info, image.width, image.height)
    return Frame(
        drone_id=drone_id,
        seq=seq,
        image=image,
        intrinsics=intr,
        world_T_camera=np.asarray(world_T_camera, dtype=np.float64),
        stamp=stamp_from_ros(image_msg.header.stamp),
        drone_pose=None if drone_pose is None else np.asarray(drone_pose, dtype=np.float64),
        session=session,
    )


# ------------------------------------------------------------------------- ROS test-side builders
def camera_info_to_ros(
    intr: Intrinsics, width: int, height: int, stamp: float, frame_id: str = "camera_optical_frame"
) -> Any:
    """A ``sensor_msgs/msg/CameraInfo`` of pinhole intrinsics without distortion (plumb_bob, D = 0)."""
    K = intr.matrix()
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = _cls("sensor_msgs/msg/RegionOfInterest")(
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return _cls("sensor_msgs/msg/CameraInfo")(
        header=header(stamp, frame_id),
        height=int(height),
        width=int(width),
        distortion_model="plumb_bob",
        d=np.zeros(5, dtype=np.float64),
        k=K.ravel().astype(np.float64),
        r=np.eye(3).ravel(),
        p=P.ravel(),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def image_to_ros(
    rgb: np.ndarray, stamp: float, encoding: str = "rgb8", frame_id: str = "camera_optical_frame"
) -> Any:
    """A ``sensor_msgs/msg/Image`` of uint8 (H, W, 3) RGB pixels as ``rgb8``, ``bgr8`` or ``mono8``
    (the mean of R, G, B)."""
    px = np.asarray(rgb, dtype=np.uint8)
    if encoding == "bgr8":
        px = px[:, :, ::-1]
    elif encoding == "mono8":
        px = px.mean(axis=2).round().astype(np.uint8)[:, :, None]
    elif encoding != "rgb8":
        raise ValueError(f"encoding must be rgb8, bgr8 or mono8, got {encoding!r}")
    h, w = px.shape[:2]
    return _cls("sensor_msgs/msg/Image")(
        header=header(stamp, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * px.shape[2],
        data=np.ascontiguousarray(px).reshape(-1),
    )


def pose_to_ros(T: np.ndarray, stamp: float, frame_id: str = MAP_FRAME) -> Any:
    """A ``geometry_msgs/msg/PoseStamped`` of a rigid float (4, 4) ``frame_T_child``."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = math.copysign(x, R[2, 1] - R[1, 2])
    y = math.copysign(y, R[0, 2] - R[2, 0])
    z = math.copysign(z, R[1, 0] - R[0, 1])
    q = _cls("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w)
    p = _cls("geometry_msgs/msg/Point")(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
    return _cls("geometry_msgs/msg/PoseStamped")(
        header=header(stamp, frame_id), pose=_cls("geometry_msgs/msg/Pose")(position=p, orientation=q)
    )


__all__ = [
    "CONFIDENCE",
    "ELEVATION",
    "FREE",
    "LINK_T_OPTICAL",
    "MAP_FRAME",
    "OCCUPIED",
    "POSE_FRAMES",
    "UNKNOWN",
    "GridLayers",
    "RosConversionError",
    "camera_info_to_ros",
    "camera_pose_from_ros",
    "check_frame_id",
    "frame_from_ros",
    "goal_from_ros",
    "gridmap_from_heightmap",
    "has_distortion",
    "header",
    "heightmap_layers_from_gridmap",
    "image_from_ros",
    "image_to_ros",
    "intrinsics_from_camera_info",
    "mount_transform",
    "occupancy_from_heightmap",
    "occupancy_values",
    "path_to_ros",
    "points_from_pointcloud",
    "pointcloud_from_keypoints",
    "pose_from_ros",
    "pose_matrix_from_ros",
    "pose_to_ros",
    "quaternion_from_yaw",
    "rotation_from_quaternion",
    "stamp_from_ros",
    "stamp_to_ros",
    "waypoints_from_ros",
    "yaw_from_rotation",
]
