"""Dataset shards: the one definition of the format ``vgf-sim dataset`` writes and training reads.

NumPy only. Every writer (:mod:`pipeline.dataset`, the synthetic writer of :mod:`pipeline.data`, the
SLAM annotator :mod:`pipeline.annotate`) and every reader goes through this module.

Layout
------
A dataset folder holds ``manifest.json`` (:data:`MANIFEST_NAME`) and one folder per split (:data:`SPLITS`),
each with ``shard_00000.npz``, ``shard_00001.npz``, ... (:func:`shard_name`) and, optionally, a SLAM
keypoint sidecar ``shard_00000.kp.npz`` beside each shard (:func:`sidecar_path`). Files are written to
``<name>.tmp<pid>`` and renamed, so a reader never sees half a file and :func:`list_shards` never lists
one. A shard is an ``.npz`` (a zip of ``.npy`` arrays; the simulator compresses it, the synthetic
writer stores it; both read alike) holding ``S`` sequences of ``T`` moments.

Shard keys (:data:`SHARD_KEYS`; ``F = T * sub`` frames, image ``H x Wi``, window side ``W``):

==================  ==============================  ========================================================
key                 dtype, shape                    meaning
==================  ==============================  ========================================================
``images``          uint8 (S, T, H, Wi, 3)          RGB at each moment
``depths``          float16 (S, T, H, Wi)           metric depth along the optical axis (z), inf for sky
``world_T_camera``  float32 (S, T, 4, 4)            camera pose at each moment
``intrinsics``      float32 (S, T, 4)               fx, fy, cx, cy of the image
``drone_pose``      float32 (S, T, 3)               x, y, yaw of the drone at each moment
``gt_window``       float32 (S, T, W, W)            true heights in the window of each moment
``prior_window``    float32 (S, T, W, W)            disturbed prior in the window (NaN = unknown)
``carry_idx``       int32 (S, T, W, W)              ``carry_index`` from moment t-1 to t (all -1 at t = 0)
``frame_poses``     float32 (S, F, 4, 4)            the continuous flight at SLAM rate; moment t is frame
                                                    ``t*sub + sub - 1``
``disturb_share``   float32 (S,)                    achieved share of wrong cells in the prior (global map)
``altitude``        float32 (S,)                    optional: flight altitude (metres)
``pitch``           float32 (S,)                    optional: camera pitch below the horizon (radians)
``style``           str (S,)                        city style name
``city_seed``       int64 (S,)                      regenerates the city: ``sim.city.generate(style, seed)``
``flight_seed``     int64 (S,)                      optional: regenerates the flight:
                                                    ``sim.flight.sequence(city, flight_seed, T, sub)``
``disturb_seed``    int64 (S,)                      seed of the disturbance
``disturb_target``  float32 (S,)                    optional: target share given to
                                                    ``sim.disturb.disturb_city(city, target, disturb_seed)``
``flight_kind``     str (S,)                        optional, only in shards with mission flights:
                                                    ``street`` (the flight above) or ``mission``
==================  ==============================  ========================================================

The optional keys are written by the simulator and absent from synthetic shards; a reader may ignore
them. ``mission``: ``pipeline.missions.mission_flight(city, prior, flight_seed, T * sub, sub)`` on the
regenerated prior (the path planned on the prior, flown up to an obstacle the prior lacks). Depth: ground
hit beyond the float16 range (65504 m, near-horizontal rays) is also ``inf``. A wrong prior cell is one
with ``|prior - true| > 1 m``; ``disturb_share`` counts them over the whole map. Images use
``sim.render.camera_intrinsics(224, 224, 90)`` by default: ``fx = fy = 112``, ``cx = cy = 111.5``.
Keys are written in the order of the table, or in the order the writer gave them (kept by
:class:`Shard`, so that a shard read and written again has the same bytes).

SLAM keypoint sidecar keys (:data:`SIDECAR_KEYS`; ``N`` keypoints per moment):

==================  ==============================  ========================================================
key                 dtype, shape                    meaning
==================  ==============================  ========================================================
``kp_world``        float32 (S, T, N, 3)            keypoints in the world (metres)
``kp_window``       float32 (S, T, N, 3)            keypoints in window coordinates (u, v, h)
``kp_valid``        bool (S, T, N)                  a real keypoint (False: padding)
``kp_sigma``        float32 (S, T, N)               position uncertainty (metres; inf for padding)
``kp_track``        int64 (S, T, N)                 track id (-1 for padding)
``kp_meta``         str ()                          optional: JSON (SLAM image size, warm-up, tracker config)
==================  ==============================  ========================================================

Manifest (``manifest.json``, :func:`read_manifest` / :func:`write_manifest`): the simulator's holds
``format`` (:data:`MANIFEST_FORMAT`), ``version`` (:data:`FORMAT_VERSION`), ``complete``, ``T``, ``sub``,
``moment_frame``, ``image`` (width, height, hfov_deg, intrinsics), ``window`` (``{"size", "cell"}``),
``map_res``, ``wrong_tol_m``, ``styles``, ``splits`` (per split: counts, styles, disturbance target and
achieved share, and each shard's file, style, city seed and size) and ``config`` (the
``DatasetConfig``). A dataset over an imported city (``vgf-sim dataset --city NAME=PATH``) also holds
``external_styles``: ``{NAME: {"kind": "las" | "cityjson" | "citygml" | "raster", "path": absolute,
"relpath": relative to the dataset folder, "sha256": hex, "options": the import options, and the
imported city's "map_res", "shape", "crs", "sources", "notes"}}`` (``pipeline/dataset.py`` writes them);
``style`` is then NAME, and a consumer that regenerates cities calls
``pipeline.dataset.register_from_manifest(root)`` first. A synthetic dataset's manifest holds only
``synthetic``, ``T`` and ``window``.

Every reader and writer checks keys, dtypes and shapes (:class:`ShardFormatError` names the file and
the key).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.window import WindowSpec

SPLITS = ("train", "val", "test")
MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "vgfnav-sim-dataset"
FORMAT_VERSION = 1
SIDECAR_SUFFIX = ".kp.npz"
FLIGHT_KINDS = ("street", "mission")
STR = "str"
"""dtype of the string keys: any NumPy unicode dtype (``<U``, its length is the longest string)."""

_SHARD_NAME = re.compile(r"shard_\d+\.npz")


class ShardFormatError(ValueError):
    """A shard, sidecar or manifest that does not follow the format (the message names file and key)."""


@dataclass(frozen=True)
class KeySpec:
    """dtype and shape of one key; a shape entry is a size or a symbol bound by the first key that has it."""

    dtype: str
    shape: tuple[int | str, ...]
    required: bool = True

    def describe(self) -> str:
        """``"float32 (S, T, 4, 4)"``, as in the module docstring's tables."""
        dims = ", ".join(str(d) for d in self.shape) + ("," if len(self.shape) == 1 else "")
        return f"{self.dtype} ({dims})"


