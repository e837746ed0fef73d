"""Windowed bundle adjustment of keyframe poses and map points (COLMAP's Ceres adjuster), a pure
function of arrays.

:func:`window_ba` refines the camera poses of a window of frames and the points they observe by
Levenberg-Marquardt on the reprojection error (Ceres, Schur complement), with a Huber loss
(``k = sqrt(5.991)`` pixels: the chi2 95% gate of ORB-SLAM's local BA) on every observation. The gauge
and, for monocular VO, the scale are held by frames that stay fixed (ORB-SLAM fixes the keyframes
outside its local window); with every frame fixed it refines the points alone (mapping mode, poses
given). Observations that stay above the chi2 gate after the solve are reported for the caller to drop.

The solver is ``pycolmap`` (COLMAP's Python bindings, BSD): on a 10-frame, 400-point, 3,900-observation
window it solved 10 iterations in 46 ms against 290-330 ms for GTSAM 4.3's Levenberg-Marquardt on the
same factor graph, to the same error; its only dependency is numpy (GTSAM 4.3.0 requires pytest at run
time). It is optional (the ``slam`` extra): :data:`AVAILABLE` says whether it imports, and
:func:`window_ba` raises :class:`BAUnavailable` without it, which the core turns into "no BA".

References: Triggs et al., *Bundle Adjustment - A Modern Synthesis* (1999); Mur-Artal et al.,
ORB-SLAM (2015), section VI-D (local BA); Schoenberger & Frahm, COLMAP (2016).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

try:
    import pycolmap

    AVAILABLE = True
except ImportError:  # the service still runs, without BA
    pycolmap = None
    AVAILABLE = False

HUBER_K = float(np.sqrt(5.991))
"""Huber threshold on the whitened residual: the chi2 (2 dof) 95% gate, as ORB-SLAM's local BA."""


class BAUnavailable(RuntimeError):
    """pycolmap is not installed (``pip install '.[slam]'``)."""


@dataclass
class BAResult:
    poses: np.ndarray
    """float64 (F, 4, 4): refined world_T_camera of the window's frames (fixed ones unchanged)."""
    points: np.ndarray
    """float64 (M, 3): refined points (metres)."""
    chi2: np.ndarray
    """float64 (O,): squared reprojection error (pixels^2) of every observation after the solve."""
    error_before: float
    """Ceres cost (half the sum of robust squared residuals) before and after."""
    error_after: float
    iterations: int
    """Ceres iterations; -1 when the solve failed and the start came back."""


