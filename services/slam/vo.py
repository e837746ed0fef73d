"""Visual odometry's pose estimation for :class:`services.slam.core.SlamCore` in ``vo`` mode: the
constant-velocity motion model, PnP RANSAC on 3D-2D matches, the two-view essential-matrix start and
the scale of that start. Pure functions of arrays (OpenCV), no tracker state: the core does the
bookkeeping (which matches, which tracks) and calls these.

References: Hartley & Zisserman, *Multiple View Geometry* (2nd ed.), 9.6 (essential matrix) and 7.1
(camera resection); ORB-SLAM (Mur-Artal et al. 2015) for the constant-velocity model.
"""

from __future__ import annotations

import cv2
import numpy as np

PNP_ITERATIONS = 100
"""RANSAC iterations of PnP (the prior guess from the motion model makes few enough)."""
MIN_PNP_MATCHES = 6
"""Fewest 3D-2D matches PnP is tried on (EPnP needs 4; 6 leaves RANSAC a choice)."""
MIN_ESSENTIAL_MATCHES = 8
"""Fewest distinct matches the essential matrix is tried on (the five-point minimal set plus slack)."""
ESSENTIAL_ITERATIONS = 1000
"""Most MAGSAC++ iterations of the essential matrix (OpenCV's default)."""
SPEED_SMOOTHING = 0.3
"""Weight of the newest step in the motion model's running speed (metres per frame)."""


class MotionModel:
    """The last two poses (float64 ``(4, 4)`` world_T_camera) and a smoothed speed (metres per frame)."""

    def __init__(self) -> None:
        self.poses: list[np.ndarray] = []
        self.speed: float | None = None

    def predict(self) -> np.ndarray:
        """The next pose at constant velocity (identity without poses, the last with one)."""
        if not self.poses:
            return np.eye(4)
        if len(self.poses) == 1:
            return self.poses[-1]
        a, b = self.poses[-2], self.poses[-1]
        return b @ (np.linalg.inv(a) @ b)

    def push(self, pose: np.ndarray) -> None:
        if self.poses:
            step = float(np.linalg.norm(pose[:3, 3] - self.poses[-1][:3, 3]))
            w = SPEED_SMOOTHING
            self.speed = step if self.speed is None else (1 - w) * self.speed + w * step
        self.poses = (self.poses + [pose])[-2:]

    def restart(self, first: np.ndarray, second: np.ndarray, speed: float) -> None:
        """After a two-view start: its two poses and the speed it implies."""
        self.poses = [first, second]
        self.speed = speed


def pnp_pose(
    obj: np.ndarray, img: np.ndarray, K: np.ndarray, guess: np.ndarray, reproj_px: float, min_inliers: int
) -> tuple[np.ndarray | None, np.ndarray, int]:
    """Camera pose from 3D-2D matches: RANSAC PnP from ``guess``, then Levenberg-Marquardt on the inliers.

    Args:
        obj: float64 ``(M, 3)`` world points (metres).
        img: float64 ``(M, 2)`` their pixels in this frame.
        K: ``(3, 3)`` camera matrix.
        guess: ``(4, 4)`` world_T_camera to start from (the motion model's prediction).
        reproj_px: RANSAC inlier threshold (pixels).
        min_inliers: fewest inliers for a pose.

    Returns:
        ``(world_T_camera or None, inlier indices into the matches, inlier count)``.
    """
    none = np.zeros(0, np.int64)
    if len(obj) < MIN_PNP_MATCHES:
        return None, none, 0
    cam_T_w = np.linalg.inv(guess)
    rvec, _ = cv2.Rodrigues(cam_T_w[:3, :3])
    tvec = cam_T_w[:3, 3].copy()
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj,
        img,
        K,
        None,
        rvec=rvec.copy(),
        tvec=tvec.reshape(3, 1),
        useExtrinsicGuess=True,
        iterationsCount=PNP_ITERATIONS,
        reprojectionError=reproj_px,
        confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    n_inl = 0 if inl is None else len(inl)
    if not ok or n_inl < min_inliers:
        return None, none, n_inl
    idx = inl[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    cam_T_w = np.eye(4)
    cam_T_w[:3, :3], cam_T_w[:3, 3] = R, tvec[:, 0]
    return np.linalg.inv(cam_T_w), idx.astype(np.int64), n_inl


def essential_motion(
    p0: np.ndarray, p1: np.ndarray, K: np.ndarray, threshold_px: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
    """The relative motion of two views from matched pixels ``p0, p1`` (float64 ``(M, 2)``).

    USAC MAGSAC++ (``cv2.USAC_MAGSAC``) rather than plain RANSAC: OpenCV's RANSAC five-point solver
    asserts (``solvePoly``) on degenerate minimal samples, which a static camera produces (many
    zero-flow matches, a few wrong ones): 668 of 3,000 adversarial match sets crashed it, none crashed
    MAGSAC++, whose start on KITTI 06 is as good or better. Pairs that cannot inform the motion (not
    finite, or the same pixel matched twice) are dropped first. A ``cv2.error`` that still escapes is
    returned as a reason (``"solver failed: ..."``), never raised.

    Returns ``(R (3, 3), t (3,) unit length, inlier indices)`` with ``x1 = R x0 + t`` (camera 1 from
    camera 0), or the reason it failed.
    """
    p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 2)
    idx = np.flatnonzero(np.all(np.isfinite(p0), axis=1) & np.all(np.isfinite(p1), axis=1))
    # One pair per pixel on either side (duplicates make the minimal samples degenerate).
    for p in (p0, p1):
        _, first = np.unique(np.round(p[idx] * 4.0), axis=0, return_index=True)
        idx = idx[np.sort(first)]
    if len(idx) < MIN_ESSENTIAL_MATCHES:
        return f"too few distinct matches for the essential matrix ({len(idx)})"
    a, b = np.ascontiguousarray(p0[idx]), np.ascontiguousarray(p1[idx])
    try:
        E, emask = cv2.findEssentialMat(
            a, b, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=threshold_px, maxIters=ESSENTIAL_ITERATIONS
        )
        if E is None or E.shape != (3, 3) or emask is None or not np.all(np.isfinite(E)):
            return "essential matrix failed"
        _, R, t, pmask = cv2.recoverPose(E, a, b, K, mask=emask.copy())
    except cv2.error as e:  # a degenerate sample the checks above did not foresee
        return "solver failed: " + str(e).strip().splitlines()[-1][:160]
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return "essential matrix gave a non-finite motion"
    return R, t[:, 0], idx[np.flatnonzero(pmask.ravel() > 0)]


def start_scale(
    fixed: float | None,
    ref_given: np.ndarray | None,
    given: np.ndarray | None,
    speed: float | None,
    frames: int,
) -> float:
    """Length (metres) of a two-view start's baseline: ``fixed`` when configured, else the distance of
    the two frames' given poses (the first GPS baseline), else the motion model's speed times the frames
    between them, else 1."""
    if fixed is not None:
        scale = float(fixed)
    elif ref_given is not None and given is not None:
        scale = float(np.linalg.norm(given[:3, 3] - ref_given[:3, 3]))
    elif speed is not None:
        scale = speed * frames
    else:
        scale = 1.0
    return max(scale, 1e-6)