SHARD_KEYS: dict[str, KeySpec] = {
    "images": KeySpec("uint8", ("S", "T", "H", "Wi", 3)),
    "depths": KeySpec("float16", ("S", "T", "H", "Wi")),
    "world_T_camera": KeySpec("float32", ("S", "T", 4, 4)),
    "intrinsics": KeySpec("float32", ("S", "T", 4)),
    "drone_pose": KeySpec("float32", ("S", "T", 3)),
    "gt_window": KeySpec("float32", ("S", "T", "W", "W")),
    "prior_window": KeySpec("float32", ("S", "T", "W", "W")),
    "carry_idx": KeySpec("int32", ("S", "T", "W", "W")),
    "frame_poses": KeySpec("float32", ("S", "F", 4, 4)),
    "disturb_share": KeySpec("float32", ("S",)),
    "altitude": KeySpec("float32", ("S",), required=False),
    "pitch": KeySpec("float32", ("S",), required=False),
    "style": KeySpec(STR, ("S",)),
    "city_seed": KeySpec("int64", ("S",)),
    "flight_seed": KeySpec("int64", ("S",), required=False),
    "disturb_seed": KeySpec("int64", ("S",)),
    "disturb_target": KeySpec("float32", ("S",), required=False),
    "flight_kind": KeySpec(STR, ("S",), required=False),
}
"""Keys of a shard, in the order the simulator writes them."""

