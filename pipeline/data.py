"""Dataset shards for VGF-Net training and evaluation (the format: :mod:`common.shards`).

* :func:`load_shard` reads one ``shard_XXXXX.npz`` (checked by :func:`common.shards.load_shard`) and its
  keypoints: the SLAM sidecar
  ``shard_XXXXX.kp.npz`` when it exists (``kp_source = "slam"``), otherwise keypoints simulated from
  the stored depth images (``kp_source = "depth-sim"``, :func:`depth_sim_keypoints`), never mixed up:
  the source is stored with every shard and written into training and evaluation logs.
* :class:`ShardDataset` is a torch ``Dataset`` of sequences (one item = ``T`` moments).
* :func:`iterate_batches` yields batches shard by shard (one shard in memory at a time), which is
  what training and evaluation use; with ``rank/world`` it splits shards between DDP processes.
* :func:`write_synthetic_dataset` writes a tiny fake dataset of the same format (random boxes, fake
  images) for tests and smoke runs, through :func:`common.shards.write_shard`; it needs no simulator.
* :func:`load_shard` and :data:`KP_SOURCES` are :mod:`pipeline.shardinputs`' (the torch-free reader the
  evaluator uses), :func:`list_shards` :mod:`common.shards`', re-exported here for the trainer.

Windows of NaN prior become ``height_map = 0, known = 0``; NaN ground truth is masked in the loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from common import shards
from common.shards import list_shards as list_shards  # re-exported (the trainer)
from common.window import WindowSpec, carry_index, cut_window

# re-exported: the torch-free shard reader (vgf-eval evaluates ONNX models without torch)
from pipeline.shardinputs import KP_SOURCES as KP_SOURCES
from pipeline.shardinputs import load_shard as load_shard
from pipeline.shardinputs import sequence_arrays


def sequence_tensors(shard: dict, idx: np.ndarray | list[int], with_depth: bool = False) -> dict:
    """:func:`pipeline.shardinputs.sequence_arrays` as torch tensors (``style`` stays a list of str)."""
    arrays = sequence_arrays(shard, idx, with_depth)
    return {k: v if k == "style" else torch.from_numpy(v) for k, v in arrays.items()}


class ShardDataset(Dataset):
    """Sequences of all shards of a split; keeps the most recently used shard in memory.

    Random access across shards reloads shards; iterate with :func:`iterate_batches` for speed.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        n_keypoints: int = 50,
        keypoints: str = "auto",
        with_depth: bool = False,
        seed: int = 0,
    ) -> None:
        self.paths = list_shards(root, split)
        if not self.paths:
            raise FileNotFoundError(f"no shards in {Path(root) / split}")
        self.n_keypoints, self.keypoints, self.with_depth, self.seed = (
            n_keypoints,
            keypoints,
            with_depth,
            seed,
        )
        self.index: list[tuple[int, int]] = []
        for si, p in enumerate(self.paths):
            self.index += [(si, j) for j in range(shards.n_sequences(p))]
        self._cache: tuple[int, dict] | None = None

    def shard(self, si: int) -> dict:
        if self._cache is None or self._cache[0] != si:
            self._cache = (si, load_shard(self.paths[si], self.n_keypoints, self.keypoints, seed=self.seed))
        return self._cache[1]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        si, j = self.index[i]
        t = sequence_tensors(self.shard(si), [j], self.with_depth)
        out = {k: v[0] for k, v in t.items() if k != "style"}
        out["style"] = t["style"][0]
        return out


@dataclass
class BatchIterConfig:
    batch_size: int = 4
    shuffle: bool = True
    seed: int = 0
    rank: int = 0
    world: int = 1
    max_sequences: int = 0
    """0 = all."""


