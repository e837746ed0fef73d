"""Training / validation / test shards of simulated flights (the format: :mod:`common.shards`).

A dataset folder holds ``manifest.json`` and ``train/``, ``val/``, ``test/`` with ``shard_00000.npz``, ...
Every file is written through :mod:`common.shards` (:func:`common.shards.write_shard`,
:func:`common.shards.write_manifest`), which checks keys, dtypes and shapes.

Each shard is one procedural city (its style cycles through the split's styles, its seed is derived
from the dataset seed, the split and the shard index) and ``S`` sequences flown in it. A sequence is
a flight of ``T * sub`` frames; at each of its ``T`` moments (frame ``t * sub + sub - 1``) the shard
stores the rendered image and depth, the poses, and the true and prior windows ahead of the drone.
The prior is the city's true navigation map after :func:`sim.disturb.disturb` with the sequence's
target share (fixed, or drawn uniformly from a range).

Writing is resumable: a shard is written to a temporary file and renamed, and shards already present
are skipped. Everything needed to regenerate a sequence is stored: ``style``, ``city_seed``,
``flight_seed``, ``disturb_seed`` and ``disturb_target``.

External styles (the user's cities: any file :func:`common.cityio.load_city` reads, ``vgf-sim dataset
--city NAME=PATH`` with ``--city-load.*``, ``--geotiff NAME=PATH``, or ``DatasetConfig.external``) are
recorded in the manifest (``external_styles``: name -> kind (las, cityjson, citygml, raster), path, path
relative to the dataset, sha256, import options, and the imported city's ``map_res``, shape, CRS,
sources and notes); the manifest's ``map_res`` is the cities' own when every sequence is flown over
them (one resolution), else the procedural 2 m. A consumer that regenerates cities calls
:func:`register_from_manifest` first.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import zlib
from dataclasses import asdict, dataclass, field

import numpy as np
from tqdm import tqdm

from common import shards
from common.shards import FORMAT_VERSION, MANIFEST_FORMAT, SPLITS
from common.shards import load_shard as load_shard  # re-exported: all arrays of a shard, checked
from common.window import WindowSpec, carry_index, cut_window_any
from pipeline.cities import CityLoad, describe, parse_city
from pipeline.missions import mission_flight
from sim import city as C
from sim.disturb import SCALES, WRONG_TOL_M, disturb_city
from sim.flight import SUB, sequence
from sim.render import camera_intrinsics, render


@dataclass
class DatasetConfig:
    """What ``vgf-sim dataset`` writes."""

    out: str
    """Output folder."""
    train_seqs: int = 300
    val_seqs: int = 60
    test_seqs: int = 90
    T: int = 8
    """Moments per sequence."""
    sub: int = SUB
    """Frames per moment (the SLAM rate is ``fps``; a moment is every ``sub`` frames)."""
    seqs_per_shard: int = 10
    train_disturb: tuple[float, float] = (0.1, 0.6)
    """Target share of wrong prior cells for training: ``lo hi`` drawn uniformly (one value: fixed)."""
    val_disturb: tuple[float, float] = (0.3, 0.3)
    """The same for validation."""
    test_disturb: tuple[float, float] = (0.3, 0.3)
    """The same for the test split."""
    disturb: tuple[float, ...] = ()
    """The share for every split (one value, or ``lo hi``); empty = the per-split shares above."""
    disturb_scale: str = "paper"
    """How added and raised buildings are sized: ``paper`` (10-60 m) or ``city`` (from the city's own
    buildings; sim.disturb)."""
    width: int = 224
    height: int = 224
    hfov_deg: float = 90.0
    window_size: int = 20
    window_cell: float = 2.0
    seed: int = 0
    size_m: float | None = None
    """City side in metres (default: the style's default, 1024 m outdoors)."""
    train_styles: tuple[str, ...] = C.TRAIN_STYLES
    val_styles: tuple[str, ...] = C.VAL_STYLES
    test_styles: tuple[str, ...] = C.TEST_STYLES
    mission_share: float = 0.0
    """Share of training sequences flown as missions (:mod:`pipeline.missions`: the path planned on the
    sequence's prior, up to an obstacle the prior lacks) instead of street flights; val and test
    sequences are always street flights."""
    workers: int = 2
    """Worker processes (1: in-process)."""
    progress: bool = True
    """Show a progress bar."""
    extra: dict = field(default_factory=dict)
    """Free metadata stored in the manifest (config files only)."""
    external: dict = field(default_factory=dict)
    """External styles: name -> city file path (or ``{"path", "sha256", "options"}``, options as
    :func:`sim.city.register_external` takes them), registered so that the split styles may name them
    (config files only; on the command line ``--city``)."""
    city: list[str] = field(default_factory=list)
    """``NAME=PATH``: your own city as the external style NAME (repeatable): a LAS/LAZ point cloud, a
    CityJSON or CityGML file (or folder), or a GeoTIFF, imported with --city-load.*; the named cities
    become the test split's only styles (recorded in the manifest with kind, sha256 and resolution)."""
    geotiff: list[str] = field(default_factory=list)
    """``NAME=PATH``: the same as --city for a height-above-ground GeoTIFF (kept for old commands)."""
    city_load: CityLoad = field(default_factory=CityLoad)
    """How every --city / --geotiff file is imported (common.cityio.load_city): --city-load.res M,
    --city-load.dtm DTM.tif (for a DSM), --city-load.footprints F.geojson, --city-load.allow-no-crs."""

    def __post_init__(self) -> None:
        if self.disturb:
            self.train_disturb = self.val_disturb = self.test_disturb = tuple(self.disturb)  # type: ignore[assignment]
        for name in ("train_disturb", "val_disturb", "test_disturb"):
            v = tuple(getattr(self, name))
            if len(v) not in (1, 2):
                raise ValueError(f"DatasetConfig.{name} takes one share or lo hi, got {v}")
            setattr(self, name, (v[0], v[-1]))
        if self.geotiff or self.city:
            ext = dict(self.external)
            for item in [*self.geotiff, *self.city]:
                try:
                    name, path = parse_city(item)
                except ValueError as e:
                    raise ValueError(f"DatasetConfig.city / geotiff: {e}") from None
                ext[name] = {"path": path, "options": self.city_load.options()}
            self.external = ext
            self.test_styles = tuple(ext)  # the named external cities are the test split's styles
        for name in ("train_seqs", "val_seqs", "test_seqs"):
            if getattr(self, name) < 0:
                raise ValueError(f"DatasetConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.T < 1 or self.sub < 1 or self.seqs_per_shard < 1:
            raise ValueError("DatasetConfig.T, sub and seqs_per_shard must be >= 1")
        for name in ("train_disturb", "val_disturb", "test_disturb"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 0.8:
                raise ValueError(f"DatasetConfig.{name} must satisfy 0 <= lo <= hi <= 0.8, got {(lo, hi)}")
            setattr(self, name, (float(lo), float(hi)))
        if self.disturb_scale not in SCALES:
            raise ValueError(f"DatasetConfig.disturb_scale: one of {SCALES}, got {self.disturb_scale!r}")
        if not 0.0 <= self.mission_share <= 1.0:
            raise ValueError(f"DatasetConfig.mission_share must be in [0, 1], got {self.mission_share}")
        ext = {}
        for name, e in dict(self.external).items():
            e = {"path": e} if isinstance(e, (str, os.PathLike)) else dict(e)
            reg = C.register_external(name, e["path"], e.get("sha256"), **(e.get("options") or {}))
            ext[name] = {"path": reg["path"], "sha256": reg["sha256"]}
            if any(reg["options"].values()):  # a city with default import options keeps the config it had
                ext[name]["options"] = reg["options"]
        self.external = ext
        for name in ("train_styles", "val_styles", "test_styles"):
            styles = tuple(getattr(self, name))
            bad = [s for s in styles if not (s in C.STYLES or s in self.external)]
            if bad or not styles:
                raise ValueError(f"DatasetConfig.{name} has unknown or no styles: {styles}")
            setattr(self, name, styles)

    @property
    def window(self) -> WindowSpec:
        return WindowSpec(size=self.window_size, cell=self.window_cell)

    def n_seqs(self, split: str) -> int:
        return getattr(self, f"{split}_seqs")

    def styles(self, split: str) -> tuple[str, ...]:
        return getattr(self, f"{split}_styles")

    def disturb_range(self, split: str) -> tuple[float, float]:
        return getattr(self, f"{split}_disturb")


def _derive(*parts) -> int:
    """A stable 63-bit seed from ints and strings."""
    h = 0
    for p in parts:
        h = zlib.crc32(str(p).encode(), h)
        h = (h * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF
    return int(h) | (int(zlib.crc32(repr(parts).encode())) << 31)


@dataclass
class ShardJob:
    split: str
    index: int
    path: str
    style: str
    city_seed: int
    flight_seeds: list
    disturb_seeds: list
    targets: list
    kinds: list = field(default_factory=list)
    """Flight kind per sequence: ``street`` (:func:`sim.flight.sequence`) or ``mission``."""


def plan(cfg: DatasetConfig) -> list[ShardJob]:
    """Every shard of the dataset with its city and per-sequence seeds (deterministic in ``cfg``)."""
    jobs = []
    for split in SPLITS:
        n = cfg.n_seqs(split)
        styles = cfg.styles(split)
        lo, hi = cfg.disturb_range(split)
        n_shards = -(-n // cfg.seqs_per_shard)
        for j in range(n_shards):
            s = min(cfg.seqs_per_shard, n - j * cfg.seqs_per_shard)
            style = styles[j % len(styles)]
            city_seed = _derive(cfg.seed, split, j, "city") % (1 << 31)
            rng = np.random.default_rng(_derive(cfg.seed, split, j, "seqs"))
            targets = [float(rng.uniform(lo, hi)) if hi > lo else lo for _ in range(s)]
            fseeds = [_derive(cfg.seed, split, j, k, "flight") % (1 << 31) for k in range(s)]
            dseeds = [_derive(cfg.seed, split, j, k, "disturb") % (1 << 31) for k in range(s)]
            share = cfg.mission_share if split == "train" else 0.0
            krng = np.random.default_rng(_derive(cfg.seed, split, j, "kinds"))
            kinds = ["mission" if krng.random() < share else "street" for _ in range(s)]
            path = str(shards.shard_path(cfg.out, split, j))
            jobs.append(ShardJob(split, j, path, style, city_seed, fseeds, dseeds, targets, kinds))
    return jobs


_CITY_CACHE: dict = {}


def _city(style: str, seed: int, size_m: float | None) -> C.City:
    key = (style, seed, size_m)
    if key not in _CITY_CACHE:
        _CITY_CACHE.clear()
        _CITY_CACHE[key] = C.generate(style, seed, size_m=size_m)
    return _CITY_CACHE[key]


def make_sequence(
    city: C.City,
    flight_seed: int,
    disturb_seed: int,
    target: float,
    cfg: DatasetConfig,
    kind: str = "street",
) -> dict:
    """One sequence's arrays (no leading S axis; keys: :data:`common.shards.SHARD_KEYS`).

    ``kind``: ``street`` or ``mission`` (:func:`pipeline.missions.mission_flight` on this sequence's
    prior)."""
    spec = cfg.window
    true = city.height_map()
    dist = disturb_city(city, target, disturb_seed, scale=cfg.disturb_scale)
    if kind == "mission":
        fl = mission_flight(city, dist.prior, flight_seed, cfg.T * cfg.sub, sub=cfg.sub)
    elif kind == "street":
        fl = sequence(city, flight_seed, T=cfg.T, sub=cfg.sub)
    else:
        raise ValueError(f"unknown flight kind {kind!r}")
    K = camera_intrinsics(cfg.width, cfg.height, cfg.hfov_deg)
    res = city.nav_res
    T = cfg.T
    W = spec.size
    out = {
        "images": np.zeros((T, cfg.height, cfg.width, 3), np.uint8),
        "depths": np.zeros((T, cfg.height, cfg.width), np.float16),
        "world_T_camera": np.zeros((T, 4, 4), np.float32),
        "intrinsics": np.tile(K, (T, 1)).astype(np.float32),
        "drone_pose": np.zeros((T, 3), np.float32),
        "gt_window": np.zeros((T, W, W), np.float32),
        "prior_window": np.zeros((T, W, W), np.float32),
        "carry_idx": np.full((T, W, W), -1, np.int32),
        "frame_poses": fl.frame_poses.astype(np.float32),
        "disturb_share": np.float32(dist.share),
        "altitude": np.float32(fl.altitude),
        "pitch": np.float32(fl.pitch),
    }
    prev = None
    for t, f in enumerate(fl.moment_frames):
        pose = fl.frame_poses[f]
        x, y, yaw = fl.drone_poses[f]
        rgb, depth = render(city, pose, K, cfg.width, cfg.height)
        out["images"][t] = rgb
        with np.errstate(over="ignore"):  # ground beyond 65504 m (near-horizontal rays) becomes inf
            out["depths"][t] = depth.astype(np.float16)
        out["world_T_camera"][t] = pose
        out["drone_pose"][t] = (x, y, yaw)
        # the mapper's cut (common.window.cut_window_any: the max of finer map cells; on 2 m maps cut_window)
        out["gt_window"][t] = cut_window_any(true, city.origin, res, (x, y), yaw, spec)
        out["prior_window"][t] = cut_window_any(dist.prior, city.origin, res, (x, y), yaw, spec)
        if prev is not None:
            out["carry_idx"][t] = carry_index(prev[:2], prev[2], (x, y), yaw, spec)
        prev = (x, y, yaw)
    return out


def _register_external(cfg: DatasetConfig) -> None:
    """Register ``cfg.external`` in this process (a spawned worker does not inherit the registry)."""
    for name, e in cfg.external.items():
        if C.EXTERNAL_STYLES.get(name, {}).get("sha256") != e["sha256"]:
            C.register_external(name, e["path"], e["sha256"], **(e.get("options") or {}))


def register_from_manifest(root: str) -> dict:
    """Register the external styles recorded in ``root/manifest.json`` (:func:`sim.city.register_external`).

    Every consumer that regenerates a dataset's cities with ``sim.city.generate(style, city_seed)``
    calls this first. The raster is looked up at its recorded absolute path, else relative to
    ``root``; its checksum must match (:class:`ValueError` otherwise). Returns name -> entry ({} when
    there is no manifest or no external style).
    """
    man = shards.read_manifest(root)
    ext = man.get("external_styles") or (man.get("config") or {}).get("external") or {}
    out = {}
    for name, e in ext.items():
        path = e["path"]
        if not os.path.isfile(path) and e.get("relpath"):
            path = os.path.normpath(os.path.join(root, e["relpath"]))
        out[name] = C.register_external(name, path, e.get("sha256"), **(e.get("options") or {}))
    return out


def write_shard(job: ShardJob, cfg: DatasetConfig) -> dict:
    """Write one shard (checked, temp file + rename: :func:`common.shards.write_shard`). Returns a small
    summary."""
    _register_external(cfg)
    city = _city(job.style, job.city_seed, cfg.size_m)
    kinds = job.kinds or ["street"] * len(job.targets)
    seqs = [
        make_sequence(city, fs, ds, tg, cfg, kind)
        for fs, ds, tg, kind in zip(job.flight_seeds, job.disturb_seeds, job.targets, kinds)
    ]
    arrays = {k: np.stack([s[k] for s in seqs]) for k in seqs[0]}
    S = len(seqs)
    arrays["style"] = np.array([job.style] * S)
    arrays["city_seed"] = np.full(S, job.city_seed, np.int64)
    arrays["flight_seed"] = np.array(job.flight_seeds, np.int64)
    arrays["disturb_seed"] = np.array(job.disturb_seeds, np.int64)
    arrays["disturb_target"] = np.array(job.targets, np.float32)
    if "mission" in kinds:  # street-only shards keep the format they had
        arrays["flight_kind"] = np.array(kinds)
    shards.write_shard(job.path, arrays, compress=True)
    return {"split": job.split, "index": job.index, "n": S, "share": arrays["disturb_share"].tolist()}


def _run_job(args) -> dict:
    job, cfg = args
    return write_shard(job, cfg)


def _config_json(cfg: DatasetConfig) -> dict:
    d = asdict(cfg)
    for how_not_what in ("workers", "out", "progress", "disturb", "geotiff", "city", "city_load"):
        d.pop(how_not_what)  # folded into external, or not content
    if not d["external"]:  # datasets without external styles keep the manifest they had
        d.pop("external")
    if not d["mission_share"]:  # so do street-only datasets
        d.pop("mission_share")
    if d["disturb_scale"] == "paper":  # and those disturbed by the paper's rule
        d.pop("disturb_scale")
    return json.loads(json.dumps(d))


def build(cfg: DatasetConfig, progress: bool = True) -> dict:
    """Write the whole dataset (skipping complete shards) and its manifest. Returns the manifest."""
    os.makedirs(cfg.out, exist_ok=True)
    conf = _config_json(cfg)
    old = shards.read_manifest(cfg.out)
    if old and old.get("config") != conf:
        raise ValueError(
            f"{shards.manifest_path(cfg.out)} was written with another configuration; "
            "use another --out or remove it"
        )
    jobs = plan(cfg)
    todo = [j for j in jobs if not os.path.exists(j.path)]
    _write_manifest(cfg, jobs, complete=False)
    total = sum(len(j.targets) for j in todo)
    bar = None
    if progress:
        bar = tqdm(total=total, unit="seq", desc=f"vgf-sim dataset -> {cfg.out}", smoothing=0.05)
    try:
        if cfg.workers <= 1 or len(todo) <= 1:
            for j in todo:
                s = write_shard(j, cfg)
                if bar:
                    bar.update(s["n"])
        else:
            ctx = mp.get_context("fork" if hasattr(os, "fork") else "spawn")
            with ctx.Pool(cfg.workers, maxtasksperchild=8) as pool:
                for s in pool.imap_unordered(_run_job, [(j, cfg) for j in todo]):
                    if bar:
                        bar.update(s["n"])
    finally:
        if bar:
            bar.close()
    return _write_manifest(cfg, jobs, complete=True)


def _write_manifest(cfg: DatasetConfig, jobs: list[ShardJob], complete: bool) -> dict:
    """Write ``cfg.out/manifest.json`` (keys: :mod:`common.shards`); ``complete``: every shard is there."""
    _register_external(cfg)
    external = {}
    for name in cfg.external:
        d = describe(name)  # imports the city once per process (the workers fork with it)
        d["relpath"] = os.path.relpath(d["path"], cfg.out)
        external[name] = d
    splits = {}
    for split in SPLITS:
        sj = [j for j in jobs if j.split == split]
        shares = []
        if complete:
            for j in sj:
                shares.extend(load_shard(j.path, ("disturb_share",))["disturb_share"].tolist())
        lo, hi = cfg.disturb_range(split)
        splits[split] = {
            "n_sequences": sum(len(j.targets) for j in sj),
            "n_shards": len(sj),
            "n_moments": sum(len(j.targets) for j in sj) * cfg.T,
            "n_frames": sum(len(j.targets) for j in sj) * cfg.T * cfg.sub,
            "styles": list(cfg.styles(split)),
            "disturb_target": {"low": lo, "high": hi, "distribution": "uniform" if hi > lo else "fixed"},
            "disturb_share_achieved": (
                {"mean": float(np.mean(shares)), "min": float(np.min(shares)), "max": float(np.max(shares))}
                if shares
                else None
            ),
            "shards": [
                {
                    "file": os.path.relpath(j.path, cfg.out),
                    "style": j.style,
                    "city_seed": j.city_seed,
                    "n": len(j.targets),
                }
                for j in sj
            ],
        }
    man = {
        "format": MANIFEST_FORMAT,
        "version": FORMAT_VERSION,
        "complete": complete,
        "T": cfg.T,
        "sub": cfg.sub,
        "moment_frame": "t * sub + sub - 1",
        "image": {
            "width": cfg.width,
            "height": cfg.height,
            "hfov_deg": cfg.hfov_deg,
            "intrinsics": camera_intrinsics(cfg.width, cfg.height, cfg.hfov_deg).tolist(),
        },
        "window": {"size": cfg.window_size, "cell": cfg.window_cell},
        "map_res": _map_res(cfg, external),
        "wrong_tol_m": WRONG_TOL_M,
        "styles": {"train": list(C.TRAIN_STYLES), "val": list(C.VAL_STYLES), "test": list(C.TEST_STYLES)},
        "splits": splits,
        "config": _config_json(cfg),
    }
    if external:
        man["external_styles"] = external
    shards.write_manifest(cfg.out, man, indent=1)
    return man


def _map_res(cfg: DatasetConfig, external: dict) -> float:
    """The map resolution of the dataset's cities: the external cities' own when every sequence flies
    over them and they share one, else the procedural outdoor 2 m (per city: ``external_styles``)."""
    flown = {s for split in SPLITS if cfg.n_seqs(split) for s in cfg.styles(split)}
    res = {external[s]["map_res"] for s in flown if s in external}
    if flown and len(res) == 1 and all(s in external for s in flown):
        return res.pop()
    return C.OUTDOOR_NAV_RES


def shard_paths(root: str, split: str) -> list[str]:
    """:func:`common.shards.list_shards` as strings."""
    return [str(p) for p in shards.list_shards(root, split)]