SIDECAR_KEYS: dict[str, KeySpec] = {
    "kp_world": KeySpec("float32", ("S", "T", "N", 3)),
    "kp_window": KeySpec("float32", ("S", "T", "N", 3)),
    "kp_valid": KeySpec("bool", ("S", "T", "N")),
    "kp_sigma": KeySpec("float32", ("S", "T", "N")),
    "kp_track": KeySpec("int64", ("S", "T", "N")),
    "kp_meta": KeySpec(STR, (), required=False),
}
"""Keys of a SLAM keypoint sidecar, in the order the annotator writes them."""


def _check(
    arrays: Mapping[str, np.ndarray],
    spec: Mapping[str, KeySpec],
    source: str,
    dims: Mapping[str, int] | None = None,
    complete: bool = True,
) -> dict[str, int]:
    """Check keys, dtypes and shapes of ``arrays`` against ``spec``; returns the symbols' sizes.

    ``dims`` pre-binds symbols (a sidecar's ``S`` and ``T`` from its shard); ``complete=False`` checks
    only the keys present (a partial read).
    """
    bound = dict(dims or {})
    by = {k: "the shard" for k in bound}
    for k in arrays:
        if k not in spec:
            raise ShardFormatError(f"{source}: unknown key {k!r} (the format's keys: {', '.join(spec)})")
    if complete:
        for k, s in spec.items():
            if s.required and k not in arrays:
                raise ShardFormatError(f"{source}: missing key {k!r} ({s.describe()})")
    for k, a in arrays.items():
        s = spec[k]
        if not isinstance(a, np.ndarray):
            raise ShardFormatError(
                f"{source}: key {k!r} is a {type(a).__name__}, not an array ({s.describe()})"
            )
        ok = a.dtype.kind == "U" if s.dtype == STR else a.dtype == np.dtype(s.dtype)
        if not ok:
            raise ShardFormatError(f"{source}: key {k!r} has dtype {a.dtype}, the format says {s.describe()}")
        if a.ndim != len(s.shape):
            raise ShardFormatError(f"{source}: key {k!r} has shape {a.shape}, the format says {s.describe()}")
        for n, want in zip(a.shape, s.shape):
            if isinstance(want, int):
                if n != want:
                    raise ShardFormatError(
                        f"{source}: key {k!r} has shape {a.shape}, the format says {s.describe()}"
                    )
            elif bound.setdefault(want, n) != n:
                raise ShardFormatError(
                    f"{source}: key {k!r} has shape {a.shape} ({want} = {n}), but {want} = {bound[want]} "
                    f"in {by[want]} ({s.describe()})"
                )
            else:
                by.setdefault(want, f"key {k!r}")
    return bound


def check_shard(
    arrays: Mapping[str, np.ndarray], source: str = "<arrays>", complete: bool = True
) -> dict[str, int]:
    """Check a shard's arrays (:data:`SHARD_KEYS`); returns ``{"S", "T", ...}`` sizes.

    Beyond dtypes and shapes: ``F`` is a multiple of ``T`` and ``flight_kind`` holds only
    :data:`FLIGHT_KINDS`. Raises :class:`ShardFormatError`.
    """
    dims = _check(arrays, SHARD_KEYS, source, complete=complete)
    if "F" in dims and "T" in dims and (dims["F"] < dims["T"] or dims["F"] % dims["T"]):
        raise ShardFormatError(
            f"{source}: key 'frame_poses' has {dims['F']} frames, not a multiple of T = {dims['T']}"
        )
    if "flight_kind" in arrays:
        bad = sorted(set(arrays["flight_kind"].tolist()) - set(FLIGHT_KINDS))
        if bad:
            raise ShardFormatError(f"{source}: key 'flight_kind' holds {bad}, not one of {FLIGHT_KINDS}")
    return dims


def check_sidecar(
    arrays: Mapping[str, np.ndarray],
    source: str = "<arrays>",
    dims: Mapping[str, int] | None = None,
    complete: bool = True,
) -> dict[str, int]:
    """Check a keypoint sidecar's arrays (:data:`SIDECAR_KEYS`); ``dims``: the shard's ``S``, ``T``."""
    return _check(
        arrays, SIDECAR_KEYS, source, {k: v for k, v in (dims or {}).items() if k in ("S", "T")}, complete
    )


