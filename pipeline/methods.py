"""Mapping methods of the navigation episodes: what turns the drone's observations into a belief map.

A method is any :class:`MappingMethod`: ``reset`` at the start of an episode, ``observe`` at every moment
(an :class:`pipeline.episodes.Observation` holding only the inputs the method declares in ``needs``),
``belief`` the current map. The methods of Table 3 (:data:`REGISTRY`, in table order):

* ``true_map`` (the upper bound) and ``prior`` (no mapping);
* ``depth_true`` and ``depth_noisy``: the depth image projected into heights (:class:`DepthProjection`),
  with the true depth and with a monocular-like noisy one (:class:`DepthNoise`);
* ``kp_fusion``: the non-learned fusion, SLAM keypoint heights rasterised into the map, and ``kp_carve``,
  the same after the mapper's free-space carving from the keypoint rays (:class:`KeypointFusion`);
* ``vgf_rgb`` / ``vgf_rgbd``: the mapper's fusion core (:class:`services.mapper.fusion.Fuser`) with an
  ONNX model (:class:`VgfMethod`; :func:`find_model` finds the shipped ones).

A new method is one :class:`MappingMethod` subclass and one line of :data:`REGISTRY`;
:func:`make_method` builds any of them by name.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np

from common.window import DEFAULT_WINDOW, UnsupportedResolution, WindowSpec, check_map_res
from pipeline.episodes import Episode, Observation, rng_for
from services.mapper.backends import Backend, OrtBackend
from services.mapper.fusion import Fuser, FusionParams
from services.mapper.gridmap import GridMap
from services.mapper.raycast import CameraView, FreeSpace, ray_bounds

log = logging.getLogger("vgf.pipeline.methods")


@dataclass(frozen=True)
class MethodOptions:
    """What building a method may take from the run (only the learned methods use these)."""

    models_dir: str | Path = "models"
    """Where the shipped ONNX models are found (:func:`find_model`)."""
    model: str | Path | None = None
    """The ONNX file of a learned method; None = found in ``models_dir``."""
    threads: int = 1
    """Inference threads of a learned method."""
    fusion: FusionParams | None = None
    """The mapper fusion of a learned method (its ``window`` comes from the model); None = the mapper's."""
    cell: float | None = None
    """Window cell (m) of a learned method's model; None = :data:`common.window.DEFAULT_WINDOW`'s 2 m
    (0.25 m for the indoor models)."""


