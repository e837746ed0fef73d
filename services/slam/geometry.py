"""Multi-view geometry for the SLAM front end: pure NumPy functions, batched over points.

Conventions (docs/CONTRACTS.md): OpenCV pinhole camera (x right, y down, z forward), intrinsics
``(fx, fy, cx, cy)`` in pixels, poses ``world_T_camera`` 4x4 (camera to world). A projection
matrix ``P = K [R | t]`` maps homogeneous world points to homogeneous pixels, with
``[R | t] = camera_T_world``.

Shapes use ``M`` for points (tracks) and ``K`` for observation slots per point; ``mask`` marks the
slots that hold an observation. References: Hartley & Zisserman, *Multiple View Geometry*, 2nd ed.,
section 12.2 (linear triangulation), 5.2 (covariance propagation); Mur-Artal et al., ORB-SLAM (2015),
section V for the parallax and chi-square tests; Umeyama (1991) for the similarity alignment.
"""

from __future__ import annotations

import numpy as np

CHI2_2DOF_95 = 5.991
"""Chi-square 95% quantile with 2 degrees of freedom: the ORB-SLAM reprojection outlier test."""

PARALLAX_COS_MAX = 0.9998
"""ORB-SLAM rejects a triangulation whose largest ray parallax has cos above this (about 1.15 deg)."""

MAX_LOOK_UP_DEG = 30.0
"""A camera of a drone (or car) in a z-up world looks at most this far above the horizon."""
MAX_ROLL_DEG = 55.0
"""... and is rolled at most this far. With 30 deg above, every camera of a y-down world (a car's,
driving level with any heading) breaks one of the two: ``sin^2 30 + sin^2 55 < 1``."""

UP_T_YDOWN = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
"""Rigid 4x4 from a y-down world (x right, y down, z forward: KITTI's) to a z-up one ``(x, z, -y)``."""

LEVEL_CAMERA = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
"""``world_T_camera`` of a level camera at the origin looking east (x) in the z-up world: the anchor of
visual odometry when no pose comes with the first frame."""

RIGID_TOL = 1e-3
"""Tolerance on ``R^T R = I``, ``det R = 1`` and the last row ``[0, 0, 0, 1]`` of a rigid pose."""


def camera_matrix(intrinsics: np.ndarray) -> np.ndarray:
    """``(fx, fy, cx, cy)`` -> K, float64 ``(3, 3)``."""
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics, dtype=np.float64).reshape(4))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def intrinsics_problem(intrinsics: np.ndarray, width: int, height: int) -> str | None:
    """Why ``(fx, fy, cx, cy)`` cannot describe a ``width x height`` image, or None when it can."""
    a = np.asarray(intrinsics, dtype=np.float64)
    if a.shape != (4,):
        return f"intrinsics must have 4 values (fx, fy, cx, cy), got shape {a.shape}"
    if not np.all(np.isfinite(a)):
        return "intrinsics contain non-finite values"
    fx, fy, cx, cy = a
    if fx <= 0 or fy <= 0:
        return f"focal lengths must be positive, got fx={fx:g} fy={fy:g}"
    if not (0 <= cx <= width and 0 <= cy <= height):
        return f"principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image"
    if not (0.05 < fx / max(width, 1) < 50 and 0.05 < fy / max(height, 1) < 50):
        return f"focal lengths fx={fx:g} fy={fy:g} are implausible for a {width}x{height} image"
    return None


def pose_problem(world_T_camera: np.ndarray, tol: float = RIGID_TOL) -> str | None:
    """Why a 4x4 matrix is not a rigid transform (rotation + translation), or None when it is."""
    T = np.asarray(world_T_camera, dtype=np.float64)
    if T.shape != (4, 4):
        return f"pose must be 4x4, got shape {T.shape}"
    if not np.all(np.isfinite(T)):
        return "pose contains non-finite values"
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        return f"pose last row must be [0, 0, 0, 1], got {T[3].tolist()}"
    R = T[:3, :3]
    orth = np.abs(R.T @ R - np.eye(3)).max()
    if orth > tol:
        return f"pose rotation is not orthonormal (max |R^T R - I| = {orth:.3g})"
    det = np.linalg.det(R)
    if abs(det - 1.0) > tol:
        return f"pose rotation has det {det:.4f}, expected 1 (reflection or scale)"
    return None


