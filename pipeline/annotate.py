"""Offline annotator: add SLAM keypoints to the simulator's dataset shards, through the live code path.

For each shard ``<split>/shard_XXXXX.npz`` it regenerates every sequence's city
(``sim.city.generate(style, city_seed)``; external styles such as an imported GeoTIFF city are first
registered from the dataset's manifest, ``pipeline.dataset.register_from_manifest``), re-renders all ``F``
frames of ``frame_poses`` at the SLAM resolution, runs :class:`services.slam.core.SlamCore` over them
exactly as the node does (one core per sequence, frames in order), and writes the keypoints of each
moment ``t`` (frame ``t*sub + sub - 1``) to the sidecar ``shard_XXXXX.kp.npz``
(:func:`common.shards.write_sidecar`; keys :data:`common.shards.SIDECAR_KEYS`):

``kp_world`` float32 (S, T, N, 3), ``kp_window`` float32 (S, T, N, 3), ``kp_valid`` bool (S, T, N),
``kp_sigma`` float32 (S, T, N), ``kp_track`` int64 (S, T, N); plus ``kp_meta`` (a JSON string: SLAM
image size, tracker config, render check).

The first moment of each sequence is checked against the shard: the regenerated 224x224 render must
match the stored image (mean absolute difference below :data:`RENDER_CHECK_MAX`), otherwise the
shard is skipped with an error (the city or the renderer changed since the dataset was written).

Resumable: existing sidecars are skipped. Run as ``python -m pipeline.annotate DATASET_DIR`` or
``vgf-annotate DATASET_DIR``.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from common.configcli import parse_config
from common.shards import list_shards, load_shard, n_sequences, read_manifest, sidecar_path, write_sidecar
from pipeline.dataset import register_from_manifest
from services.slam.config import TrackerConfig
from services.slam.core import SlamCore
from sim import city as simcity
from sim import render

log = logging.getLogger("vgf.pipeline.annotate")

DEFAULT_SLAM_SIZE = (224, 224)
"""SLAM image size of the annotation: the mapper's own image, which every live frame carries (the node's
default ``use_slam_image=False`` matches). 640x480 gives about 2.5x smaller keypoint errors
(``bench/slam.py``) but costs 5x the rendering here; pass ``--size 640 480`` together with a node run
with ``--use-slam-image`` and frames that carry a 640x480 ``slam_image``."""
RENDER_CHECK_MAX = 3.0
"""Largest mean absolute RGB difference (0-255) between the stored and the regenerated image."""
SPLITS = ("val", "test", "train")
"""Default annotation order of the splits (:data:`common.shards.SPLITS`): the small ones first."""
DEFAULT_PREROLL = 16
"""Frames flown before each sequence starts (8 m at 5 m/s and 10 Hz)."""


def hfov_from_intrinsics(intrinsics: np.ndarray, width: int) -> float:
    """Horizontal field of view (degrees) of ``(fx, fy, cx, cy)`` on an image ``width`` pixels wide."""
    return float(np.degrees(2.0 * np.arctan((width / 2.0) / float(intrinsics[0]))))


class _CityCache:
    def __init__(self, city_kwargs: dict) -> None:
        self.kwargs = city_kwargs
        self.key = None
        self.city = None

    def get(self, style: str, seed: int):
        if self.key != (style, seed):
            self.city = simcity.generate(style, int(seed), **self.kwargs)
            self.key = (style, seed)
        return self.city


def preroll_poses(frame_poses: np.ndarray, n: int) -> np.ndarray:
    """``n`` poses before the first frame: the first frame's orientation, positions stepped back by the
    first frame-to-frame displacement. float64 ``(n, 4, 4)``, oldest first."""
    step = frame_poses[1, :3, 3] - frame_poses[0, :3, 3] if len(frame_poses) > 1 else np.zeros(3)
    out = np.repeat(frame_poses[:1].astype(np.float64), n, axis=0)
    out[:, :3, 3] -= np.arange(n, 0, -1)[:, None] * step[None, :]
    return out


def annotate_sequence(
    city,
    frame_poses: np.ndarray,
    drone_pose: np.ndarray,
    hfov_deg: float,
    T: int,
    config: TrackerConfig,
    size=DEFAULT_SLAM_SIZE,
    preroll: int = DEFAULT_PREROLL,
) -> dict[str, np.ndarray]:
    """Keypoints at the ``T`` moments of one sequence.

    Args:
        city: the sequence's :class:`sim.city.City`.
        frame_poses: float ``(F, 4, 4)`` camera poses of the flight at the SLAM rate.
        drone_pose: float ``(T, 3)`` drone ``(x, y, yaw)`` at each moment (places the window).
        hfov_deg: horizontal field of view of the camera.
        T: moments; ``sub = F // T`` and moment ``t`` is frame ``t*sub + sub - 1``.
        size: SLAM image ``(width, height)``.
        preroll: frames flown before the sequence (extrapolated backwards, :func:`preroll_poses`), so
            that moment 0 sees a map built over a few seconds, like a node that has been running.

    Returns:
        dict of ``kp_*`` arrays with a leading ``T`` axis.
    """
    F = frame_poses.shape[0]
    sub = F // T
    if sub < 1 or sub * T != F:
        raise ValueError(f"frame_poses has {F} frames, not a multiple of T={T}")
    w, h = size
    intr = render.camera_intrinsics(w, h, hfov_deg)
    core = SlamCore(config)
    N = config.n_keypoints
    out = {
        "kp_world": np.zeros((T, N, 3), np.float32),
        "kp_window": np.zeros((T, N, 3), np.float32),
        "kp_valid": np.zeros((T, N), bool),
        "kp_sigma": np.full((T, N), np.inf, np.float32),
        "kp_track": np.full((T, N), -1, np.int64),
    }
    moments = {t * sub + sub - 1: t for t in range(T)}
    for pose in preroll_poses(frame_poses, preroll) if preroll > 0 else ():
        core.process(render.render(city, pose, intr, w, h)[0], intr, pose)
    for f in range(F):
        rgb, _ = render.render(city, frame_poses[f], intr, w, h)
        t = moments.get(f)
        dp = tuple(float(v) for v in drone_pose[t]) if t is not None else None
        kps = core.process(rgb, intr, frame_poses[f].astype(np.float64), dp)
        if t is not None:
            out["kp_world"][t] = kps.world
            out["kp_window"][t] = kps.window
            out["kp_valid"][t] = kps.valid
            out["kp_sigma"][t] = kps.sigma
            out["kp_track"][t] = kps.track
    return out


def annotate_shard(
    shard: Path,
    config: TrackerConfig,
    size=DEFAULT_SLAM_SIZE,
    city_kwargs: dict | None = None,
    progress=None,
    preroll: int = DEFAULT_PREROLL,
) -> dict:
    """Write the sidecar of one shard (checked, atomically). Returns a summary dict."""
    shard = Path(shard)
    register_from_manifest(str(shard.parent.parent))  # external styles (GeoTIFF cities), if any
    t0 = time.perf_counter()
    data = load_shard(shard, ("images", "intrinsics", "frame_poses", "drone_pose", "style", "city_seed"))
    S, T = data["images"].shape[:2]
    intr224 = data["intrinsics"]
    cache = _CityCache(city_kwargs or {})
    N = config.n_keypoints
    res = {
        "kp_world": np.zeros((S, T, N, 3), np.float32),
        "kp_window": np.zeros((S, T, N, 3), np.float32),
        "kp_valid": np.zeros((S, T, N), bool),
        "kp_sigma": np.full((S, T, N), np.inf, np.float32),
        "kp_track": np.full((S, T, N), -1, np.int64),
    }
    checks = []
    frame_poses = data["frame_poses"]
    F = frame_poses.shape[1]
    sub = F // T
    for s in range(S):
        city = cache.get(str(data["style"][s]), int(data["city_seed"][s]))
        # Render check: the regenerated city must give the stored image at moment 0.
        img_h, img_w = data["images"].shape[2:4]
        rgb, _ = render.render(city, frame_poses[s, sub - 1].astype(np.float64), intr224[s, 0], img_w, img_h)
        diff = float(np.abs(rgb.astype(np.float32) - data["images"][s, 0].astype(np.float32)).mean())
        checks.append(diff)
        if diff > RENDER_CHECK_MAX:
            raise RuntimeError(
                f"{shard.name} sequence {s}: regenerated render differs from the stored image "
                f"(mean |diff| {diff:.1f} > {RENDER_CHECK_MAX}); city parameters or renderer changed"
            )
        hfov = hfov_from_intrinsics(intr224[s, 0], img_w)
        seq = annotate_sequence(
            city, frame_poses[s].astype(np.float64), data["drone_pose"][s], hfov, T, config, size, preroll
        )
        for k, v in seq.items():
            res[k][s] = v
        if progress is not None:
            progress(1)
    meta = {
        "slam_size": list(size),
        "preroll": preroll,
        "tracker": config.to_dict(),
        "render_check_max_diff": max(checks),
        "seconds": time.perf_counter() - t0,
    }
    res["kp_meta"] = np.array(json.dumps(meta, default=str))
    write_sidecar(shard, res, compress=True, dims={"S": S, "T": T})
    valid = res["kp_valid"]
    return {
        "shard": str(shard),
        "sequences": S,
        "seconds": meta["seconds"],
        "mean_valid": float(valid.sum(axis=-1).mean()),
        "render_diff": max(checks),
    }


def _worker(args):
    shard, cfg_dict, size, city_kwargs, preroll = args
    cv2.setNumThreads(1)
    return annotate_shard(Path(shard), TrackerConfig(**cfg_dict), tuple(size), city_kwargs, preroll=preroll)


def find_shards(dataset: Path, splits=SPLITS, max_shards: dict[str, int] | None = None) -> list[Path]:
    """The shards of ``splits`` in that order (:func:`common.shards.list_shards`), capped per split."""
    found = []
    for split in splits:
        files = list_shards(dataset, split)
        if max_shards and split in max_shards:
            files = files[: max_shards[split]]
        found += files
    return found


def _city_kwargs(dataset: Path) -> dict:
    """City generation parameters recorded in the manifest (size, render resolution), if any."""
    m = read_manifest(dataset)
    kw = {}
    for src in (m, m.get("config") or {}, m.get("city") or {}):
        for key in ("size_m", "render_res"):
            if isinstance(src, dict) and src.get(key) is not None:
                kw[key] = float(src[key])
    return kw


@dataclass
class AnnotateConfig:
    """``vgf-annotate``: SLAM keypoint sidecars for a dataset's shards (the live SLAM core)."""

    dataset: str = field(metadata={"positional": True})
    """Dataset folder with manifest.json and train/ val/ test/."""
    splits: list[str] = field(default_factory=lambda: list(SPLITS))
    """Splits to annotate, in order (``--splits val test``; commas also separate)."""
    size: tuple[int, int] = DEFAULT_SLAM_SIZE
    """SLAM image width and height (``--size 640 480``)."""
    max_shards: list[str] = field(default_factory=list)
    """Caps per split, ``SPLIT=N`` (``--max-shards train=4``; default: all shards)."""
    workers: int = 1
    """Worker processes."""
    preroll: int = DEFAULT_PREROLL
    """Frames flown before each sequence."""
    overwrite: bool = False
    """Redo shards that already have a sidecar."""
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    """The SLAM core's settings (the live node's ``TrackerConfig``)."""

    def __post_init__(self) -> None:
        self.splits = [x for s in self.splits for x in s.split(",") if x]
        self.max_shards = [x for s in self.max_shards for x in s.split(",") if x]
        bad = [kv for kv in self.max_shards if not kv.partition("=")[2].isdigit()]
        if bad:
            raise ValueError(f"max_shards wants SPLIT=N, got {bad}")
        if len(self.size) != 2 or min(self.size) < 16:
            raise ValueError(f"size wants WIDTH HEIGHT (>= 16), got {self.size}")
        if self.workers < 1 or self.preroll < 0:
            raise ValueError("workers must be >= 1 and preroll >= 0")

    @property
    def caps(self) -> dict[str, int]:
        return {k: int(v) for k, _, v in (kv.partition("=") for kv in self.max_shards)}