class MappingMethod(abc.ABC):
    """Turns observations into a belief height map.

    ``needs`` names the inputs the runner must provide: any of ``"rgb"``, ``"depth"``, ``"keypoints"``.
    ``reset`` is called at the start of each episode; ``observe`` at every moment returns the changed
    cells as a bounding box ``(r0, r1, c0, c1)`` (or None when nothing changed), and ``belief`` is the
    current float32 (H, W) map (NaN unknown).
    """

    name: str = "?"
    needs: frozenset[str] = frozenset()
    learned: ClassVar[bool] = False
    """Whether the method needs a trained model (:data:`LEARNED`)."""

    @classmethod
    def build(cls, name: str, opts: MethodOptions, **kwargs: Any) -> MappingMethod:
        """The method ``name`` of :data:`REGISTRY`, from its table entry's ``kwargs`` and the run's
        ``opts``."""
        method = cls(**kwargs)
        method.name = name
        return method

    @abc.abstractmethod
    def reset(self, episode: Episode) -> None: ...

    @property
    @abc.abstractmethod
    def belief(self) -> np.ndarray: ...

    def observe(self, obs: Observation) -> tuple[int, int, int, int] | None:
        return None

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (model sessions)."""


class TrueMapMethod(MappingMethod):
    """The upper bound: the belief is the true map from the start."""

    name = "true_map"

    def reset(self, episode: Episode) -> None:
        self._b = episode.true_map.copy()

    @property
    def belief(self) -> np.ndarray:
        return self._b


class PriorMethod(MappingMethod):
    """No mapping: the drone trusts its prior all the way."""

    name = "prior"

    def reset(self, episode: Episode) -> None:
        self._b = episode.prior.copy()

    @property
    def belief(self) -> np.ndarray:
        return self._b


def _changed_box(old: np.ndarray, new: np.ndarray) -> tuple[int, int, int, int] | None:
    diff = ~((old == new) | (np.isnan(old) & np.isnan(new)))
    if not diff.any():
        return None
    rows = np.flatnonzero(diff.any(axis=1))
    cols = np.flatnonzero(diff.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


@dataclass(frozen=True)
class DepthNoise:
    """Monocular-depth-like error on a z-depth image (metres).

    Modelled on what single-image depth networks get wrong: one unknown scale per frame (scale
    ambiguity), a smooth multiplicative error over the image, per-pixel noise, smeared depth edges
    ("flying pixels" between a facade and what is behind it) and a share of gross outliers.
    """

    scale_sigma: float = 0.12
    """Standard deviation of the per-frame log scale."""
    field_sigma: float = 0.12
    """Standard deviation of the smooth log-depth error field."""
    field_cells: int = 6
    """The smooth field is drawn on a ``field_cells x field_cells`` grid and upsampled."""
    pixel_sigma: float = 0.05
    """Standard deviation of the per-pixel log error."""
    edge_blur_px: float = 2.0
    """Gaussian blur (pixels) of log depth: smears depth discontinuities."""
    outlier_share: float = 0.02
    """Pixels whose depth is replaced by ``U(0.3, 3) x`` the true depth."""
    sky_m: float = 1000.0
    """Sky (inf) is predicted at this depth before the error (and mapped back to inf beyond half of it)."""

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        d = np.asarray(depth, dtype=np.float32)
        h, w = d.shape
        logd = np.log(np.clip(np.where(np.isfinite(d), d, self.sky_m), 0.05, self.sky_m)).astype(np.float32)
        if self.edge_blur_px > 0:
            logd = cv2.GaussianBlur(logd, (0, 0), self.edge_blur_px)
        field = rng.normal(0.0, self.field_sigma, (self.field_cells, self.field_cells)).astype(np.float32)
        field = cv2.resize(field, (w, h), interpolation=cv2.INTER_CUBIC)
        logd = logd + np.float32(rng.normal(0.0, self.scale_sigma)) + field
        logd = logd + rng.normal(0.0, self.pixel_sigma, (h, w)).astype(np.float32)
        out = np.exp(logd).astype(np.float32)
        n_out = int(self.outlier_share * h * w)
        if n_out:
            idx = rng.choice(h * w, n_out, replace=False)
            flat = out.reshape(-1)
            base = np.where(np.isfinite(d.reshape(-1)[idx]), d.reshape(-1)[idx], self.sky_m)
            flat[idx] = base * rng.uniform(0.3, 3.0, n_out).astype(np.float32)
        out[out > 0.5 * self.sky_m] = np.inf
        return out


class DepthProjection(MappingMethod):
    """Project a depth image into the height map (non-learned, "depth projection" of Table 3).

    Per moment, from the rays of every ``stride``-th pixel:

    * lower bounds ``L``: the highest hit point in each cell (a surface is at least that high there);
    * upper bounds ``U``: free-space carving: a ray that passed over a cell at height ``z`` without
      hitting anything says the column is lower than ``z`` (the lowest such ``z`` per cell; samples
      every ``res / 2`` along the ray, stopping ``res`` before its hit);
    * update ``h <- max(min(h, U), Lmax)``: evidence of an obstacle wins over carving, where ``Lmax`` is
      the highest hit of the cell over the episode, forgotten only after the cell was carved below it
      without a hit in ``clear_after`` moments (a ray grazing the free part of a partly built 2 m cell,
      or one outlier, must not erase a facade seen before).

    Hits farther than ``max_range_m`` are not used (the carving stops there too). With ``noise``, the
    depth image is first corrupted by :class:`DepthNoise`.
    """

    needs = frozenset({"depth"})

    def __init__(
        self,
        noise: DepthNoise | None = None,
        stride: int = 2,
        max_range_m: float | None = None,
        name: str | None = None,
        clear_after: int = 3,
    ) -> None:
        self.clear_after = int(clear_after)
        self.noise = noise
        self.stride = int(stride)
        self.max_range_m = max_range_m
        self.name = name or ("depth_noisy" if noise is not None else "depth_true")

    def reset(self, episode: Episode) -> None:
        self._b = episode.prior.copy()
        self._origin = episode.origin
        self._res = episode.res
        self._range = self.max_range_m or (10.0 if episode.indoor else 80.0)
        self._ceiling = episode.ceiling - 0.05 if episode.ceiling is not None else np.inf
        self._lmax = np.full(episode.prior.size, -np.inf)
        self._carves = np.zeros(episode.prior.size, np.int32)
        self._rng = rng_for("depth-noise", episode.style, episode.city_seed, episode.seed, episode.altitude)

    @property
    def belief(self) -> np.ndarray:
        return self._b

    def observe(self, obs: Observation) -> tuple[int, int, int, int] | None:
        assert obs.depth is not None
        depth = obs.depth if self.noise is None else self.noise.apply(obs.depth, self._rng)
        s = self.stride
        h, w = depth.shape
        fx, fy, cx, cy = (float(v) for v in obs.intrinsics)
        R = np.asarray(obs.world_T_camera, dtype=np.float64)[:3, :3]
        o = np.asarray(obs.world_T_camera, dtype=np.float64)[:3, 3]
        vv, uu = np.mgrid[s // 2 : h : s, s // 2 : w : s]
        k = np.stack([(uu.ravel() - cx) / fx, (vv.ravel() - cy) / fy, np.ones(uu.size)], axis=1)
        d = k @ R.T  # world direction per unit z-depth
        t = depth[vv.ravel(), uu.ravel()].astype(np.float64)
        dn = np.linalg.norm(d, axis=1)
        rng_m = np.where(np.isfinite(t), t * dn, np.inf)
        hit = np.isfinite(t) & (t > 0) & (rng_m <= self._range)
        H, W = self._b.shape
        L, U = ray_bounds(
            o, d, t, hit, rng_m, self._origin[0], self._origin[1], self._res, H, W, self._range, self._ceiling
        )
        # persistent lower bounds: a cell once hit keeps its highest hit until it has been seen free
        # (carved below it, with no hit) in `clear_after` moments; a single grazing ray through the free
        # part of a partly built cell must not erase a facade seen before
        hit = np.isfinite(L)
        self._lmax = np.where(hit, np.maximum(self._lmax, L), self._lmax)
        self._carves[hit] = 0
        carved = ~hit & np.isfinite(U) & (U < self._lmax - 0.5)
        self._carves[carved] += 1
        clear = self._carves >= self.clear_after
        self._lmax[clear] = -np.inf
        self._carves[clear] = 0
        b = self._b.reshape(-1)
        old = self._b.copy()
        known = np.isfinite(b)
        upd = np.where(known, np.minimum(b, U), b)
        low = self._lmax
        upd = np.where(np.isfinite(low), np.where(np.isfinite(upd), np.maximum(upd, low), low), upd)
        self._b = upd.reshape(H, W).astype(np.float32)
        return _changed_box(old, self._b)


class KeypointFusion(MappingMethod):
    """The non-learned fusion: each cell holding SLAM keypoints takes their median height (>= 0).

    The same rule as the Table 2 baseline (``pipeline.evaluate.keypoint_raster``), written on the
    global grid. With ``carve_sigma`` (the ``kp_carve`` row) the map is first carved with the rays from
    the camera to the keypoints (:func:`services.mapper.raycast.keypoint_carve`), as the mapper does.
    """

    needs = frozenset({"keypoints"})

    def __init__(self, carve_sigma: float | None = None, name: str | None = None) -> None:
        self.carve_sigma = carve_sigma
        self.name = name or ("kp_fusion" if carve_sigma is None else "kp_carve")

    def reset(self, episode: Episode) -> None:
        self._b = episode.prior.copy()
        self._origin = episode.origin
        self._res = episode.res
        self._free = FreeSpace.for_map(self._b.shape, self._origin, self._res)

    @property
    def belief(self) -> np.ndarray:
        return self._b

    def observe(self, obs: Observation) -> tuple[int, int, int, int] | None:
        if obs.kp_world is None or len(obs.kp_world) == 0:
            return None
        p = np.asarray(obs.kp_world, dtype=np.float64)
        H, W = self._b.shape
        c = np.floor((p[:, 0] - self._origin[0]) / self._res).astype(np.int64)
        r = np.floor((p[:, 1] - self._origin[1]) / self._res).astype(np.int64)
        ok = (r >= 0) & (r < H) & (c >= 0) & (c < W) & np.isfinite(p[:, 2])
        if not ok.any():
            return None
        flat = r[ok] * W + c[ok]
        z = p[ok, 2]
        old = self._b.copy()
        if self.carve_sigma is not None:
            camera = np.asarray(obs.world_T_camera, dtype=np.float64)[:3, 3]
            box = self._free.add(camera, p, obs.kp_sigma, self.carve_sigma)
            if box is not None:
                r0, r1, c0, c1 = box
                np.minimum(self._b[r0:r1, c0:c1], self._free.bound(box), out=self._b[r0:r1, c0:c1])
        b = self._b.reshape(-1)
        for cell in np.unique(flat):
            b[cell] = max(float(np.median(z[flat == cell])), 0.0)
        return _changed_box(old, self._b)


def onnx_uses_depth(path: str | Path) -> bool:
    """Whether an exported VGF-Net ONNX model takes a ``depth`` input."""
    import onnxruntime as ort  # deferred: optional (the mapper falls back to torch), and heavy to load

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return any(i.name == "depth" for i in sess.get_inputs())


DEFAULT_MODELS = {False: "vgfnet_lite.onnx", True: "vgfnet_lite_rgbd.onnx"}
"""The shipped default model file names, RGB and RGB-D (other models in ``models/``, such as
``vgfnet_lite_real.onnx``, are taken by path: ``--model-rgb``)."""


def find_model(models_dir: str | Path = "models", depth: bool = False) -> Path | None:
    """The shipped ONNX model in ``models_dir`` taking depth (RGB-D) or not (RGB); None if absent.

    The default models by name first (:data:`DEFAULT_MODELS`: what the mapper service runs by default);
    else, among several, the name that mentions ``rgbd`` (for depth) or not, then the newest.
    """
    root = Path(models_dir)
    if not root.is_dir():
        return None
    canonical = root / DEFAULT_MODELS[bool(depth)]
    if canonical.is_file():
        return canonical
    found = []
    for p in sorted(root.glob("*.onnx")):
        try:
            if onnx_uses_depth(p) == depth:
                found.append(p)
        except Exception as e:  # a broken file is not a model
            log.warning("cannot read %s: %s", p, e)
    if not found:
        return None
    found.sort(key=lambda p: (("rgbd" in p.name.lower()) != depth, -p.stat().st_mtime))
    return found[0]


class VgfMethod(MappingMethod):
    """VGF-Net through the mapper's own fusion core (:class:`services.mapper.fusion.Fuser`).

    Args:
        onnx_path: the exported model, run with onnxruntime (loaded once, reused across episodes);
        backend: or any :class:`services.mapper.backends.Backend` (tests, the torch fallback);
        cell: window cell size in metres (default: the model's, :data:`common.window.DEFAULT_WINDOW`'s
            2 m, whatever the episode's map resolution); the window has the model's ``W`` cells (20 when
            the backend does not say). The window is cut from and written back to a map of another cell
            size (:func:`common.window.cut_window_any`); an episode whose map resolution the window
            cannot be cut from (:data:`common.window.MAP_RES_RANGE`) is refused in :meth:`reset`
            (:class:`common.window.UnsupportedResolution`).
    """

    learned = True

    def __init__(
        self,
        onnx_path: str | Path | None = None,
        threads: int = 1,
        cell: float | None = None,
        name: str | None = None,
        backend: Backend | None = None,
        fusion: FusionParams | None = None,
    ) -> None:
        if backend is None:
            if onnx_path is None:
                raise ValueError("VgfMethod needs an ONNX file or a backend")
            backend = OrtBackend(Path(onnx_path), threads=threads)
        self.path = Path(onnx_path) if onnx_path is not None else None
        self.backend = backend
        self.name = name or ("vgf_rgbd" if backend.uses_depth else "vgf_rgb")
        self.needs = frozenset({"rgb", "keypoints", *(("depth",) if backend.uses_depth else ())})
        self.cell = cell
        self.fusion = fusion or FusionParams()
        """The mapper's fusion (``blend``, ``kp_floor``, ...); its ``window`` is replaced by the model's."""

    @classmethod
    def build(cls, name: str, opts: MethodOptions, **kwargs: Any) -> VgfMethod:
        """With the model ``opts.model``, or the shipped one in ``opts.models_dir`` taking depth
        (``kwargs["depth"]``) or not; FileNotFoundError when there is none."""
        depth = bool(kwargs["depth"])
        path = Path(opts.model) if opts.model else find_model(opts.models_dir, depth=depth)
        if path is None or not path.is_file():
            raise FileNotFoundError(
                f"{name}: no {'RGB-D' if depth else 'RGB'} ONNX model in {opts.models_dir}"
            )
        return cls(path, threads=opts.threads, name=name, fusion=opts.fusion, cell=opts.cell)

    def reset(self, episode: Episode) -> None:
        spec = WindowSpec(
            size=self.backend.window or DEFAULT_WINDOW.size, cell=self.cell or DEFAULT_WINDOW.cell
        )
        try:
            check_map_res(episode.res, spec)
        except UnsupportedResolution as e:
            raise UnsupportedResolution(f"{self.name} refuses the episode's map: {e}") from e
        gmap = GridMap.from_prior(episode.prior, episode.origin, episode.res)
        self.fuser = Fuser(
            gmap,
            dataclasses.replace(self.fusion, window=spec),
            n_keypoints=self.backend.n_keypoints or 50,
            uses_depth=self.backend.uses_depth,
        )

    @property
    def belief(self) -> np.ndarray:
        return self.fuser.map.heights

    def observe(self, obs: Observation) -> tuple[int, int, int, int] | None:
        assert obs.rgb is not None
        view = CameraView(obs.world_T_camera, tuple(obs.intrinsics), obs.rgb.shape[1], obs.rgb.shape[0])
        res = self.fuser.step(
            self.backend, obs.pose, obs.rgb, obs.kp_world, obs.kp_sigma, obs.depth, view=view
        )
        t = res.tile
        if t is None:
            return None
        return t.r0, t.r0 + t.heights.shape[0], t.c0, t.c0 + t.heights.shape[1]

    def close(self) -> None:
        self.backend.close()


REGISTRY: dict[str, tuple[type[MappingMethod], dict[str, Any]]] = {
    "true_map": (TrueMapMethod, {}),
    "prior": (PriorMethod, {}),
    "depth_true": (DepthProjection, {}),
    "depth_noisy": (DepthProjection, {"noise": DepthNoise()}),
    "kp_fusion": (KeypointFusion, {}),
    "kp_carve": (KeypointFusion, {"carve_sigma": FusionParams().carve_sigma}),
    "vgf_rgb": (VgfMethod, {"depth": False}),
    "vgf_rgbd": (VgfMethod, {"depth": True}),
}
"""Every mapping method of Table 3, in table order: name -> (class, arguments of its ``build``)."""
METHODS = tuple(REGISTRY)
"""The method names, in table order."""
LEARNED = tuple(name for name, (cls, _) in REGISTRY.items() if cls.learned)
"""The methods that need a trained model (``vgf_rgb``, ``vgf_rgbd``)."""


def make_method(
    name: str,
    models_dir: str | Path = "models",
    model: str | Path | None = None,
    threads: int = 1,
    fusion: FusionParams | None = None,
    cell: float | None = None,
) -> MappingMethod:
    """Build a method of :data:`REGISTRY` by name. ``vgf_*`` need an ONNX file (``model`` or found in
    ``models_dir``); a missing model raises ``FileNotFoundError``; ``fusion`` is their
    :class:`services.mapper.fusion.FusionParams` (default: the mapper's) and ``cell`` their model's
    window cell in metres (default 2 m)."""
    if name not in REGISTRY:
        raise ValueError(f"unknown mapping method {name!r}; choose one of {METHODS}")
    cls, kwargs = REGISTRY[name]
    return cls.build(name, MethodOptions(models_dir, model, threads, fusion, cell), **kwargs)


__all__ = [
    "LEARNED",
    "METHODS",
    "REGISTRY",
    "DepthNoise",
    "DepthProjection",
    "KeypointFusion",
    "MappingMethod",
    "MethodOptions",
    "PriorMethod",
    "TrueMapMethod",
    "VgfMethod",
    "find_model",
    "make_method",
    "onnx_uses_depth",
]
