"""Frame conventions between ROS logs and the project (``docs/LOGS.md``, section "Frames").

The project's world is x east, y north, z up, ground at 0 (``docs/CONTRACTS.md``, "Units and frames");
its camera is the OpenCV pinhole frame (x right, y down, z forward) and ``world_T_camera`` maps camera
to world coordinates. ROS (REP 103 / REP 105):

* a ``map`` / ``odom`` world frame is ENU: the same axes as the project's world (only an offset may
  differ, e.g. a take-off point above the ground);
* a ``*_optical_frame`` camera is the OpenCV frame: the same axes as the project's camera;
* a body (``base_link``) is FLU: x forward, y left, z up; its yaw is the heading of x.

Logs of PX4-style systems use a NED world (x north, y east, z down) and an FRD body (x forward, y right,
z down); :func:`ned_to_enu` turns such a pose into an ENU / FLU one.

All transforms are float64 (4, 4) rigid matrices; ``a_T_b`` maps b coordinates to a coordinates. A
forward camera pitched down on an FLU body is :func:`common.ros2.msgs.mount_transform` (re-exported
here with :data:`~common.ros2.msgs.LINK_T_OPTICAL`): flying level with yaw ``psi``,
``world_T_body @ mount_transform(p)`` is ``sim.render.camera_pose``'s camera of heading ``psi`` and pitch
``p``.
"""

from __future__ import annotations

import math

import numpy as np

from common.ros2.msgs import LINK_T_OPTICAL, mount_transform

