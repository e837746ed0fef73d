"""Geometry of the visual-geometric (VG) representation: directional distances and propagation maps.

All functions work in window coordinates (docs/CONTRACTS.md): ``u`` the continuous column, ``v``
the continuous row, both in cells; window cell ``(i, j)`` spans ``u in [j, j+1)``, ``v in [i, i+1)``
and has its centre at ``(j + 0.5, i + 0.5)``. Direction ``k`` of ``K`` points along the angle
``theta_k = 2 pi k / K`` measured from the ``+u`` axis towards ``+v``.

The paper (VGF-Net, Sec. "Visual-Geometric Representation") defines ``d_{i,k}`` as the distance from
keypoint ``i`` along direction ``k`` to the first location whose height in ``M^c`` is larger than
the ground. :func:`ray_distances` is a differentiable version of it: the map is sampled along each ray
with bilinear interpolation, each sample gets a soft occupancy ``sigmoid((h - tau) / temp)`` and the
result is the expected first-hit distance, so gradients reach both the map and the keypoint positions.
:func:`ray_distances_bruteforce` is the hard NumPy reference it is tested against.

Only ONNX-exportable ops are used (``grid_sample``, ``cumsum``, ``softplus``, elementwise math).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F


def direction_vectors(n_directions: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Unit vectors of the ``K`` directions: ``(K, 2)`` as ``(du, dv)``."""
    theta = torch.arange(n_directions, dtype=torch.float64) * (2.0 * math.pi / n_directions)
    return torch.stack([torch.cos(theta), torch.sin(theta)], dim=1).to(dtype)