def iterate_batches(
    paths: list[Path],
    cfg: BatchIterConfig,
    epoch: int = 0,
    n_keypoints: int = 50,
    keypoints: str = "auto",
    with_depth: bool = False,
    cache: dict | None = None,
):
    """Yield batches (dicts of :func:`sequence_tensors`) shard by shard.

    Shards are shuffled per epoch (``seed + epoch``) and dealt to DDP ranks round-robin; with
    ``cache`` (a dict) loaded shards are kept in it across epochs (small datasets).
    Also yields ``kp_source`` in every batch.
    """
    rng = np.random.default_rng(cfg.seed + 1000 * epoch)
    order = list(range(len(paths)))
    if cfg.shuffle:
        rng.shuffle(order)
    mine = order[cfg.rank :: cfg.world] if cfg.world > 1 else order
    if cfg.world > 1 and not mine:
        mine = order[:1]
    done = 0
    for si in mine:
        p = paths[si]
        if cache is not None and str(p) in cache:
            shard = cache[str(p)]
        else:
            shard = load_shard(p, n_keypoints, keypoints, seed=cfg.seed)
            if cache is not None:
                # keep only what batches need (depth images are large)
                drop = {"frame_poses", "world_T_camera", "intrinsics"} | (set() if with_depth else {"depths"})
                shard = {k: v for k, v in shard.items() if k not in drop}
                cache[str(p)] = shard
        n = shard["gt_window"].shape[0]
        seq = rng.permutation(n) if cfg.shuffle else np.arange(n)
        for b in range(0, n, cfg.batch_size):
            idx = seq[b : b + cfg.batch_size]
            if cfg.max_sequences and done >= cfg.max_sequences:
                return
            batch = sequence_tensors(shard, idx, with_depth)
            batch["kp_source"] = shard["kp_source"]
            done += len(idx)
            yield batch


# ---------------------------------------------------------------------------------------------
# Synthetic shards (tests and smoke runs; no simulator needed)


def _synthetic_city(rng: np.random.Generator, size: int, n_boxes: int) -> np.ndarray:
    h = np.zeros((size, size), np.float32)
    for _ in range(n_boxes):
        r, c = rng.integers(0, size - 4, 2)
        hh, ww = rng.integers(2, 6, 2)
        h[r : r + hh, c : c + ww] = rng.uniform(6.0, 40.0)
    return h