def upright_problem(world_T_camera: np.ndarray) -> str | None:
    """Why a rigid camera pose cannot be a drone camera's in a z-up world, or None when it can.

    Checks the camera's optical axis (camera z) is at most :data:`MAX_LOOK_UP_DEG` above the horizon,
    its x axis at most :data:`MAX_ROLL_DEG` out of the horizontal (roll), and that it is not upside down
    (image down, camera y, pointing up). A y-down world's level camera looks straight up.
    """
    R = np.asarray(world_T_camera, dtype=np.float64)[:3, :3]
    up_deg = float(np.degrees(np.arcsin(np.clip(R[2, 2], -1.0, 1.0))))
    roll_deg = float(np.degrees(np.arcsin(np.clip(abs(R[2, 0]), 0.0, 1.0))))
    hint = " (a y-down world such as KITTI's? set TrackerConfig.world_up='-y')"
    if up_deg > MAX_LOOK_UP_DEG:
        return f"camera looks {up_deg:.0f} deg above the horizon of a z-up world{hint}"
    if roll_deg > MAX_ROLL_DEG:
        return f"camera is rolled {roll_deg:.0f} deg in a z-up world{hint}"
    if R[2, 1] > 0.5:
        return f"camera is upside down in a z-up world{hint}"
    return None


