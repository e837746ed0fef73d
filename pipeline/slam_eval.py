"""Accuracy measurements of the SLAM core against ground truth (used by tests and ``bench/slam.py``).

* :func:`keypoint_errors`: 3D error of published keypoints against the true surface, given the exact
  depth map of the frame (error = distance from the keypoint to the back-projection of the depth at
  the pixel it reprojects to).
* :func:`run_vo` + :func:`services.slam.geometry.ate_rmse`: visual-odometry trajectory error after
  Umeyama Sim(3) alignment.
* :func:`load_kitti`: the KITTI odometry frames in ``../shared/data/real/kitti_06_frames_000_050/``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from services.slam import geometry as geo
from services.slam.config import TrackerConfig
from services.slam.core import KeypointSet, SlamCore


def load_kitti(folder: str | Path, max_frames: int | None = None):
    """KITTI odometry frames: ``(images list of uint8 (H, W), intrinsics (4,), poses (F, 4, 4))``.

    ``calib.txt`` holds the 3x4 projection matrices (first line: left grey camera), ``poses.txt`` the
    camera-to-world poses of the left camera as 12 values per line (row-major 3x4).
    """
    folder = Path(folder)
    P0 = np.array(folder.joinpath("calib.txt").read_text().split()[:12], dtype=np.float64).reshape(3, 4)
    intr = np.array([P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2]])
    rows = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows
    files = sorted((folder / "image_l").glob("*.png"))
    n = min(len(files), len(poses)) if max_frames is None else min(len(files), len(poses), max_frames)
    images = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files[:n]]
    return images, intr, poses[:n]


def run_vo(images, intrinsics, gt_poses, config: TrackerConfig | None = None, anchor_with_gt: bool = True):
    """Run the core in VO mode. Returns ``(est_positions (M, 3), gt_positions (M, 3), frame ids)``.

    The ground-truth poses are handed to the core only as a GPS would give them: the core uses them
    to anchor the first frame and to scale the initialisation baseline (``vo_scale=None``); every
    later pose is estimated by PnP. ``anchor_with_gt=False`` withholds them (scale 1, identity start).
    """
    cfg = config or TrackerConfig(mode="vo")
    if cfg.mode != "vo":
        raise ValueError("run_vo needs a TrackerConfig with mode='vo'")
    core = SlamCore(cfg)
    est, gt, ids = [], [], []
    for i, im in enumerate(images):
        pose = gt_poses[i] if anchor_with_gt else None
        out = core.process(im, intrinsics, pose)
        if out.world_T_camera is not None:
            est.append(out.world_T_camera[:3, 3])
            gt.append((core.up_T_world @ gt_poses[i])[:3, 3])
            ids.append(i)
    return np.array(est).reshape(-1, 3), np.array(gt).reshape(-1, 3), np.array(ids, np.int64)


def keypoint_errors(
    kps: KeypointSet, depth: np.ndarray, intrinsics: np.ndarray, world_T_camera: np.ndarray
) -> np.ndarray:
    """3D error (metres) of each valid keypoint against the true surface seen in ``depth``.

    Args:
        kps: the frame's keypoints.
        depth: float ``(H, W)`` metric z-depth of the same frame (inf for sky), at the resolution the
            intrinsics describe (need not be the SLAM image's).
        intrinsics: ``(fx, fy, cx, cy)`` of ``depth``.
        world_T_camera: pose of ``depth``'s camera.

    Returns:
        float64 ``(n_valid,)``: distance from each keypoint to the surface point that the depth map
        shows at the (nearest) pixel the keypoint projects to; inf where it projects outside the
        image, behind the camera, or onto sky.
    """
    X = kps.world[kps.valid].astype(np.float64)
    K = geo.camera_matrix(intrinsics)
    P = geo.projection_matrix(K, world_T_camera)
    uv, z = geo.project(P, X)
    h, w = depth.shape
    # OpenCV convention: pixel (c, r) is centred on integer coordinates.
    c = np.round(uv[:, 0]).astype(np.int64)
    r = np.round(uv[:, 1]).astype(np.int64)
    inside = (z > 0) & (c >= 0) & (c < w) & (r >= 0) & (r < h)
    err = np.full(len(X), np.inf)
    if inside.any():
        d = depth[r[inside], c[inside]].astype(np.float64)
        px = np.stack([c[inside], r[inside], np.ones(inside.sum())], axis=1).astype(np.float64)
        ray = np.linalg.solve(K, px.T).T  # z = 1
        with np.errstate(invalid="ignore"):
            Xw = (ray * d[:, None]) @ world_T_camera[:3, :3].T + world_T_camera[:3, 3]
            e = np.linalg.norm(Xw - X[inside], axis=1)
        err[inside] = np.where(np.isfinite(d), e, np.inf)
    return err


def summarize(errors: np.ndarray) -> dict:
    """Median, p90 and count of finite errors (metres)."""
    e = np.asarray(errors, dtype=np.float64)
    f = e[np.isfinite(e)]
    if f.size == 0:
        return {"median": float("nan"), "p90": float("nan"), "n": 0, "n_inf": int(e.size)}
    return {
        "median": float(np.median(f)),
        "p90": float(np.percentile(f, 90)),
        "n": int(f.size),
        "n_inf": int(e.size - f.size),
    }
