"""The message types of the wire contract (see ``proto/README.md`` for the wire spec).

(Over 600 lines on purpose: every message of the wire in one file, so that a client author in any
language reads one place; ``proto/spec.py`` generates the README's tables from it.)

Every class is a frozen, keyword-only dataclass that validates itself on construction and raises
:class:`proto.errors.ProtoError` (message type, field, reason) on any bad value. Arrays are converted
to the declared dtype on construction (``points=[[0, 0, 1]]`` becomes float32); decoded arrays are
fresh, writable copies.

Units: metres, seconds, radians. World frame: x east, y north, z up, ground at 0. Camera: OpenCV
pinhole (x right, y down, z forward); ``world_T_camera`` maps camera to world coordinates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from proto.errors import ProtoError
from proto.schema import (
    Arr,
    Bad,
    Bytes,
    Crs,
    Dict,
    DroneId,
    Enum,
    Float,
    Int,
    Message,
    Nested,
    Opt,
    Spec,
    Str,
    Struct,
)

IMAGE_ENCODINGS = ("jpeg", "png", "rgb8")
PATH_STATUSES = ("ok", "no-path", "replanning", "unchanged")
SERVICE_STATES = ("ok", "degraded", "error")
MAP_STATES = ("mapping", "no-map")

_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

_DRONE = DroneId()
_STAMP = Float(lo=0.0)
_SEQ = Int(0)
_XY = Float()


MIN_RES_M = 0.01
"""Smallest map cell, metres: finer grids than 1 cm are no height map a drone plans on (and a res of
1e-3 once made the planner stall for seconds on every tile)."""
MAX_RES_M = 1000.0
"""Largest map cell, metres."""
MAX_ABS_COORD_M = 1.0e8
"""Largest |x0|, |y0| of a map corner, metres (projected coordinates such as UTM stay below 1e7)."""
MIN_HEIGHT_M = -1000.0
"""Lowest height a map cell may hold, metres above ground (a DSM minus terrain can dip below 0)."""
MAX_HEIGHT_M = 10000.0
"""Highest height a map cell may hold, metres above ground."""
MAX_CRS_CHARS = 8192
"""Longest ``crs`` text, characters: a WKT2 of a projected CRS with a vertical CRS is 2-5 KB."""

_SESSION = Opt(Int(0))
"""A drone session id: any int the client picks once per start (e.g. its start time in ms). A new
value starts a new epoch at every receiver (``services.runtime.epochs``)."""


def _stamp() -> float:
    return time.time()


@dataclass(frozen=True, eq=False, kw_only=True)
class Image(Struct):
    """A camera image: raw ``rgb8`` (H*W*3 bytes, row-major, R G B) or a compressed ``jpeg`` / ``png``.

    Use :func:`proto.image.encode_image` / :func:`proto.image.decode_image` to convert from / to numpy.
    """

    encoding: str
    """``"jpeg"``, ``"png"`` or ``"rgb8"``."""
    width: int
    """Pixels."""
    height: int
    """Pixels."""
    data: bytes
    """The pixels (rgb8) or the compressed file bytes (jpeg, png)."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "encoding": Enum(*IMAGE_ENCODINGS),
        "width": Int(1, 1 << 16),
        "height": Int(1, 1 << 16),
        "data": Bytes(),
    }

    @classmethod
    def _from_wire(cls, w, limits, skip=()):  # type: ignore[no-untyped-def]
        if isinstance(w, dict):
            for side in ("width", "height"):
                v = w.get(side)
                if isinstance(v, int) and v > limits.max_image_side:
                    raise ProtoError("Image", side, f"{v} exceeds the limit {limits.max_image_side} pixels")
        return super()._from_wire(w, limits, skip)

    def _check(self) -> None:
        if self.encoding == "rgb8":
            want = self.width * self.height * 3
            if len(self.data) != want:
                raise Bad("data", f"rgb8 {self.width}x{self.height} needs {want} bytes, got {len(self.data)}")
        elif self.encoding == "jpeg" and not self.data.startswith(_JPEG_MAGIC):
            raise Bad("data", "not a JPEG (missing FF D8 FF start)")
        elif self.encoding == "png" and not self.data.startswith(_PNG_MAGIC):
            raise Bad("data", "not a PNG (missing signature)")