def projection_matrix(K: np.ndarray, world_T_camera: np.ndarray) -> np.ndarray:
    """``P = K [R^T | -R^T t]`` for a camera-to-world pose: float64 ``(3, 4)``."""
    T = np.asarray(world_T_camera, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return np.asarray(K, dtype=np.float64) @ np.concatenate([R.T, (-R.T @ t)[:, None]], axis=1)


def project(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points: ``P (..., 3, 4)``, ``X (..., 3)`` -> pixels ``(..., 2)``, depth ``(...,)``.

    Depth is the third homogeneous coordinate, equal to the camera z for ``P = K [R | t]``.
    Pixels of points with depth <= 0 are returned as they come out (callers test the depth).
    """
    x = np.einsum("...ij,...j->...i", P[..., :3], X) + P[..., 3]
    z = x[..., 2]
    zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
    return x[..., :2] / zs[..., None], z


def triangulate_dlt(P: np.ndarray, uv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Linear multi-view triangulation (H&Z 12.2), batched.

    Args:
        P: float64 ``(M, K, 3, 4)`` projection matrices of the observations.
        uv: ``(M, K, 2)`` observed pixels.
        mask: bool ``(M, K)``; at least two observations per point are needed for a meaningful answer.

    Returns:
        float64 ``(M, 3)`` world points (NaN where the homogeneous scale vanishes).
    """
    u = uv[..., 0:1]
    v = uv[..., 1:2]
    r1 = u * P[..., 2, :] - P[..., 0, :]
    r2 = v * P[..., 2, :] - P[..., 1, :]
    A = np.concatenate([r1, r2], axis=1)  # (M, 2K, 4)
    # Normalise every row (equal weight per equation) and zero the empty slots.
    A = A / np.maximum(np.linalg.norm(A, axis=-1, keepdims=True), 1e-12)
    w = np.concatenate([mask, mask], axis=1).astype(np.float64)
    A = A * w[..., None]
    # Smallest eigenvector of A^T A (4x4) is the null vector of A.
    _, vecs = np.linalg.eigh(np.einsum("mki,mkj->mij", A, A))
    Xh = vecs[..., 0]
    s = Xh[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / s[:, None]
    X[np.abs(s) < 1e-12] = np.nan
    return X


def _normal_equations(P, uv, inv_var, mask, X):
    x = np.einsum("mkij,mj->mki", P[..., :3], X) + P[..., 3]
    z = x[..., 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    proj = x[..., :2] / zs[..., None]
    r = proj - uv  # (M, K, 2)
    # d(u)/dX = (P0 - u P2) / z, d(v)/dX = (P1 - v P2) / z (first three columns of the rows).
    J0 = (P[..., 0, :3] - proj[..., 0:1] * P[..., 2, :3]) / zs[..., None]
    J1 = (P[..., 1, :3] - proj[..., 1:2] * P[..., 2, :3]) / zs[..., None]
    w = np.where(mask, inv_var, 0.0)[..., None]
    H = np.einsum("mki,mkj->mij", J0 * w, J0) + np.einsum("mki,mkj->mij", J1 * w, J1)
    g = np.einsum("mki,mk->mi", J0 * w, r[..., 0]) + np.einsum("mki,mk->mi", J1 * w, r[..., 1])
    return H, g, r, z


def refine_points(
    P: np.ndarray, uv: np.ndarray, sigma_px: np.ndarray, mask: np.ndarray, X: np.ndarray, iterations: int = 3
) -> np.ndarray:
    """Gauss-Newton on the weighted reprojection error of each point, poses fixed.

    Args:
        P: ``(M, K, 3, 4)``; uv: ``(M, K, 2)`` pixels; sigma_px: ``(M, K)`` pixel noise (1 sigma);
        mask: bool ``(M, K)``; X: ``(M, 3)`` starting points (e.g. from :func:`triangulate_dlt`).

    Returns:
        float64 ``(M, 3)`` refined points; points whose normal equations are singular keep their start.
    """
    X = np.array(X, dtype=np.float64, copy=True)
    inv_var = 1.0 / np.square(sigma_px)
    ok = np.all(np.isfinite(X), axis=1)
    for _ in range(iterations):
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            break
        H, g, _, _ = _normal_equations(P[idx], uv[idx], inv_var[idx], mask[idx], X[idx])
        H = H + 1e-9 * np.eye(3)
        with np.errstate(invalid="ignore"):
            det = np.linalg.det(H)
        good = np.isfinite(det) & (np.abs(det) > 1e-30)
        step = np.zeros_like(X[idx])
        if good.any():
            step[good] = np.linalg.solve(H[good], -g[good][..., None])[..., 0]
        X[idx] += step
    return X


def point_residuals(
    P: np.ndarray, uv: np.ndarray, sigma_px: np.ndarray, mask: np.ndarray, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-observation chi2 ``|r|^2 / sigma^2`` ``(M, K)``, depth ``(M, K)`` and the covariance of X.

    The covariance ``(M, 3, 3)`` (square metres) is ``(J^T Sigma^-1 J)^-1`` at X (H&Z 5.2.2): the
    first-order spread of the least-squares point under pixel noise ``sigma_px`` with exact poses.
    Singular systems give an infinite covariance.
    """
    inv_var = 1.0 / np.square(sigma_px)
    H, _, r, z = _normal_equations(P, uv, inv_var, mask, X)
    chi2 = np.sum(r * r, axis=-1) * inv_var
    chi2 = np.where(mask, chi2, 0.0)
    cov = np.full(H.shape, np.inf)
    with np.errstate(invalid="ignore"):
        det = np.linalg.det(H)
    good = np.isfinite(det) & (det > 1e-30)
    if good.any():
        cov[good] = np.linalg.inv(H[good])
    return chi2, z, cov


def min_parallax_cos(centers: np.ndarray, mask: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Cosine of the widest angle between any two viewing rays of each point: ``(M,)``.

    ``centers`` ``(M, K, 3)`` are the camera centres of the observations. Points with fewer than two
    observations get 1.0 (no parallax).
    """
    d = X[:, None, :] - centers
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    cos = np.einsum("mai,mbi->mab", d, d)
    pair = mask[:, :, None] & mask[:, None, :]
    cos = np.where(pair, cos, 1.0)
    return cos.min(axis=(1, 2))


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991). ``src``, ``dst``: ``(N, 3)``.

    Returns ``(s, R (3, 3), t (3,))``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"umeyama needs two (N>=3, 3) arrays of equal shape, got {src.shape} {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / src.shape[0]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = (a * a).sum() / src.shape[0]
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def ate_rmse(est_positions: np.ndarray, gt_positions: np.ndarray, with_scale: bool = True) -> float:
    """Absolute trajectory error (metres): RMSE of positions after Umeyama Sim(3) alignment."""
    s, R, t = umeyama(est_positions, gt_positions, with_scale=with_scale)
    aligned = (s * (R @ np.asarray(est_positions, dtype=np.float64).T)).T + t
    return float(np.sqrt(np.mean(np.sum((aligned - gt_positions) ** 2, axis=1))))


def drone_pose_from_camera(world_T_camera: np.ndarray) -> tuple[float, float, float]:
    """Drone ``(x, y, yaw)`` from a camera pose: camera centre and the heading of its optical axis.

    Used when a frame carries no body pose. The optical axis (camera z) projected on the ground plane
    gives the heading; a camera looking straight down falls back to the camera's "up" (-y) direction.
    """
    T = np.asarray(world_T_camera, dtype=np.float64)
    z = T[:3, 2]
    fwd = z[:2] if np.hypot(z[0], z[1]) > 1e-6 else -T[:2, 1]
    return float(T[0, 3]), float(T[1, 3]), float(np.arctan2(fwd[1], fwd[0]))
