"""Synthetic scenes with exact geometry for the SLAM tests: a textured ground plane seen by a
forward-tilted camera (rendered with ``cv2.warpPerspective``), and random 3D points."""

from __future__ import annotations

import cv2
import numpy as np

TEX_RES = 0.1
"""Texture resolution, metres per texel."""


def look_pose(pos, yaw: float, pitch_down: float) -> np.ndarray:
    """``world_T_camera`` of a camera at ``pos`` heading ``yaw`` (ccw from east), pitched ``pitch_down``."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch_down), np.sin(pitch_down)
    z = np.array([cy * cp, sy * cp, -sp])
    x = np.array([sy, -cy, 0.0])
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, pos
    return T


def make_texture(size_px: int = 2048, seed: int = 0) -> np.ndarray:
    """Multi-scale noise texture (uint8, grey) with corners at every scale."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size_px, size_px), np.float32)
    for cell, amp in ((256, 1.0), (64, 0.8), (16, 0.7), (4, 0.6)):
        n = size_px // cell
        small = rng.random((n, n)).astype(np.float32)
        acc += amp * cv2.resize(small, (size_px, size_px), interpolation=cv2.INTER_NEAREST)
    acc = cv2.GaussianBlur(acc, (0, 0), 0.8)
    acc = (acc - acc.min()) / (acc.max() - acc.min())
    return (acc * 255).astype(np.uint8)


class PlaneScene:
    """Ground plane z = 0 covering ``[x0, x0 + size] x [y0, y0 + size]`` with a noise texture."""

    def __init__(self, size_px: int = 2048, x0: float = -100.0, y0: float = -100.0, seed: int = 0):
        self.tex = make_texture(size_px, seed)
        self.A = np.array([[TEX_RES, 0, x0], [0, TEX_RES, y0], [0, 0, 1.0]])

    def render(self, pose: np.ndarray, intr, size) -> tuple[np.ndarray, np.ndarray]:
        """Grey image ``(h, w)`` uint8 and exact z-depth ``(h, w)`` float32 (inf above the horizon)."""
        w, h = size
        fx, fy, cx, cy = intr
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        R, C = pose[:3, :3], pose[:3, 3]
        Rcw, tcw = R.T, -R.T @ C
        H = K @ np.stack([Rcw[:, 0], Rcw[:, 1], tcw], axis=1) @ self.A
        img = cv2.warpPerspective(self.tex, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))  # OpenCV centres
        rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1) @ R.T
        with np.errstate(divide="ignore"):
            depth = np.where(rays[..., 2] < -1e-6, C[2] / -rays[..., 2], np.inf)
        return img, depth.astype(np.float32)


def intrinsics_for(size, hfov_deg: float = 70.0):
    w, h = size
    f = (w / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([f, f, w / 2, h / 2])


def straight_flight(
    n: int,
    altitude: float = 20.0,
    speed: float = 1.0,
    yaw: float = 0.3,
    pitch_deg: float = 45.0,
    start=(-40.0, -20.0),
) -> list[np.ndarray]:
    """Poses of a straight flight at constant altitude, ``speed`` metres per frame."""
    d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    p0 = np.array([start[0], start[1], altitude])
    return [look_pose(p0 + i * speed * d, yaw, np.radians(pitch_deg)) for i in range(n)]