def _disturb_boxes(h: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    out = h.copy()
    size = h.shape[0]
    for _ in range(n):
        r, c = rng.integers(0, size - 6, 2)
        hh, ww = rng.integers(2, 6, 2)
        kind = rng.integers(3)
        if kind == 0:
            out[r : r + hh, c : c + ww] = 0.0  # deletion
        elif kind == 1:
            out[r : r + hh, c : c + ww] = rng.uniform(6.0, 40.0)  # creation
        else:
            out[r : r + hh, c : c + ww] = np.maximum(out[r : r + hh, c : c + ww] - 10.0, 0.0)
    return out


def write_synthetic_shard(
    path: str | Path,
    n_seq: int = 4,
    T: int = 8,
    window: int = 20,
    N: int = 50,
    seed: int = 0,
    style: str = "synthetic",
    with_sidecar: bool = True,
    image_size: int = 224,
) -> None:
    """Write a fake shard (:mod:`common.shards`, stored uncompressed, without the simulator's optional
    keys): random box cities, images that show the true window.

    The image is the true window's heights drawn as grey levels (upscaled) plus noise, so the visual
    branch has something to learn; depth is a flat-ground depth from a camera 20 m up pitched 30 deg
    down. The sidecar holds noisy keypoints on the true surface (if ``with_sidecar``).
    """
    rng = np.random.default_rng(seed)
    spec = WindowSpec(size=window, cell=2.0)
    res, G = 2.0, 96
    imgs = np.zeros((n_seq, T, image_size, image_size, 3), np.uint8)
    depths = np.zeros((n_seq, T, image_size, image_size), np.float16)
    wTc = np.zeros((n_seq, T, 4, 4), np.float32)
    K = np.tile(
        np.array([image_size / 2, image_size / 2, image_size / 2, image_size / 2], np.float32), (n_seq, T, 1)
    )
    pose = np.zeros((n_seq, T, 3), np.float32)
    gt = np.zeros((n_seq, T, window, window), np.float32)
    prior = np.zeros_like(gt)
    carry = np.full((n_seq, T, window, window), -1, np.int32)
    kp = np.zeros((n_seq, T, N, 3), np.float32)
    kpv = np.zeros((n_seq, T, N), bool)
    ys, xs = np.mgrid[0:image_size, 0:image_size].astype(np.float64)
    pitch = np.deg2rad(30.0)
    for s in range(n_seq):
        city = _synthetic_city(rng, G, 60)
        dist = _disturb_boxes(city, rng, 60)
        dist[rng.random(dist.shape) < 0.02] = np.nan
        x, y, yaw = 40.0 + rng.uniform(0, 20), 40.0 + rng.uniform(0, 20), rng.uniform(0, 2 * np.pi)
        for t in range(T):
            pose[s, t] = (x, y, yaw)
            gt[s, t] = cut_window(city, (0.0, 0.0), res, (x, y), yaw, spec, fill=0.0)
            prior[s, t] = cut_window(dist, (0.0, 0.0), res, (x, y), yaw, spec)
            if t > 0:
                px, py, pyaw = pose[s, t - 1]
                carry[s, t] = carry_index((px, py), pyaw, (x, y), yaw, spec)
            g = np.kron(gt[s, t][::-1], np.ones((image_size // window + 1,) * 2))[:image_size, :image_size]
            grey = np.clip(g / 40.0 * 200 + 30 + rng.normal(0, 8, g.shape), 0, 255)
            imgs[s, t] = grey[..., None].astype(np.uint8)
            # camera: forward = heading, pitched down; OpenCV axes (x right, y down, z forward)
            fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
            up = np.array([0.0, 0.0, 1.0])
            zc = np.cos(pitch) * fwd - np.sin(pitch) * up
            yc = -(np.sin(pitch) * fwd + np.cos(pitch) * up)
            R = np.stack([right, yc, zc], axis=1)
            wTc[s, t, :3, :3] = R
            wTc[s, t, :3, 3] = (x, y, 20.0)
            wTc[s, t, 3, 3] = 1.0
            f = image_size / 2
            ray = np.stack([(xs - f) / f, (ys - f) / f, np.ones_like(xs)], -1) @ R.T
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = np.where(ray[..., 2] < -1e-6, -20.0 / ray[..., 2], np.inf)
            depths[s, t] = np.minimum(lam, 6e4).astype(np.float16)
            m = rng.integers(N // 2, N + 1)
            uv = rng.uniform(0, window, (m, 2))
            cells = np.clip(np.floor(uv).astype(int), 0, window - 1)
            h = gt[s, t][cells[:, 1], cells[:, 0]] + rng.normal(0, 0.5, m)
            kp[s, t, :m] = np.concatenate([uv + rng.normal(0, 0.2, (m, 2)), h[:, None]], 1)
            kpv[s, t, :m] = True
            x, y = x + 4.0 * np.cos(yaw), y + 4.0 * np.sin(yaw)
            yaw += rng.uniform(-0.2, 0.2)
    # the key order is this writer's own (kept: the same seed gives the same bytes)
    arrays = {
        "images": imgs,
        "depths": depths,
        "world_T_camera": wTc,
        "intrinsics": K,
        "drone_pose": pose,
        "gt_window": gt,
        "prior_window": prior,
        "carry_idx": carry,
        "frame_poses": np.repeat(wTc, 2, axis=1),
        "style": np.array([style] * n_seq),
        "city_seed": np.arange(n_seq, dtype=np.int64) + seed,
        "disturb_share": np.full(n_seq, 0.3, np.float32),
        "disturb_seed": np.arange(n_seq, dtype=np.int64),
    }
    shards.write_shard(path, arrays, compress=False)
    if with_sidecar:
        side = {
            "kp_world": np.zeros_like(kp),
            "kp_window": kp,
            "kp_valid": kpv,
            "kp_sigma": np.full(kpv.shape, 0.5, np.float32),
            "kp_track": np.zeros(kpv.shape, np.int64),
        }
        shards.write_sidecar(path, side, compress=False, dims={"S": n_seq, "T": T})


def write_synthetic_dataset(
    root: str | Path,
    n_shards: dict | None = None,
    n_seq: int = 4,
    T: int = 8,
    seed: int = 0,
    with_sidecar: bool = True,
) -> Path:
    """A fake dataset folder (manifest + train/val/test shards) for tests and smoke runs."""
    root = Path(root)
    n_shards = n_shards or {"train": 2, "val": 1, "test": 1}
    styles = {"train": "synth_a", "val": "synth_b", "test": "synth_c"}
    for i, (split, n) in enumerate(n_shards.items()):
        for j in range(n):
            write_synthetic_shard(
                root / split / f"shard_{j:05d}.npz",
                n_seq=n_seq,
                T=T,
                seed=seed * 100 + i * 10 + j,
                style=styles.get(split, split),
                with_sidecar=with_sidecar,
            )
    shards.write_manifest(root, {"synthetic": True, "T": T, "window": {"size": 20, "cell": 2.0}}, indent=None)
    return root
