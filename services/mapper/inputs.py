"""The model's inputs from what a moment brings: the camera image (and depth) resized for the model,
the SLAM keypoints in window coordinates padded to the model's ``N``, the drone pose from the camera
pose (docs/CONTRACTS.md, "VGF-Net model inputs and outputs")."""

from __future__ import annotations

import cv2
import numpy as np

from services.mapper.backends import IMAGE_SIZE


def prepare_image(image: np.ndarray) -> np.ndarray:
    """Camera image to the model's ``image`` input.

    Args:
        image: uint8 (H, W, 3) RGB, or float (H, W, 3) RGB in [0, 1]; a (H, W) grey image is repeated.

    Returns:
        float32 (1, 3, 224, 224) RGB in [0, 1].
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {img.shape}")
    img = img[:, :, :3]
    if img.shape[0] != IMAGE_SIZE or img.shape[1] != IMAGE_SIZE:
        shrink = img.shape[0] > IMAGE_SIZE or img.shape[1] > IMAGE_SIZE
        interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        img = cv2.resize(np.ascontiguousarray(img), (IMAGE_SIZE, IMAGE_SIZE), interpolation=interp)
    if img.dtype == np.uint8:
        out = img.astype(np.float32) * np.float32(1.0 / 255.0)
    else:
        out = np.clip(img.astype(np.float32), 0.0, 1.0)
    return np.ascontiguousarray(out.transpose(2, 0, 1)[None])


def prepare_depth(depth: np.ndarray) -> np.ndarray:
    """Depth image float (H, W) metres to the ``depth`` input float32 (1, 1, 224, 224).

    +inf (no return, sky) is kept: the model clips depth to its ``depth_max``; NaN becomes +inf too.
    """
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    d = np.where(np.isnan(d), np.float32(np.inf), d)
    if d.shape != (IMAGE_SIZE, IMAGE_SIZE):
        d = cv2.resize(d, (IMAGE_SIZE, IMAGE_SIZE), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(d[None, None])


def select_keypoints(
    uvh: np.ndarray, n: int, window: int, sigma: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """Keypoints in window coordinates to the model's fixed-size ``keypoints`` / ``kp_valid``.

    Keeps the finite points inside the window (``0 <= u, v < W``), the most precise (smallest
    ``sigma``) first when sigmas are given, else in the given order; truncates to ``n``; pads with zeros.

    Args:
        uvh: float (M, 3) window coordinates (u, v, h).
        n: N, the model's keypoint count.
        window: W.
        sigma: optional float (M,) position uncertainty, metres.

    Returns:
        ``keypoints`` float32 (1, n, 3), ``kp_valid`` float32 (1, n), and the number of real keypoints.
    """
    p = np.asarray(uvh, dtype=np.float64).reshape(-1, 3)
    ok = np.isfinite(p).all(axis=1)
    ok &= (p[:, 0] >= 0) & (p[:, 0] < window) & (p[:, 1] >= 0) & (p[:, 1] < window)
    idx = np.flatnonzero(ok)
    if sigma is not None and idx.size > n:
        s = np.asarray(sigma, dtype=np.float64).reshape(-1)
        if s.shape[0] == p.shape[0]:
            s = np.where(np.isfinite(s), s, np.inf)
            idx = idx[np.argsort(s[idx], kind="stable")]
    idx = idx[:n]
    kp = np.zeros((1, n, 3), np.float32)
    valid = np.zeros((1, n), np.float32)
    kp[0, : idx.size] = p[idx]
    valid[0, : idx.size] = 1.0
    return kp, valid, int(idx.size)


def pose_from_camera(world_T_camera: np.ndarray) -> tuple[float, float, float]:
    """Drone pose ``(x, y, yaw)`` on the map from a camera pose when no body pose is given.

    ``x, y`` is the camera centre; ``yaw`` the heading of the optical axis projected on the ground, or,
    for a camera looking nearly straight down, of the image's up direction (camera ``-y``).
    """
    T = np.asarray(world_T_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"world_T_camera must be a finite 4x4 matrix, got shape {T.shape}")
    z = T[:3, 2]
    if np.hypot(z[0], z[1]) < 0.2:
        z = -T[:3, 1]
    return float(T[0, 3]), float(T[1, 3]), float(np.arctan2(z[1], z[0]))