@dataclass(frozen=True, eq=False, kw_only=True)
class Intrinsics(Struct):
    """Pinhole intrinsics of the image they travel with, pixels."""

    fx: float
    """Focal length along x, pixels, > 0."""
    fy: float
    """Focal length along y, pixels, > 0."""
    cx: float
    """Principal point x, pixels from the left edge."""
    cy: float
    """Principal point y, pixels from the top edge."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "fx": Float(0.0, lo_open=True),
        "fy": Float(0.0, lo_open=True),
        "cx": Float(),
        "cy": Float(),
    }

    def matrix(self) -> np.ndarray:
        """float64 (3, 3) camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def _check_rigid(T: np.ndarray, field_name: str) -> None:
    """4 x 4 rigid transform: last row [0, 0, 0, 1] (1e-6), rotation orthonormal (1e-4) with det +1."""
    m = T.tolist()  # 16 floats: plain Python is faster than numpy on arrays this small
    if max(abs(a - b) for a, b in zip(m[3], (0.0, 0.0, 0.0, 1.0))) > 1e-6:
        raise Bad(field_name, "last row must be [0, 0, 0, 1]")
    r = [row[:3] for row in m[:3]]
    cols = list(zip(*r))
    for i in range(3):
        for j in range(3):
            dot = cols[i][0] * cols[j][0] + cols[i][1] * cols[j][1] + cols[i][2] * cols[j][2]
            if abs(dot - (1.0 if i == j else 0.0)) > 1e-4:
                raise Bad(field_name, "rotation part is not orthonormal with det +1 (tolerance 1e-4)")
    det = (
        r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
    )
    if det < 0:
        raise Bad(field_name, "rotation part is not orthonormal with det +1 (tolerance 1e-4)")


@dataclass(frozen=True, eq=False, kw_only=True)
class Frame(Message):
    """One camera frame with its pose. Key: ``vgf/<drone>/camera/frame``."""

    drone_id: str
    """Drone id; equals the ``<drone>`` of the key."""
    seq: int
    """Frame counter of this drone, increasing."""
    image: Image
    """The image the mapper uses (224 x 224 by default)."""
    intrinsics: Intrinsics
    """Intrinsics of ``image``."""
    world_T_camera: np.ndarray
    """float64 (4, 4): camera to world, rigid."""
    stamp: float = field(default_factory=_stamp)
    """Capture time, seconds (Unix epoch)."""
    depth: np.ndarray | None = None
    """Optional float32 (height, width) of ``image``: depth along the optical axis, metres; +inf = none."""
    slam_image: Image | None = None
    """Optional larger image for SLAM, same pose; needs ``slam_intrinsics``."""
    slam_intrinsics: Intrinsics | None = None
    """Intrinsics of ``slam_image``."""
    drone_pose: np.ndarray | None = None
    """Optional float64 (4,): drone body x, y, z (metres), yaw (radians, CCW from east)."""
    session: int | None = None
    """Optional drone session id, chosen once per drone start; a new value is a new epoch."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "drone_id": _DRONE,
        "seq": _SEQ,
        "stamp": _STAMP,
        "session": _SESSION,
        "image": Nested(Image),
        "intrinsics": Nested(Intrinsics),
        "world_T_camera": Arr("float64", (4, 4)),
        "depth": Opt(Arr("float32", (None, None), posinf=True, lo=0.0)),
        "slam_image": Opt(Nested(Image)),
        "slam_intrinsics": Opt(Nested(Intrinsics)),
        "drone_pose": Opt(Arr("float64", (4,))),
    }

    def _check(self) -> None:
        _check_rigid(self.world_T_camera, "world_T_camera")
        if self.depth is not None and self.depth.shape != (self.image.height, self.image.width):
            raise Bad(
                "depth",
                f"shape {list(self.depth.shape)} != image [height, width] "
                f"[{self.image.height}, {self.image.width}]",
            )
        if (self.slam_image is None) != (self.slam_intrinsics is None):
            raise Bad("slam_intrinsics", "slam_image and slam_intrinsics come together or not at all")


@dataclass(frozen=True, eq=False, kw_only=True)
class Pose(Message):
    """Drone body pose in the world. Key: ``vgf/<drone>/pose``."""

    drone_id: str
    """Drone id; equals the ``<drone>`` of the key."""
    seq: int
    """Pose counter of this drone, increasing."""
    x: float
    """Metres east."""
    y: float
    """Metres north."""
    z: float
    """Metres above ground."""
    yaw: float
    """Radians, counter-clockwise from east."""
    stamp: float = field(default_factory=_stamp)
    """Time, seconds since the Unix epoch."""
    session: int | None = None
    """Optional drone session id (as in Frame)."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "drone_id": _DRONE,
        "seq": _SEQ,
        "stamp": _STAMP,
        "session": _SESSION,
        "x": _XY,
        "y": _XY,
        "z": _XY,
        "yaw": Float(),
    }


