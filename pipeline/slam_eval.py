"""Accuracy measurements of the SLAM core against ground truth (used by tests and ``bench/slam.py``).

* :func:`keypoint_errors`: 3D error of published keypoints against the true surface, given the exact
  depth map of the frame (error = distance from the keypoint to the back-projection of the depth at
  the pixel it reprojects to).
* :func:`run_vo_poses` + :func:`trajectory_metrics`: visual odometry against ground truth with the
  field's tool, ``evo`` (Grupp 2017): ATE and RPE over all frames (untracked frames are failures: the
  tracked fraction, and an ATE in which an untracked frame holds the last estimate), after Umeyama
  Sim(3) or SE(3) alignment (named in the result), and the per-frame step ratio (estimated / true)
  that shows a drifting scale or a freezing trajectory. :func:`run_vo` gives positions only.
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


SCALE_WINDOW = 5
"""Steps per window of the windowed scale ratio (sum of estimated over sum of true step lengths)."""


def run_vo_poses(
    images, intrinsics, gt_poses, config: TrackerConfig | None = None, anchor_with_gt: bool = True
) -> tuple[list[np.ndarray | None], np.ndarray, SlamCore]:
    """Run the core in VO mode over every frame.

    Returns ``(estimates, gt, core)``: one float64 ``(4, 4)`` world_T_camera or None (untracked) per
    frame; the ground-truth poses ``(F, 4, 4)`` in the core's output (z-up) world; the core (its
    ``counters``). The poses are handed over as in :func:`run_vo`.
    """
    cfg = config or TrackerConfig(mode="vo")
    if cfg.mode != "vo":
        raise ValueError("run_vo needs a TrackerConfig with mode='vo'")
    core = SlamCore(cfg)
    est: list[np.ndarray | None] = []
    for i, im in enumerate(images):
        out = core.process(im, intrinsics, gt_poses[i] if anchor_with_gt else None)
        est.append(None if out.world_T_camera is None else np.array(out.world_T_camera, dtype=np.float64))
    gt = np.array([core.up_T_world @ p for p in gt_poses], dtype=np.float64).reshape(-1, 4, 4)
    return est, gt, core


def trajectory_metrics(est: list[np.ndarray | None], gt: np.ndarray, align: str = "sim3") -> dict:
    """Trajectory error of per-frame estimates (None = untracked) against ``gt (F, 4, 4)`` with ``evo``.

    Args:
        align: ``sim3`` (Umeyama with scale: monocular VO, whose scale is unobservable) or ``se3``
            (rigid: scale taken as given, e.g. from the GPS baseline).

    Returns a dict: ``alignment``; ``frames``, ``tracked``, ``tracked_fraction``, ``untracked`` (frame
    ids); ``ate_rmse_m`` (evo APE, translation, RMSE over the tracked frames); ``ate_rmse_m_all`` (the
    same over all frames, an untracked frame holding the last estimate, the first estimate before
    any); ``rpe_trans_m`` / ``rpe_rot_deg`` (evo RPE RMSE, 1 frame apart, consecutive tracked frames,
    on the aligned trajectory); ``align_scale`` (the Sim(3) factor, 1 for SE(3)); ``step_ratio``
    (per frame, unaligned estimated / true step from the previous frame, NaN where either is
    untracked); ``scale_ratio_min`` / ``scale_ratio_max`` / ``scale_ratio_last`` (over windows of
    :data:`SCALE_WINDOW` steps, unaligned); ``min_step_ratio``.
    """
    from evo.core import lie_algebra, metrics  # deferred: evo, a dev extra
    from evo.core.geometry import GeometryException  # deferred: evo, a dev extra
    from evo.core.trajectory import PosePath3D  # deferred: evo, a dev extra

    if align not in ("sim3", "se3"):
        raise ValueError(f"align must be 'sim3' or 'se3', got {align!r}")
    F = len(gt)
    ids = [i for i, e in enumerate(est) if e is not None]
    res: dict = {
        "alignment": align,
        "frames": F,
        "tracked": len(ids),
        "tracked_fraction": len(ids) / max(F, 1),
        "untracked": [i for i in range(F) if est[i] is None],
    }
    nan = float("nan")
    if len(ids) < 3:
        return res | {"ate_rmse_m": nan, "ate_rmse_m_all": nan, "rpe_trans_m": nan, "rpe_rot_deg": nan}
    ref = PosePath3D(poses_se3=[gt[i] for i in ids])
    path = PosePath3D(poses_se3=[est[i] for i in ids])
    try:
        r, t, s = path.align(ref, correct_scale=align == "sim3")
    except GeometryException:
        # evo refuses a rank-deficient point set (a straight flight); Umeyama's SVD still has the
        # answer (the rotation about the line does not move the positions).
        s, r, t = geo.umeyama(path.positions_xyz, ref.positions_xyz, with_scale=align == "sim3")
        path.scale(s)
        path.transform(lie_algebra.se3(r, t))
        res["alignment_note"] = "collinear path: Umeyama by SVD (evo refused the rank)"
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, path))
    res["ate_rmse_m"] = float(ape.get_statistic(metrics.StatisticsType.rmse))
    held, last = [], est[ids[0]]
    for e in est:
        last = e if e is not None else last
        held.append(last)
    full = PosePath3D(poses_se3=held)
    if align == "sim3":
        full.scale(s)
    full.transform(lie_algebra.se3(r, t))
    ape_all = metrics.APE(metrics.PoseRelation.translation_part)
    ape_all.process_data((PosePath3D(poses_se3=list(gt)), full))
    res["ate_rmse_m_all"] = float(ape_all.get_statistic(metrics.StatisticsType.rmse))
    for key, rel in (
        ("rpe_trans_m", metrics.PoseRelation.translation_part),
        ("rpe_rot_deg", metrics.PoseRelation.rotation_angle_deg),
    ):
        rpe = metrics.RPE(rel, delta=1, delta_unit=metrics.Unit.frames)
        rpe.process_data((ref, path))
        res[key] = float(rpe.get_statistic(metrics.StatisticsType.rmse))
    res["align_scale"] = float(s)
    ratio = np.full(F, np.nan)
    for i in range(1, F):
        if est[i] is not None and est[i - 1] is not None:
            true = np.linalg.norm(gt[i][:3, 3] - gt[i - 1][:3, 3])
            if true > 1e-6:
                ratio[i] = np.linalg.norm(est[i][:3, 3] - est[i - 1][:3, 3]) / true
    res["step_ratio"] = [None if not np.isfinite(v) else round(float(v), 4) for v in ratio]
    ok = np.flatnonzero(np.isfinite(ratio))
    res["min_step_ratio"] = float(ratio[ok].min()) if ok.size else nan
    wins = []
    for j in range(0, max(len(ok) - SCALE_WINDOW + 1, 0)):
        sel = ok[j : j + SCALE_WINDOW]
        e_len = sum(np.linalg.norm(est[i][:3, 3] - est[i - 1][:3, 3]) for i in sel)  # type: ignore[index]
        g_len = sum(np.linalg.norm(gt[i][:3, 3] - gt[i - 1][:3, 3]) for i in sel)
        wins.append(e_len / max(g_len, 1e-9))
    res["scale_ratio_min"] = float(min(wins)) if wins else nan
    res["scale_ratio_max"] = float(max(wins)) if wins else nan
    res["scale_ratio_last"] = float(wins[-1]) if wins else nan
    return res


def run_vo(images, intrinsics, gt_poses, config: TrackerConfig | None = None, anchor_with_gt: bool = True):
    """Run the core in VO mode. Returns ``(est_positions (M, 3), gt_positions (M, 3), frame ids)``.

    The ground-truth poses are handed to the core only as a GPS would give them: the core uses them
    to anchor the first frame and to scale the initialisation baseline (``vo_scale=None``); every
    later pose is estimated by PnP. ``anchor_with_gt=False`` withholds them (scale 1, identity start).
    """
    poses, gt_all, _ = run_vo_poses(images, intrinsics, gt_poses, config, anchor_with_gt)
    ids = [i for i, p in enumerate(poses) if p is not None]
    est = np.array([poses[i][:3, 3] for i in ids]).reshape(-1, 3)  # type: ignore[index]
    return est, gt_all[ids, :3, 3].reshape(-1, 3), np.array(ids, np.int64)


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
