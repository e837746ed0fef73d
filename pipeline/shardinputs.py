"""Dataset shards as the model's NumPy inputs, with no torch (the runtime install evaluates ONNX models).

* :func:`load_shard` reads one ``shard_XXXXX.npz`` (checked by :func:`common.shards.load_shard`) and its
  keypoints: the SLAM sidecar ``shard_XXXXX.kp.npz`` when it exists (``kp_source = "slam"``),
  otherwise keypoints simulated from the stored depth images (``kp_source = "depth-sim"``,
  :func:`depth_sim_keypoints`);
* :func:`sequence_arrays` cuts a batch of sequences into the model's inputs (float32, time-major).

:mod:`pipeline.data` (torch: the training ``Dataset`` and tensors) is built on these.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import cv2
import numpy as np

from common import shards
from common.shards import read_manifest, window_spec_from_manifest
from common.window import WindowSpec, world_to_window

KP_SOURCES = ("auto", "slam", "depth-sim")
DEPTH_MAX = 150.0
"""Depth beyond this (and inf, the sky) is clipped in the depth input (metres)."""
SIM_NOISE_BASE = 0.3
"""depth-sim keypoint noise: sigma = SIM_NOISE_BASE + SIM_NOISE_PER_M * range (metres)."""
SIM_NOISE_PER_M = 0.01


def depth_sim_keypoints(
    image: np.ndarray,
    depth: np.ndarray,
    world_T_camera: np.ndarray,
    intrinsics: np.ndarray,
    drone_pose: np.ndarray,
    spec: WindowSpec,
    n: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints simulated from one RGB-D frame (stand-in for SLAM, named ``depth-sim``).

    ORB-like corners (``cv2.goodFeaturesToTrack`` on the grey image) are back-projected with the stored
    depth, moved to the world with ``world_T_camera``, perturbed by gaussian noise of
    ``SIM_NOISE_BASE + SIM_NOISE_PER_M * range`` metres, and put into window coordinates. Those inside
    the window are kept, strongest corners first.

    Args: image uint8 ``(H, W, 3)``; depth ``(H, W)`` metres (z, inf = sky); world_T_camera ``(4, 4)``;
    intrinsics ``(4,)`` fx, fy, cx, cy; drone_pose ``(3,)`` x, y, yaw.

    Returns ``(kp_window (n, 3) float32, kp_valid (n,) bool, kp_world (n, 3) float32)``.
    """
    grey = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(grey, maxCorners=4 * n, qualityLevel=0.005, minDistance=4)
    out = np.zeros((n, 3), np.float32)
    out_w = np.zeros((n, 3), np.float32)
    valid = np.zeros(n, bool)
    if corners is None:
        return out, valid, out_w
    xy = corners.reshape(-1, 2)
    px = np.clip(np.round(xy).astype(np.int64), 0, [depth.shape[1] - 1, depth.shape[0] - 1])
    z = depth[px[:, 1], px[:, 0]].astype(np.float64)
    ok = np.isfinite(z) & (z > 0.1) & (z < DEPTH_MAX)
    xy, z = xy[ok], z[ok]
    if len(z) == 0:
        return out, valid, out_w
    fx, fy, cx, cy = (float(a) for a in intrinsics)
    cam = np.stack([(xy[:, 0] - cx) / fx * z, (xy[:, 1] - cy) / fy * z, z, np.ones_like(z)], axis=1)
    world = (np.asarray(world_T_camera, np.float64) @ cam.T).T[:, :3]
    rng_m = np.linalg.norm(cam[:, :3], axis=1)
    world = world + rng.normal(size=world.shape) * (SIM_NOISE_BASE + SIM_NOISE_PER_M * rng_m)[:, None]
    uvh = world_to_window(world, drone_pose[:2], float(drone_pose[2]), spec)
    W = spec.size
    inside = (uvh[:, 0] >= 0) & (uvh[:, 0] < W) & (uvh[:, 1] >= 0) & (uvh[:, 1] < W)
    uvh, world = uvh[inside][:n], world[inside][:n]
    m = len(uvh)
    out[:m], out_w[:m], valid[:m] = uvh, world, True
    return out, valid, out_w


def _fit_n(a: np.ndarray, n: int, axis: int = 2) -> np.ndarray:
    """Truncate or zero-pad axis ``axis`` to length ``n``."""
    if a.shape[axis] >= n:
        return np.take(a, np.arange(n), axis=axis)
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, n - a.shape[axis])
    return np.pad(a, pad)