ENU_T_NED = np.array(
    [[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
"""World NED -> ENU: x_enu = y_ned (east), y_enu = x_ned (north), z_enu = -z_ned."""
FRD_T_FLU = np.diag([1.0, -1.0, -1.0, 1.0])
"""Body FLU -> FRD coordinates (a half turn about x; its own inverse)."""


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Rotation float64 (3, 3) of a quaternion (ROS order x, y, z, w; normalised here).

    Raises ValueError for a zero or non-finite quaternion."""
    q = np.array([w, x, y, z], dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not (math.isfinite(n) and n > 1e-9):
        raise ValueError(f"quaternion ({x}, {y}, {z}, {w}) has no rotation (norm {n})")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation float (3, 3) (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)[:3, :3]
    tr = float(np.trace(m))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s
    x, y, z, w = (float(v) for v in q)
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return x / n, y / n, z / n, w / n


def rigid(R: np.ndarray, t) -> np.ndarray:  # type: ignore[no-untyped-def]
    """float64 (4, 4) from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def pose_matrix(position, orientation) -> np.ndarray:  # type: ignore[no-untyped-def]
    """float64 (4, 4) of a ROS pose: ``position`` (x, y, z) metres, ``orientation`` (x, y, z, w)."""
    return rigid(quat_to_matrix(*(float(v) for v in orientation)), [float(v) for v in position])


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid float (4, 4)."""
    R, t = T[:3, :3], T[:3, 3]
    return rigid(R.T, -R.T @ t)


def ned_to_enu(world_T_body_frd: np.ndarray) -> np.ndarray:
    """A body pose in a NED world with an FRD body as the pose of its FLU body in the ENU world."""
    return ENU_T_NED @ np.asarray(world_T_body_frd, dtype=np.float64) @ FRD_T_FLU


def heading(R: np.ndarray, axis: int = 0) -> float:
    """Yaw, radians counter-clockwise from east, of column ``axis`` of a world rotation (3, 3) projected on
    the ground plane (axis 0: a FLU body's forward; axis 2: an optical camera's viewing direction)."""
    v = np.asarray(R, dtype=np.float64)[:3, axis]
    return math.atan2(float(v[1]), float(v[0]))


def slerp(q0: np.ndarray, q1: np.ndarray, f: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (x, y, z, w) float (4,), ``f`` in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + f * (q1 - q0)
        return np.asarray(q / np.linalg.norm(q))
    a = math.acos(min(d, 1.0))
    return np.asarray((math.sin((1 - f) * a) * q0 + math.sin(f * a) * q1) / math.sin(a))


class PoseTrack:
    """A time series of rigid poses, interpolated at any time within it.

    ``times`` float64 (N,) seconds, increasing (sorted here); ``poses`` float64 (N, 4, 4).
    """

    def __init__(self, times, poses) -> None:  # type: ignore[no-untyped-def]
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        P = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        if t.shape[0] != P.shape[0]:
            raise ValueError(f"{t.shape[0]} times but {P.shape[0]} poses")
        order = np.argsort(t, kind="stable")
        self.times = t[order]
        self.poses = P[order]
        self.quats = np.array([matrix_to_quat(T[:3, :3]) for T in self.poses]).reshape(-1, 4)

    def __len__(self) -> int:
        return int(self.times.shape[0])

    def at(self, t: float, max_gap_s: float) -> np.ndarray | None:
        """The pose at time ``t`` seconds: linear in position, slerp in rotation between the two poses
        around it. None when ``t`` is outside the track by more than ``max_gap_s`` or the poses around it
        are more than ``2 * max_gap_s`` apart (a hole in the log)."""
        n = len(self)
        if n == 0:
            return None
        i = int(np.searchsorted(self.times, t, side="right"))
        if i == 0 or i == n:
            j = 0 if i == 0 else n - 1
            return self.poses[j].copy() if abs(self.times[j] - t) <= max_gap_s else None
        t0, t1 = self.times[i - 1], self.times[i]
        if t1 - t0 > 2 * max_gap_s:
            near = i - 1 if t - t0 <= t1 - t else i
            return self.poses[near].copy() if abs(self.times[near] - t) <= max_gap_s else None
        f = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        p = (1 - f) * self.poses[i - 1][:3, 3] + f * self.poses[i][:3, 3]
        q = slerp(self.quats[i - 1], self.quats[i], f)
        return rigid(quat_to_matrix(*q), p)


class StaticTransforms:
    """The ``/tf_static`` tree of a log: ``add(parent, child, parent_T_child)``, then :meth:`lookup`."""

    def __init__(self) -> None:
        self.parent: dict[str, tuple[str, np.ndarray]] = {}

    @staticmethod
    def _name(frame: str) -> str:
        return frame.lstrip("/")

    def add(self, parent: str, child: str, parent_T_child: np.ndarray) -> None:
        self.parent[self._name(child)] = (self._name(parent), np.asarray(parent_T_child, dtype=np.float64))

    def _to_root(self, frame: str) -> list[tuple[str, np.ndarray]]:
        """``[(frame, frame_T_frame), (its parent, parent_T_frame), ...]`` up to the tree's root."""
        out = [(frame, np.eye(4))]
        seen = {frame}
        while frame in self.parent:
            parent, T = self.parent[frame]
            if parent in seen:
                raise ValueError(f"/tf_static has a loop through {parent!r}")
            seen.add(parent)
            out.append((parent, T @ out[-1][1]))
            frame = parent
        return out

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """``target_T_source`` through the tree, or None when the two frames are not connected."""
        target, source = self._name(target), self._name(source)
        up_s = dict(self._to_root(source))  # ancestor -> ancestor_T_source
        for frame, T_frame_target in self._to_root(target):  # the nearest common ancestor first
            if frame in up_s:
                return invert(T_frame_target) @ up_s[frame]
        return None

    def __len__(self) -> int:
        return len(self.parent)


__all__ = [
    "ENU_T_NED",
    "FRD_T_FLU",
    "LINK_T_OPTICAL",
    "PoseTrack",
    "StaticTransforms",
    "heading",
    "invert",
    "matrix_to_quat",
    "mount_transform",
    "ned_to_enu",
    "pose_matrix",
    "quat_to_matrix",
    "rigid",
    "slerp",
]