@dataclass(frozen=True, kw_only=True, eq=False)
class Shard:
    """One shard in memory: ``S`` sequences of ``T`` moments. Fields: the keys of :data:`SHARD_KEYS`
    (dtypes, shapes and meaning in the module docstring; optional keys are ``None`` when absent).

    Checked on construction (:class:`ShardFormatError`). ``key_order`` is the order of the keys in the
    file (empty: the order of :data:`SHARD_KEYS`).
    """

    images: np.ndarray
    depths: np.ndarray
    world_T_camera: np.ndarray
    intrinsics: np.ndarray
    drone_pose: np.ndarray
    gt_window: np.ndarray
    prior_window: np.ndarray
    carry_idx: np.ndarray
    frame_poses: np.ndarray
    disturb_share: np.ndarray
    altitude: np.ndarray | None = None
    pitch: np.ndarray | None = None
    style: np.ndarray
    city_seed: np.ndarray
    flight_seed: np.ndarray | None = None
    disturb_seed: np.ndarray
    disturb_target: np.ndarray | None = None
    flight_kind: np.ndarray | None = None
    key_order: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        present = [k for k in SHARD_KEYS if getattr(self, k) is not None]
        if self.key_order and sorted(self.key_order) != sorted(present):
            raise ShardFormatError(f"Shard: key_order {self.key_order} is not the keys present {present}")
        check_shard(self.arrays(), "Shard")

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], source: str = "<arrays>") -> Shard:
        """A shard from its arrays by key (their order is kept as ``key_order``); ``source`` names them
        in errors."""
        check_shard(arrays, str(source))
        return cls(**arrays, key_order=tuple(arrays))

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by key, in file order, without the absent optional keys."""
        order = self.key_order or tuple(SHARD_KEYS)
        return {k: getattr(self, k) for k in order if getattr(self, k) is not None}

    @property
    def S(self) -> int:
        """Sequences."""
        return int(self.images.shape[0])

    @property
    def T(self) -> int:
        """Moments per sequence."""
        return int(self.images.shape[1])

    @property
    def sub(self) -> int:
        """Frames per moment (``F = T * sub``)."""
        return int(self.frame_poses.shape[1]) // self.T

    @property
    def window_size(self) -> int:
        """Window side ``W`` (cells)."""
        return int(self.gt_window.shape[-1])


# ---------------------------------------------------------------------------------------------
# Files


def shard_name(index: int) -> str:
    """``shard_00042.npz``."""
    return f"shard_{index:05d}.npz"


def shard_path(root: str | Path, split: str, index: int) -> Path:
    """Path of shard ``index`` of ``split`` in dataset folder ``root``."""
    return Path(root) / split / shard_name(index)


def is_shard_name(name: str) -> bool:
    """A shard's file name (not a sidecar, not a temporary file)."""
    return _SHARD_NAME.fullmatch(name) is not None


def list_shards(root: str | Path, split: str) -> list[Path]:
    """Sorted shard paths of a split (sidecars and temporary files excluded; [] without the folder)."""
    d = Path(root) / split
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if is_shard_name(p.name))


def sidecar_path(shard: str | Path) -> Path:
    """The keypoint sidecar beside a shard: ``shard_00000.npz`` -> ``shard_00000.kp.npz``."""
    shard = Path(shard)
    if not is_shard_name(shard.name):
        raise ValueError(f"{shard} is not a shard file name (shard_XXXXX.npz)")
    return shard.with_name(shard.name[: -len(".npz")] + SIDECAR_SUFFIX)


def _save_npz(path: str | Path, arrays: Mapping[str, np.ndarray], compress: bool) -> Path:
    """Write ``arrays`` (in their order) to ``path`` atomically: a temporary file, then a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    save = np.savez_compressed if compress else np.savez
    try:
        with open(tmp, "wb") as f:
            save(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _load_npz(
    path: str | Path, keys: Iterable[str] | None, optional: Iterable[str] = ()
) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` (all, or ``keys`` and those of ``optional`` it has), in file order,
    loaded into memory."""
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise ShardFormatError(f"{path}: not a readable .npz ({e})") from e
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ShardFormatError(f"{path}: a single array, not an .npz of named arrays")
    with z:
        if keys is None:
            return {k: z[k] for k in z.files}
        want = set(keys)
        missing = sorted(want - set(z.files))
        if missing:
            raise ShardFormatError(f"{path}: missing key {missing[0]!r}")
        want |= set(optional)
        return {k: z[k] for k in z.files if k in want}