@dataclass(frozen=True, eq=False, kw_only=True)
class Keypoints(Message):
    """Sparse SLAM keypoints of one frame, world frame. Key: ``vgf/<drone>/slam/keypoints``."""

    drone_id: str
    """Drone id; equals the ``<drone>`` of the key."""
    frame_seq: int
    """``seq`` of the Frame they were computed from."""
    points: np.ndarray
    """float32 (N, 3) world x, y, z, metres."""
    track_ids: np.ndarray
    """int64 (N,) stable id of each map point."""
    obs_counts: np.ndarray
    """int32 (N,) >= 1: number of frames that observed the point."""
    sigma: np.ndarray
    """float32 (N,) >= 0: position uncertainty (1 sigma), metres."""
    stamp: float = field(default_factory=_stamp)
    """The ``stamp`` of the Frame they were computed from (pairing checks seq and stamp)."""
    session: int | None = None
    """The ``session`` of that Frame."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "drone_id": _DRONE,
        "frame_seq": _SEQ,
        "stamp": _STAMP,
        "session": _SESSION,
        "points": Arr("float32", (None, 3)),
        "track_ids": Arr("int64", (None,)),
        "obs_counts": Arr("int32", (None,), lo=1),
        "sigma": Arr("float32", (None,), lo=0.0),
    }

    def _check(self) -> None:
        n = self.points.shape[0]
        for name in ("track_ids", "obs_counts", "sigma"):
            if getattr(self, name).shape[0] != n:
                raise Bad(name, f"length {getattr(self, name).shape[0]} != points N={n}")

    def __len__(self) -> int:
        return int(self.points.shape[0])


_HEIGHTS = Arr("float32", (None, None), nan=True, lo=MIN_HEIGHT_M, hi=MAX_HEIGHT_M)
_RES = Float(MIN_RES_M, MAX_RES_M)
_CORNER = Float(-MAX_ABS_COORD_M, MAX_ABS_COORD_M)
_EPOCH = Int(0)
_CRS = Opt(Crs(MAX_CRS_CHARS))


def _check_grid(heights: np.ndarray, confidence: np.ndarray) -> None:
    if min(heights.shape) < 1:
        raise Bad("heights", f"shape {list(heights.shape)}: a map has at least one row and one column")
    if confidence.shape != heights.shape:
        raise Bad("confidence", f"shape {list(confidence.shape)} != heights {list(heights.shape)}")


_CONF = Arr("float32", (None, None), lo=0.0, hi=1.0)


@dataclass(frozen=True, eq=False, kw_only=True)
class HeightMap(Message):
    """A whole 2.5D height map. Keys: ``vgf/<drone>/map/prior`` (put), ``vgf/<drone>/map/height`` (reply).

    Cell ``(r, c)`` has its centre at ``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``; rows grow with y.
    """

    drone_id: str
    """Drone id; equals the ``<drone>`` of the key."""
    version: int
    """Map version, increases with every change."""
    x0: float
    """World x of the grid's corner (column 0 edge), metres."""
    y0: float
    """World y of the grid's corner (row 0 edge), metres."""
    res: float
    """Cell size, metres, > 0."""
    heights: np.ndarray
    """float32 (H, W) metres above ground; NaN = unknown."""
    confidence: np.ndarray
    """float32 (H, W) in [0, 1]; 0 where unknown."""
    stamp: float = field(default_factory=_stamp)
    """Time, seconds since the Unix epoch."""
    prior_id: int | None = None
    """As a prior: the client's id of this prior (same id again is ignored, a new id replaces the map);
    absent = the content decides. In a mapper reply: the id of the prior the map started from."""
    epoch: int | None = None
    """In a mapper reply: the mapper's epoch (grows at every mapper start); with ``version`` it orders
    maps across mapper restarts. Absent in a client's prior."""
    crs: str | None = None
    """Optional CRS of ``x0, y0, res`` (``"EPSG:32633"`` or WKT; absent or ``""`` = none): the grid's
    corner and cell size are then coordinates of that (projected, metre) CRS. In a mapper reply: the
    CRS of the prior the map started from."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "drone_id": _DRONE,
        "version": _SEQ,
        "stamp": _STAMP,
        "x0": _CORNER,
        "y0": _CORNER,
        "res": _RES,
        "heights": _HEIGHTS,
        "confidence": _CONF,
        "prior_id": Opt(Int(0)),
        "epoch": Opt(_EPOCH),
        "crs": _CRS,
    }

    def _check(self) -> None:
        _check_grid(self.heights, self.confidence)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.heights.shape[0]), int(self.heights.shape[1]))


Prior = HeightMap
"""A prior map is a HeightMap put on ``vgf/<drone>/map/prior``."""


@dataclass(frozen=True, eq=False, kw_only=True)
class HeightMapTile(Message):
    """A changed window of the global map. Key: ``vgf/<drone>/map/update``.

    The tile covers global rows ``row0 .. row0 + h - 1`` and columns ``col0 .. col0 + w - 1`` of a grid of
    ``grid_rows x grid_cols`` cells with corner ``(x0, y0)`` and cell size ``res`` (the global grid's).
    """

    drone_id: str
    """Drone id; equals the ``<drone>`` of the key."""
    version: int
    """Global map version after this change; all tiles of one update share it."""
    x0: float
    """World x of the global grid's corner, metres."""
    y0: float
    """World y of the global grid's corner, metres."""
    res: float
    """Global grid cell size, metres, > 0."""
    grid_rows: int
    """Global grid height H, cells."""
    grid_cols: int
    """Global grid width W, cells."""
    row0: int
    """Global row of the tile's first row."""
    col0: int
    """Global column of the tile's first column."""
    heights: np.ndarray
    """float32 (h, w) metres; NaN = unknown."""
    confidence: np.ndarray
    """float32 (h, w) in [0, 1]."""
    stamp: float = field(default_factory=_stamp)
    """Time, seconds since the Unix epoch."""
    epoch: int = 0
    """The mapper's epoch (grows at every mapper start); ``(epoch, version)`` never goes back."""
    frame_seq: int | None = None
    """``seq`` of the Frame whose mapping moment made this tile (absent: a prior or a restored map)."""
    frame_stamp: float | None = None
    """``stamp`` of that Frame."""
    prior_id: int | None = None
    """``prior_id`` of the prior the map started from (when the client gave one)."""
    crs: str | None = None
    """CRS of ``x0, y0, res`` (as in HeightMap): the prior's, when it had one."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "drone_id": _DRONE,
        "version": _SEQ,
        "stamp": _STAMP,
        "x0": _CORNER,
        "y0": _CORNER,
        "res": _RES,
        "grid_rows": Int(1),
        "grid_cols": Int(1),
        "row0": Int(0),
        "col0": Int(0),
        "heights": _HEIGHTS,
        "confidence": _CONF,
        "epoch": _EPOCH,
        "frame_seq": Opt(_SEQ),
        "frame_stamp": Opt(_STAMP),
        "prior_id": Opt(Int(0)),
        "crs": _CRS,
    }

    def _check(self) -> None:
        if self.confidence.shape != self.heights.shape:
            raise Bad(
                "confidence", f"shape {list(self.confidence.shape)} != heights {list(self.heights.shape)}"
            )
        if self.grid_rows * self.grid_cols > 1 << 26:
            raise Bad("grid_rows", f"grid {self.grid_rows}x{self.grid_cols} has more than 2**26 cells")
        h, w = self.heights.shape
        if self.row0 + h > self.grid_rows:
            raise Bad("row0", f"tile rows {self.row0}+{h} exceed grid_rows {self.grid_rows}")
        if self.col0 + w > self.grid_cols:
            raise Bad("col0", f"tile cols {self.col0}+{w} exceed grid_cols {self.grid_cols}")


@dataclass(frozen=True, eq=False, kw_only=True)
class Goal(Message):
    """A navigation goal in the world. Key: ``vgf/<drone>/plan/goal``."""

    drone_id: str
    """Drone id; equals the ``<drone>`` of the key."""
    goal_id: int
    """Id of this goal, chosen by the client; the planner echoes it in Path."""
    x: float
    """Metres east."""
    y: float
    """Metres north."""
    z: float
    """Flight height, metres above ground."""
    stamp: float = field(default_factory=_stamp)
    """Time, seconds since the Unix epoch."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "drone_id": _DRONE,
        "goal_id": _SEQ,
        "stamp": _STAMP,
        "x": _XY,
        "y": _XY,
        "z": _XY,
    }