def load_shard(
    path: str | Path,
    n_keypoints: int = 50,
    keypoints: str = "auto",
    spec: WindowSpec | None = None,
    seed: int = 0,
) -> dict:
    """One shard as a dict of arrays (contract keys) plus ``kp_window``, ``kp_valid``, ``kp_source``.

    ``keypoints``: ``"slam"`` needs the sidecar, ``"depth-sim"`` always simulates, ``"auto"`` uses the
    sidecar if present and falls back to ``depth-sim``.
    """
    if keypoints not in KP_SOURCES:
        raise ValueError(f"keypoints must be one of {KP_SOURCES}, got {keypoints!r}")
    path = Path(path)
    d = shards.load_shard(path)
    S, T, W = d["gt_window"].shape[:3]
    if spec is None:
        spec = window_spec_from_manifest(read_manifest(path.parent.parent), W)
    side = shards.sidecar_path(path)
    if keypoints in ("auto", "slam") and side.exists():
        z = shards.read_sidecar(path, dims={"S": S, "T": T})
        d["kp_window"] = _fit_n(z["kp_window"].astype(np.float32), n_keypoints)
        d["kp_valid"] = _fit_n(z["kp_valid"].astype(bool), n_keypoints)
        d["kp_source"] = "slam"
    elif keypoints == "slam":
        raise FileNotFoundError(f"no SLAM keypoint sidecar {side}")
    else:
        kp = np.zeros((S, T, n_keypoints, 3), np.float32)
        valid = np.zeros((S, T, n_keypoints), bool)
        rng = np.random.default_rng([seed, zlib.crc32(path.name.encode())])
        for si in range(S):
            for t in range(T):
                kp[si, t], valid[si, t], _ = depth_sim_keypoints(
                    d["images"][si, t],
                    d["depths"][si, t].astype(np.float32),
                    d["world_T_camera"][si, t],
                    d["intrinsics"][si, t],
                    d["drone_pose"][si, t],
                    spec,
                    n_keypoints,
                    rng,
                )
        d["kp_window"], d["kp_valid"] = kp, valid
        d["kp_source"] = "depth-sim"
    d["kp_valid"] = d["kp_valid"] & np.isfinite(d["kp_window"]).all(-1)
    d["kp_window"] = np.nan_to_num(d["kp_window"], nan=0.0, posinf=0.0, neginf=0.0)
    return d


def sequence_arrays(shard: dict, idx: np.ndarray | list[int], with_depth: bool = False) -> dict:
    """A batch of sequences from a loaded shard as float32 arrays, time-major inside each item.

    Returns: ``image`` (B, T, 3, 224, 224) in [0, 1]; ``depth`` (B, T, 1, 224, 224) metres clipped at
    :data:`DEPTH_MAX` (if asked); ``prior`` / ``known`` / ``gt`` / ``gt_valid`` (B, T, 1, W, W) (NaN prior
    -> 0 m and not known; NaN truth -> 0 m and not valid); ``carry_idx`` (B, T, W, W) int64; ``keypoints``
    (B, T, N, 3); ``kp_valid`` (B, T, N); ``style`` list of str.
    """
    idx = np.asarray(idx)
    img = np.ascontiguousarray(shard["images"][idx].transpose(0, 1, 4, 2, 3))
    prior = shard["prior_window"][idx].astype(np.float32)
    gt = shard["gt_window"][idx].astype(np.float32)
    out = {
        "image": img.astype(np.float32) / np.float32(255.0),
        "prior": np.nan_to_num(prior, nan=0.0)[:, :, None],
        "known": np.isfinite(prior).astype(np.float32)[:, :, None],
        "gt": np.nan_to_num(gt, nan=0.0)[:, :, None],
        "gt_valid": np.isfinite(gt).astype(np.float32)[:, :, None],
        "carry_idx": shard["carry_idx"][idx].astype(np.int64),
        "keypoints": shard["kp_window"][idx].astype(np.float32),
        "kp_valid": shard["kp_valid"][idx].astype(np.float32),
        "style": [str(s) for s in shard["style"][idx]],
    }
    if with_depth:
        dep = shard["depths"][idx].astype(np.float32)
        dep = np.where(np.isfinite(dep), np.minimum(dep, DEPTH_MAX), DEPTH_MAX)
        out["depth"] = dep[:, :, None]
    return out


def carry_memory(
    prev: np.ndarray, carry_idx: np.ndarray, prior: np.ndarray, known: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Carry ``M^r`` of the previous window into the current one (NumPy twin of
    :func:`pipeline.train.carry_memory`, the same float32 arithmetic).

    prev ``(B, 1, W, W)``; carry_idx int64 ``(B, W, W)`` (flat index into the previous window or -1);
    prior / known ``(B, 1, W, W)``. Returns ``(height_map, known)`` of the current moment.
    """
    B = prev.shape[0]
    idx = carry_idx.reshape(B, -1)
    carried = np.take_along_axis(prev.reshape(B, -1), np.maximum(idx, 0), 1).reshape(prior.shape)
    has = (idx >= 0).astype(prior.dtype).reshape(prior.shape)
    return has * carried + (1.0 - has) * prior, np.maximum(has, known)