def uv_to_grid(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Window ``(u, v)`` in cells to ``grid_sample`` coordinates (``align_corners=False``)."""
    x = uv[..., 0] * (2.0 / width) - 1.0
    y = uv[..., 1] * (2.0 / height) - 1.0
    return torch.stack([x, y], dim=-1)


def sample_map(feat: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of ``feat`` ``(B, C, H, W)`` at points ``uv`` ``(B, N, 2)``: ``(B, N, C)``.

    Points outside the window read zeros.
    """
    B, C, H, W = feat.shape
    grid = uv_to_grid(uv, H, W).unsqueeze(2)  # (B, N, 1, 2)
    out = F.grid_sample(feat, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.squeeze(3).transpose(1, 2)


def ray_steps(step: float, max_dist: float) -> torch.Tensor:
    """Sample distances along a ray: ``0, step, 2 step, ..., <= max_dist`` (cells), float32 ``(S,)``."""
    n = int(math.floor(max_dist / step + 1e-9)) + 1
    return torch.arange(n, dtype=torch.float32) * step


def ray_distances(
    height: torch.Tensor,
    uv: torch.Tensor,
    n_directions: int,
    tau: float,
    temp: float,
    step: float,
    max_dist: float,
) -> torch.Tensor:
    """Soft distance from each point to the first cell higher than ``tau`` along each direction.

    Args:
        height: float32 ``(B, 1, H, W)`` metres (the renewed map ``M^c``).
        uv: float32 ``(B, N, 2)`` window coordinates of the keypoints (cells).
        n_directions: ``K``.
        tau: height threshold (metres) above which a cell counts as an object.
        temp: temperature (metres) of the soft occupancy ``sigmoid((h - tau) / temp)``.
        step: spacing of the samples along a ray (cells).
        max_dist: ray length (cells); a ray that hits nothing returns ``max_dist``.

    Returns:
        float32 ``(B, N, K)``: expected first-hit distance in cells,
        ``sum_s s * o_s * prod_{s' < s} (1 - o_s') + max_dist * prod_s (1 - o_s)``.
        Outside the window the map reads 0 (no object).
    """
    if not torch.jit.is_tracing():
        if height.dim() != 4 or height.shape[1] != 1:
            raise ValueError(f"height must be (B, 1, H, W), got {tuple(height.shape)}")
        if uv.dim() != 3 or uv.shape[-1] != 2:
            raise ValueError(f"uv must be (B, N, 2), got {tuple(uv.shape)}")
    B, _, H, W = height.shape
    N = uv.shape[1]
    dirs = direction_vectors(n_directions, uv.dtype).to(uv.device)  # (K, 2)
    s = ray_steps(step, max_dist).to(uv.device, uv.dtype)  # (S,)
    S = s.shape[0]
    pts = uv[:, :, None, None, :] + dirs[None, None, :, None, :] * s[None, None, None, :, None]
    grid = uv_to_grid(pts.reshape(B, N * n_directions, S, 2), H, W)
    h = F.grid_sample(height, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    z = (h.reshape(B, N, n_directions, S) - tau) / temp
    occ = torch.sigmoid(z)
    log_free = torch.log(torch.clamp(1.0 - occ, min=1e-6))  # log(1 - occ); a sure hit stays a hit
    csum = torch.cumsum(log_free, dim=-1)
    free_before = torch.exp(csum - log_free)  # exclusive cumulative product of (1 - occ)
    hit = occ * free_before
    survive = torch.exp(csum[..., -1])
    return (hit * s).sum(-1) + survive * max_dist


def _bilinear_np(height: np.ndarray, u: float, v: float) -> float:
    """Bilinear read of ``height`` ``(H, W)`` at window ``(u, v)`` like ``grid_sample`` with zero padding."""
    H, W = height.shape
    x, y = u - 0.5, v - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0
    total = 0.0
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            r, c = y0 + dy, x0 + dx
            if 0 <= r < H and 0 <= c < W:
                total += wy * wx * float(height[r, c])
    return total


def ray_distances_bruteforce(
    height: np.ndarray, uv: np.ndarray, n_directions: int, tau: float, step: float, max_dist: float
) -> np.ndarray:
    """Hard reference of :func:`ray_distances`: march each ray, stop at the first sample with ``h > tau``.

    Args:
        height: ``(H, W)`` metres. uv: ``(N, 2)`` cells. Returns float64 ``(N, K)`` cells.
    """
    out = np.full((uv.shape[0], n_directions), max_dist, dtype=np.float64)
    n_steps = int(np.floor(max_dist / step + 1e-9)) + 1
    for i, (u, v) in enumerate(np.asarray(uv, dtype=np.float64)):
        for k in range(n_directions):
            th = 2.0 * np.pi * k / n_directions
            du, dv = np.cos(th), np.sin(th)
            for n in range(n_steps):
                s = n * step
                if _bilinear_np(height, u + s * du, v + s * dv) > tau:
                    out[i, k] = s
                    break
    return out


def direction_weights(dist: torch.Tensor, scale: float) -> torch.Tensor:
    """Paper's ``W_{i,k} = sum_k' exp(-|d_{i,k} - d_{i,k'}|)``, divided by ``K`` so it lies in (0, 1].

    ``dist`` ``(B, N, K)`` cells; ``scale`` (cells) divides the distance difference.
    """
    diff = (dist.unsqueeze(-1) - dist.unsqueeze(-2)).abs() / scale
    return torch.exp(-diff).mean(-1)


def cell_centers(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Window ``(u, v)`` of every cell centre: ``(H, W, 2)``."""
    v = torch.arange(height, dtype=dtype, device=device) + 0.5
    u = torch.arange(width, dtype=dtype, device=device) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def propagation_maps(
    uv: torch.Tensor,
    dist: torch.Tensor,
    height: int,
    width: int,
    kappa: float,
    margin: float,
    sharpness: float,
    core: float,
) -> torch.Tensor:
    """Where each keypoint's direction-``k`` information goes: ``(B, N, K, H, W)`` in [0, 1].

    ``a = exp(kappa (cos_k - 1)) * sigmoid((d_k + margin - r) / sharpness)``: a cone around direction
    ``k`` (von Mises profile) reaching up to the hit distance ``d_k`` plus ``margin`` cells. ``cos_k =
    (delta . e_k + core) / sqrt(r^2 + core^2)`` is the cosine to the direction, made isotropic within
    about ``core`` cells of the keypoint (where the direction is undefined; ``cos_k = 1`` at ``r = 0``).
    Differentiable in ``uv`` and ``dist``. See :func:`propagation_maps_knp` for the model's layout.
    """
    B, N, K = dist.shape
    a = propagation_maps_knp(uv, dist, height, width, kappa, margin, sharpness, core)
    return a.reshape(B, K, N, height, width).transpose(1, 2)


def propagation_maps_knp(
    uv: torch.Tensor,
    dist: torch.Tensor,
    height: int,
    width: int,
    kappa: float,
    margin: float,
    sharpness: float,
    core: float,
) -> torch.Tensor:
    """:func:`propagation_maps` in the layout ``(B, K, N, H * W)`` (no transposes in the model)."""
    B, N, K = dist.shape
    c = cell_centers(height, width, uv.device, uv.dtype).reshape(1, 1, -1, 2)  # (1, 1, P, 2)
    delta = c - uv[:, :, None, :]  # (B, N, P, 2)
    r2 = (delta * delta).sum(-1)  # (B, N, P)
    r = torch.sqrt(r2 + 1e-6)
    inv = torch.rsqrt(r2 + core * core)
    dirs = direction_vectors(K, uv.dtype).to(uv.device) * kappa  # (K, 2)
    dot = torch.matmul(delta * inv[..., None], dirs.t()).permute(0, 3, 1, 2)  # kappa delta.e_k / norm
    bias = (kappa * (core * inv - 1.0))[:, None]  # (B, 1, N, P)
    reach = ((dist.transpose(1, 2) + margin) * (1.0 / sharpness))[..., None]  # (B, K, N, 1)
    return torch.exp(dot + bias) * torch.sigmoid(reach - (r * (1.0 / sharpness))[:, None])