@dataclass(frozen=True, eq=False, kw_only=True)
class Path(Message):
    """A planned path. Key: ``vgf/<drone>/plan/path``.

    ``status == "ok"``: at least one waypoint, finite cost. ``"no-path"``: cost is +inf, waypoints may be
    empty. ``"replanning"``: the last known path (may be empty) while a new plan is computed.
    ``"unchanged"``: the plan ``plan_seq`` published last still holds after a new tile (no waypoints);
    it carries the tile's ``frame_seq`` / ``frame_stamp`` so that every planned-on frame is answered.
    """

    drone_id: str
    """Drone id; equals the ``<drone>`` of the key."""
    goal_id: int
    """``goal_id`` of the Goal this plan leads to."""
    plan_seq: int
    """Increases with every published plan of this planner."""
    status: str
    """``"ok"``, ``"no-path"`` or ``"replanning"``."""
    waypoints: np.ndarray
    """float64 (M, 3) world x, y, z, metres, from the drone to the goal."""
    cost: float
    """Path length / cost in metres; +inf only when status != "ok"."""
    replan_ms: float = 0.0
    """Time the (re)plan took, milliseconds."""
    map_version: int = 0
    """Version of the map the plan was computed on."""
    stamp: float = field(default_factory=_stamp)
    """Time, seconds since the Unix epoch."""
    map_epoch: int = 0
    """Mapper epoch of that map (``HeightMapTile.epoch``)."""
    frame_seq: int | None = None
    """``seq`` of the Frame behind the newest tile this plan took in (absent: not from a tile)."""
    frame_stamp: float | None = None
    """``stamp`` of that Frame: ``now - frame_stamp`` is the frame-to-path latency."""
    reason: str = ""
    """Why there is no path (``"no map yet"``, ``"goal in an obstacle"``), or a note on the plan."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "drone_id": _DRONE,
        "goal_id": _SEQ,
        "plan_seq": _SEQ,
        "stamp": _STAMP,
        "status": Enum(*PATH_STATUSES),
        "waypoints": Arr("float64", (None, 3)),
        "cost": Float(0.0, allow_inf=True),
        "replan_ms": Float(0.0),
        "map_version": _SEQ,
        "map_epoch": _EPOCH,
        "frame_seq": Opt(_SEQ),
        "frame_stamp": Opt(_STAMP),
        "reason": Str(nonempty=False),
    }

    def _check(self) -> None:
        if self.status == "ok":
            if self.waypoints.shape[0] == 0:
                raise Bad("waypoints", 'status "ok" needs at least one waypoint')
            if not np.isfinite(self.cost):
                raise Bad("cost", 'status "ok" needs a finite cost')


@dataclass(frozen=True, eq=False, kw_only=True)
class MapInfo(Message):
    """What the mapper holds for one drone. Key: ``vgf/<drone>/map/info`` (put on every prior taken,
    every restore and every change of state; also answered by ``get``).

    A client that put a prior re-sends it until a MapInfo with its ``prior_id`` arrives."""

    drone_id: str
    """Drone id; equals the ``<drone>`` of the key."""
    state: str
    """``"mapping"`` (a map is held), ``"no-map"`` (frames arrive, no prior yet: send one)."""
    epoch: int
    """The mapper's epoch (grows at every mapper start)."""
    version: int
    """Version of the map held (0 with no map)."""
    prior_id: int | None = None
    """``prior_id`` of the prior the map started from (None: no id was given, or no map)."""
    grid_rows: int = 0
    """Map rows (0 with no map)."""
    grid_cols: int = 0
    """Map columns (0 with no map)."""
    res: float = 1.0
    """Cell size, metres."""
    x0: float = 0.0
    """World x of the map corner, metres."""
    y0: float = 0.0
    """World y of the map corner, metres."""
    last_frame_seq: int | None = None
    """``seq`` of the newest frame a mapping moment used."""
    crs: str | None = None
    """CRS of ``x0, y0, res`` (as in HeightMap): the prior's, when it had one."""
    stamp: float = field(default_factory=_stamp)
    """Time, seconds since the Unix epoch."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "drone_id": _DRONE,
        "stamp": _STAMP,
        "state": Enum(*MAP_STATES),
        "epoch": _EPOCH,
        "version": _SEQ,
        "prior_id": Opt(Int(0)),
        "grid_rows": Int(0),
        "grid_cols": Int(0),
        "res": _RES,
        "x0": _CORNER,
        "y0": _CORNER,
        "last_frame_seq": Opt(_SEQ),
        "crs": _CRS,
    }


@dataclass(frozen=True, eq=False, kw_only=True)
class Status(Message):
    """Health and counters of one service instance. Reply of ``vgf/status/<service>/<instance>``."""

    service: str
    """Service name (``slam``, ``mapper``, ``planner``, ...)."""
    instance: str
    """Instance id of the service."""
    drone_id: str | None = None
    """The drone this instance serves, or absent when it serves many."""
    state: str = "ok"
    """``"ok"``, ``"degraded"`` or ``"error"``."""
    uptime_s: float = 0.0
    """Seconds since the instance started."""
    counters: dict[str, int] = field(default_factory=dict)
    """Non-negative counters: ``received``, ``published``, ``dropped``, ``decode_errors``, ..."""
    latency_p50_ms: float = 0.0
    """Handler latency median over the recent window, milliseconds (0 with no samples)."""
    latency_p95_ms: float = 0.0
    """Handler latency 95th percentile, milliseconds."""
    metrics: dict[str, float] = field(default_factory=dict)
    """Free-form finite gauges of the service (e.g. ``infer_ms``)."""
    drones: dict[str, int] | None = None
    """A service sharing a fleet (``--fleet.shard``): the drones it serves now, each with its map
    version (mapper) or 0; at most 256, sorted by id (the ``drones_owned`` metric counts them all)."""
    stamp: float = field(default_factory=_stamp)
    """Time, seconds since the Unix epoch."""

    SCHEMA: ClassVar[dict[str, Spec]] = {
        "service": Str(ident=True),
        "instance": Str(ident=True),
        "drone_id": Opt(_DRONE),
        "stamp": _STAMP,
        "state": Enum(*SERVICE_STATES),
        "uptime_s": Float(0.0),
        "counters": Dict(Int(0)),
        "latency_p50_ms": Float(0.0),
        "latency_p95_ms": Float(0.0),
        "metrics": Dict(Float()),
        "drones": Opt(Dict(Int(0))),
    }


__all__ = [
    "IMAGE_ENCODINGS",
    "MAP_STATES",
    "MAX_CRS_CHARS",
    "PATH_STATUSES",
    "SERVICE_STATES",
    "Frame",
    "Goal",
    "HeightMap",
    "HeightMapTile",
    "Image",
    "Intrinsics",
    "Keypoints",
    "MapInfo",
    "Path",
    "Pose",
    "Prior",
    "Status",
]