def write_shard(path: str | Path, shard: Shard | Mapping[str, np.ndarray], compress: bool = True) -> Path:
    """Write one shard (checked first; atomically). ``shard``: a :class:`Shard` or its arrays by key.

    ``compress``: deflate the arrays (the simulator) or store them (the synthetic writer).
    """
    if not isinstance(shard, Shard):
        shard = Shard.from_arrays(shard, str(path))
    return _save_npz(path, shard.arrays(), compress)


def read_shard(path: str | Path) -> Shard:
    """Read and check one shard (:class:`ShardFormatError` naming the file and key otherwise)."""
    return Shard.from_arrays(_load_npz(path, None), str(path))


def load_shard(
    path: str | Path, keys: Iterable[str] | None = None, optional: Iterable[str] = ()
) -> dict[str, np.ndarray]:
    """A shard's arrays as a plain dict in file order, checked: all of them, or only ``keys`` (each
    must be there) and those of ``optional`` the shard has."""
    arrays = _load_npz(path, keys, optional)
    check_shard(arrays, str(path), complete=keys is None)
    return arrays


def n_sequences(path: str | Path) -> int:
    """``S`` of a shard, read from its ``style`` key only."""
    return int(load_shard(path, ("style",))["style"].shape[0])


def write_sidecar(
    shard: str | Path,
    arrays: Mapping[str, np.ndarray],
    compress: bool = True,
    dims: Mapping[str, int] | None = None,
) -> Path:
    """Write the keypoint sidecar of ``shard`` (checked, atomically; keys in the order given).

    ``dims``: the shard's ``{"S", "T"}``, which the sidecar must match. Returns the sidecar's path.
    """
    out = sidecar_path(shard)
    check_sidecar(arrays, str(out), dims)
    return _save_npz(out, arrays, compress)


def read_sidecar(shard: str | Path, dims: Mapping[str, int] | None = None) -> dict[str, np.ndarray]:
    """The checked keypoint sidecar of ``shard`` (:class:`FileNotFoundError` when it has none)."""
    side = sidecar_path(shard)
    arrays = _load_npz(side, None)
    check_sidecar(arrays, str(side), dims)
    return arrays


# ---------------------------------------------------------------------------------------------
# Manifest


def manifest_path(root: str | Path) -> Path:
    return Path(root) / MANIFEST_NAME


def read_manifest(root: str | Path) -> dict:
    """The dataset's manifest ({} when there is none). Refuses another format or a newer version."""
    p = manifest_path(root)
    if not p.exists():
        return {}
    try:
        man = json.loads(p.read_text())
    except ValueError as e:
        raise ShardFormatError(f"{p}: not JSON ({e})") from e
    if not isinstance(man, dict):
        raise ShardFormatError(f"{p}: not a JSON object")
    if "format" in man and man["format"] != MANIFEST_FORMAT:
        raise ShardFormatError(f"{p}: key 'format' is {man['format']!r}, not {MANIFEST_FORMAT!r}")
    if int(man.get("version", FORMAT_VERSION)) > FORMAT_VERSION:
        raise ShardFormatError(f"{p}: key 'version' is {man['version']}, newer than {FORMAT_VERSION}")
    return man


def write_manifest(root: str | Path, manifest: Mapping, indent: int | None = 1) -> Path:
    """Write ``root/manifest.json`` atomically (``indent``: 1 for the simulator, None for one line)."""
    p = manifest_path(root)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=indent)
    os.replace(tmp, p)
    return p


def window_spec_from_manifest(manifest: Mapping, size: int) -> WindowSpec:
    """Window spec of a dataset: ``manifest["window"] = {"size", "cell"}`` if given, else cell 2 m."""
    w = manifest.get("window", {})
    cell = manifest.get("window_cell", 2.0)
    if isinstance(w, dict):
        cell = w.get("cell", cell)
    return WindowSpec(size=size, cell=float(cell))