def main(argv: list[str] | None = None) -> int:
    args = parse_config(AnnotateConfig, argv, prog="vgf-annotate", description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    w, h = args.size
    cfg = args.tracker
    shards = find_shards(Path(args.dataset), tuple(args.splits), args.caps)
    todo = [s for s in shards if args.overwrite or not sidecar_path(s).exists()]
    log.info(
        "%d shards, %d to annotate at %dx%d (%d skipped: sidecar exists)",
        len(shards),
        len(todo),
        w,
        h,
        len(shards) - len(todo),
    )
    city_kwargs = _city_kwargs(Path(args.dataset))
    t0 = time.perf_counter()
    failed = 0
    if args.workers <= 1:
        cv2.setNumThreads(1)
        n_seq = sum(n_sequences(s) for s in todo)
        with tqdm(total=n_seq, unit="seq", desc="annotate") as bar:
            for s in todo:
                try:
                    r = annotate_shard(s, cfg, (w, h), city_kwargs, progress=bar.update, preroll=args.preroll)
                    log.info(
                        "%s: %d sequences in %.1f s, %.1f keypoints per moment",
                        s.name,
                        r["sequences"],
                        r["seconds"],
                        r["mean_valid"],
                    )
                except Exception as e:  # one bad shard must not stop the run
                    failed += 1
                    log.error("%s: %s", s, e)
    else:
        with (
            ProcessPoolExecutor(args.workers) as ex,
            tqdm(total=len(todo), unit="shard", desc="annotate") as bar,
        ):
            futs = {
                ex.submit(_worker, (str(s), cfg.to_dict(), (w, h), city_kwargs, args.preroll)): s
                for s in todo
            }
            for fut in as_completed(futs):
                try:
                    r = fut.result()
                    log.info(
                        "%s: %d sequences in %.1f s", Path(r["shard"]).name, r["sequences"], r["seconds"]
                    )
                except Exception as e:
                    failed += 1
                    log.error("%s: %s", futs[fut], e)
                bar.update(1)
    log.info("done: %d shards in %.1f s, %d failed", len(todo) - failed, time.perf_counter() - t0, failed)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
