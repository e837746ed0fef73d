"""The SLAM local map's data: ORB features of a frame, the structure-of-arrays track store, and the
keypoints a frame publishes (:class:`KeypointSet`). Plain containers; the algorithm that fills them is
:mod:`services.slam.core`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DESC_BYTES = 32
"""ORB descriptors are 256 bits."""

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distance of uint8 descriptors ``(M, 32)`` and ``(M, 32)``: int ``(M,)`` bits."""
    return _POPCOUNT[np.bitwise_xor(a, b)].sum(axis=1, dtype=np.int64)


@dataclass
class KeypointSet:
    """Keypoints of one frame, padded to N. Arrays are indexed by keypoint slot."""

    world: np.ndarray
    """float32 (N, 3): world points (metres); zeros where not valid."""
    window: np.ndarray
    """float32 (N, 3): window coordinates (u, v, h) of the same points."""
    valid: np.ndarray
    """bool (N,): slot holds a keypoint."""
    sigma: np.ndarray
    """float32 (N,): uncertainty, RMS of the 3D covariance (metres); inf where not valid."""
    track: np.ndarray
    """int64 (N,): track id (stable across frames); -1 where not valid."""
    n_obs: np.ndarray
    """int32 (N,): observations the point was triangulated from."""
    pixel: np.ndarray
    """float32 (N, 2): where the point was seen in this frame (pixels)."""
    world_T_camera: np.ndarray | None
    """float64 (4, 4): the pose used (given, or estimated in VO mode); None while VO initialises."""
    drone_pose: tuple[float, float, float] | None
    """(x, y, yaw) the window was placed with."""
    stats: dict = field(default_factory=dict)
    """Counters of this frame: features, matches, tracks, points, ..."""

    @property
    def count(self) -> int:
        return int(self.valid.sum())

    @classmethod
    def empty(cls, n: int, world_T_camera=None, drone_pose=None, stats=None) -> KeypointSet:
        return cls(
            world=np.zeros((n, 3), np.float32),
            window=np.zeros((n, 3), np.float32),
            valid=np.zeros(n, bool),
            sigma=np.full(n, np.inf, np.float32),
            track=np.full(n, -1, np.int64),
            n_obs=np.zeros(n, np.int32),
            pixel=np.zeros((n, 2), np.float32),
            world_T_camera=world_T_camera,
            drone_pose=drone_pose,
            stats=dict(stats or {}),
        )


@dataclass
class Features:
    """ORB features of one frame."""

    uv: np.ndarray  # float64 (F, 2)
    octave: np.ndarray  # int64 (F,)
    desc: np.ndarray  # uint8 (F, 32)


class Tracks:
    """Structure-of-arrays store of the local map (capacity fixed by the config)."""

    def __init__(self, capacity: int, slots: int) -> None:
        C, S = capacity, slots
        self.S = S
        self.alive = np.zeros(C, bool)
        self.tid = np.full(C, -1, np.int64)
        self.desc = np.zeros((C, DESC_BYTES), np.uint8)
        self.n_added = np.zeros(C, np.int64)
        self.obs_P = np.zeros((C, S, 3, 4))
        self.obs_uv = np.zeros((C, S, 2))
        self.obs_sig = np.ones((C, S))
        self.obs_C = np.zeros((C, S, 3))
        self.obs_ok = np.zeros((C, S), bool)
        self.obs_frame = np.full((C, S), -1, np.int64)  # frame index of each observation (BA)
        self.last_uv = np.zeros((C, 2))
        self.last_oct = np.zeros(C, np.int64)
        self.last_C = np.zeros((C, 3))
        self.last_ray = np.zeros((C, 3))
        self.last_seen = np.full(C, -(10**9), np.int64)
        self.has_X = np.zeros(C, bool)
        self.X = np.zeros((C, 3))
        self.sigma = np.full(C, np.inf)
        self.n_visible = np.zeros(C, np.int64)
        self.n_found = np.zeros(C, np.int64)

    def kill(self, idx: np.ndarray) -> None:
        self.alive[idx] = False
        self.has_X[idx] = False
        self.obs_ok[idx] = False
        self.n_added[idx] = 0
        self.tid[idx] = -1