def window_ba(
    poses: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    points: np.ndarray,
    obs_frame: np.ndarray,
    obs_point: np.ndarray,
    obs_uv: np.ndarray,
    fixed: np.ndarray,
    iterations: int = 10,
) -> BAResult:
    """Bundle-adjust a window of frames and the points they see.

    Args:
        poses: float64 ``(F, 4, 4)`` world_T_camera of the window's frames (the start).
        K: ``(3, 3)`` camera matrix (one pinhole camera for the window, not refined).
        size: ``(width, height)`` of the images (pixels).
        points: ``(M, 3)`` world points (metres), the start; every point needs 2+ observations.
        obs_frame: int ``(O,)`` index into ``poses`` of each observation (one per frame and point).
        obs_point: int ``(O,)`` index into ``points``.
        obs_uv: ``(O, 2)`` observed pixels.
        fixed: bool ``(F,)``: frames whose pose is held (gauge and scale); all True refines points only.
        iterations: most Levenberg-Marquardt iterations.

    Returns:
        :class:`BAResult`; the reprojection errors are in pixels (unit noise: the Huber threshold is in
        pixels too).

    Raises:
        BAUnavailable: pycolmap is not installed.
    """
    if not AVAILABLE:
        raise BAUnavailable("bundle adjustment needs pycolmap: pip install '.[slam]'")
    poses = np.asarray(poses, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    obs_uv = np.asarray(obs_uv, dtype=np.float64)
    F, M, O = len(poses), len(points), len(obs_frame)
    if obs_point.shape != (O,) or obs_uv.shape != (O, 2) or fixed.shape != (F,):
        raise ValueError("window_ba: observation arrays and fixed must have matching lengths")
    w, h = size
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="PINHOLE", width=int(w), height=int(h), params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=1
    )
    rec.add_camera_with_trivial_rig(cam)
    pids = [rec.add_point3D(points[m], pycolmap.Track()) for m in range(M)]
    cfg = pycolmap.BundleAdjustmentConfig()
    cfg.set_constant_cam_intrinsics(1)
    order = np.argsort(obs_frame, kind="stable")
    bounds = np.searchsorted(obs_frame[order], np.arange(F + 1))
    for f in range(F):
        sel = order[bounds[f] : bounds[f + 1]]
        p2d = pycolmap.Point2DList([pycolmap.Point2D(obs_uv[o], pids[obs_point[o]]) for o in sel])
        image = pycolmap.Image(name=str(f), points2D=p2d, camera_id=1, image_id=f + 1)
        Tcw = np.linalg.inv(poses[f])
        rec.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(pycolmap.Rotation3d(Tcw[:3, :3]), Tcw[:3, 3])
        )
        for k, o in enumerate(sel):
            rec.point3D(pids[obs_point[o]]).track.add_element(f + 1, k)
        cfg.add_image(f + 1)
        if fixed[f]:
            cfg.set_constant_rig_from_world_pose(f + 1)
    opt = pycolmap.BundleAdjustmentOptions()
    opt.refine_focal_length = False
    opt.refine_extra_params = False
    opt.refine_principal_point = False
    opt.print_summary = False
    opt.ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    opt.ceres.loss_function_scale = HUBER_K
    opt.ceres.solver_options.max_num_iterations = int(iterations)
    opt.ceres.solver_options.num_threads = 1
    try:
        summary = pycolmap.create_default_bundle_adjuster(opt, cfg, rec).solve()
    except Exception:  # noqa: BLE001 - any solver failure leaves the start as it was
        chi2 = _chi2(poses, K, points, obs_frame, obs_point, obs_uv)
        return BAResult(poses.copy(), points.copy(), chi2, float("nan"), float("nan"), -1)
    new_poses = poses.copy()
    for f in range(F):
        m = np.eye(4)
        m[:3] = rec.image(f + 1).cam_from_world().matrix()
        new_poses[f] = np.linalg.inv(m)
    new_points = np.stack([rec.point3D(p).xyz for p in pids]) if M else points.copy()
    ok = np.all(np.isfinite(new_points)) and np.all(np.isfinite(new_poses))
    if not ok:
        chi2 = _chi2(poses, K, points, obs_frame, obs_point, obs_uv)
        return BAResult(poses.copy(), points.copy(), chi2, float("nan"), float("nan"), -1)
    chi2 = _chi2(new_poses, K, new_points, obs_frame, obs_point, obs_uv)
    ceres = summary.ceres_summary if hasattr(summary, "ceres_summary") else None
    e0 = float(getattr(ceres, "initial_cost", np.nan)) if ceres is not None else float("nan")
    e1 = float(getattr(ceres, "final_cost", np.nan)) if ceres is not None else float("nan")
    n_it = int(getattr(ceres, "num_successful_steps", 0)) if ceres is not None else 0
    return BAResult(new_poses, new_points, chi2, e0, e1, n_it)


def _chi2(poses, K, points, obs_frame, obs_point, obs_uv) -> np.ndarray:
    """Squared reprojection error per observation (pixels^2; inf behind the camera)."""
    Rcw = np.transpose(poses[:, :3, :3], (0, 2, 1))
    tcw = -np.einsum("fij,fj->fi", Rcw, poses[:, :3, 3])
    Xc = np.einsum("oij,oj->oi", Rcw[obs_frame], points[obs_point]) + tcw[obs_frame]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc[:, :2] / z[:, None]) @ K[:2, :2].T + K[:2, 2]
        chi2 = np.sum((uv - obs_uv) ** 2, axis=1)
    return np.where(z > 0, chi2, np.inf)
