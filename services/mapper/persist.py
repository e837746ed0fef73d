"""Saving and loading the mapper's maps, and reading prior maps from files.

Saved map format (one ``<drone>.npz`` per drone in the state folder, numpy ``savez``):

=============== ================= ===========================================================
key             dtype, shape      meaning
=============== ================= ===========================================================
``format``      int64 ()          :data:`FORMAT_VERSION`
``drone_id``    str ()            the drone
``heights``     float32 (H, W)    metres, NaN unknown
``weight``      float32 (H, W)    blending weight (``services.mapper.fusion``)
``confidence``  float32 (H, W)    ``weight / weight_cap`` in [0, 1] (for readers outside the mapper)
``count``       int32 (H, W)      observations per cell
``origin``      float64 (2,)      x0, y0 metres
``res``         float64 ()        cell size, metres
``version``     int64 ()          map version
``prior_digest`` str ()           digest of the prior the map started from
``crs``         str ()            the map's CRS (``EPSG:<code>`` or WKT; "" none). Optional: maps
                                  saved before it existed load with no CRS
=============== ================= ===========================================================

The folder holds at most :attr:`MapStore.max_maps` maps: saving one more deletes the oldest (by file
modification time, i.e. the drone whose map changed longest ago), and :meth:`MapStore.load_all` reads
only the newest ``max_maps``, so saved maps never fill the disk and never crowd out new drones.

Writes are atomic: the file is written beside its target under a temporary name, flushed to disk
(``fsync``) and moved over the target with ``os.replace``, so a crash (even SIGKILL) at any moment
leaves either the previous save or the new one, never a torn file.

Prior files (:func:`load_prior_file`): an ``.npz`` with ``heights`` (float (H, W), NaN unknown),
``origin`` (x0, y0) or ``x0``/``y0``, ``res`` and optionally ``confidence`` and ``crs`` (str); or a
GeoTIFF read with :func:`common.geotiff.read_geotiff`, whose CRS the map keeps.
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from common.geotiff import read_geotiff
from services.mapper.gridmap import GridMap

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
SUFFIX = ".npz"
DEFAULT_MAX_MAPS = 64
"""Most saved maps a :class:`MapStore` keeps by default (the mapper's ``max_drones`` default)."""


def save_map(path: str | Path, gmap: GridMap, drone_id: str = "", weight_cap: float = 1.0) -> None:
    """Write a map atomically (temporary file + fsync + ``os.replace``).

    Args:
        path: target ``.npz`` file; its folder must exist.
        gmap: the map (read here; take a copy under the drone's lock first when it is live).
        drone_id: stored beside the map.
        weight_cap: the fusion cap, to store ``confidence``.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(
                fh,
                format=np.int64(FORMAT_VERSION),
                drone_id=np.array(drone_id),
                heights=gmap.heights,
                weight=gmap.weight,
                confidence=gmap.confidence(weight_cap),
                count=gmap.count,
                origin=np.asarray(gmap.origin, np.float64),
                res=np.float64(gmap.res),
                version=np.int64(gmap.version),
                prior_digest=np.array(gmap.prior_digest),
                crs=np.array(gmap.crs),
                epoch=np.int64(gmap.epoch),
            )
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    try:
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. platforms without directory fds
        return
    try:
        os.fsync(dfd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(dfd)


def load_map(path: str | Path) -> tuple[str, GridMap]:
    """Read a map written by :func:`save_map`: ``(drone_id, map)``.

    Raises:
        ValueError: the file is not a saved map (wrong format, missing keys, bad shapes).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            fmt = int(z["format"])
            if fmt != FORMAT_VERSION:
                raise ValueError(f"{path}: unsupported map format {fmt} (supported: {FORMAT_VERSION})")
            origin = z["origin"].astype(np.float64)
            gmap = GridMap(
                heights=z["heights"],
                weight=z["weight"],
                count=z["count"],
                origin=(float(origin[0]), float(origin[1])),
                res=float(z["res"]),
                version=int(z["version"]),
                prior_digest=str(z["prior_digest"]),
                crs=str(z["crs"]) if "crs" in z.files else "",
                epoch=int(z["epoch"]) if "epoch" in z.files else 0,
            )
            return str(z["drone_id"]), gmap
    except (KeyError, OSError, EOFError, ValueError) as e:
        if str(e).startswith(str(path)):
            raise
        raise ValueError(f"{path}: not a saved map ({type(e).__name__}: {e})") from e


class MapStore:
    """A folder of saved maps, one ``<drone>.npz`` per drone, at most ``max_maps`` of them.

    Args:
        folder: created when missing.
        weight_cap: the fusion cap (to store ``confidence``).
        max_maps: most maps kept; saving beyond it deletes the oldest files (by modification time),
            counted in :attr:`evicted` and logged. :meth:`load_all` reads only the newest ``max_maps``.
    """

    def __init__(self, folder: str | Path, weight_cap: float = 1.0, max_maps: int = DEFAULT_MAX_MAPS) -> None:
        if int(max_maps) < 1:
            raise ValueError(f"MapStore max_maps must be >= 1, got {max_maps}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.weight_cap = weight_cap
        self.max_maps = int(max_maps)
        self.evicted = 0
        """Saved maps deleted because the store was full (oldest first)."""

    def path_for(self, drone_id: str) -> Path:
        if "/" in drone_id or drone_id.startswith("."):
            raise ValueError(f"drone id {drone_id!r} cannot name a file")
        return self.folder / f"{drone_id}{SUFFIX}"

    def saved_files(self) -> list[Path]:
        """The saved-map files, oldest first (modification time, then name); temporary files excluded."""
        stamped: list[tuple[int, str, Path]] = []
        for p in self.folder.glob(f"*{SUFFIX}"):
            if p.name.startswith("."):
                continue
            try:
                stamped.append((p.stat().st_mtime_ns, p.name, p))
            except FileNotFoundError:  # removed meanwhile
                continue
        return [p for _, _, p in sorted(stamped)]

    def save(self, drone_id: str, gmap: GridMap) -> Path:
        """Save a drone's map (atomically), then delete the oldest maps beyond ``max_maps``."""
        p = self.path_for(drone_id)
        save_map(p, gmap, drone_id, self.weight_cap)
        self.evict(keep=p)
        return p

    def evict(self, keep: Path | None = None) -> list[str]:
        """Delete the oldest saved maps until at most ``max_maps`` remain (never ``keep``); their drones."""
        files = [p for p in self.saved_files() if p != keep]
        excess = len(files) + (keep is not None) - self.max_maps
        gone: list[str] = []
        for p in files[: max(excess, 0)]:
            try:
                p.unlink()
            except FileNotFoundError:
                continue
            except OSError as e:
                log.error("could not delete the old saved map %s: %r", p, e)
                continue
            self.evicted += 1
            gone.append(p.stem)
        if gone:
            log.warning(
                "deleted %d oldest saved map(s) (at most %d kept): %s",
                len(gone),
                self.max_maps,
                ", ".join(gone),
            )
        return gone

    def load_all(self) -> tuple[dict[str, GridMap], list[str]]:
        """The newest ``max_maps`` saved maps: ``({drone_id: map}, [problems])``.

        The dict is ordered oldest first (by file modification time), so a caller that installs the maps
        in order leaves the newest as the most recent. Unreadable files are reported and skipped;
        older files beyond ``max_maps`` are not read (logged) and go at the next :meth:`save`.
        """
        maps: dict[str, GridMap] = {}
        problems: list[str] = []
        files = self.saved_files()
        older, files = files[: max(len(files) - self.max_maps, 0)], files[-self.max_maps :]
        if older:
            log.warning(
                "%d saved map(s) older than the newest %d not loaded: %s",
                len(older),
                self.max_maps,
                ", ".join(p.stem for p in older),
            )
        for p in files:
            try:
                drone, gmap = load_map(p)
            except ValueError as e:
                problems.append(str(e))
                continue
            if drone != p.stem:
                problems.append(f"{p}: holds drone {drone!r}, expected {p.stem!r}")
                continue
            maps[drone] = gmap
        return maps, problems


def load_prior_file(path: str | Path, prior_weight: float = 1.0) -> GridMap:
    """A prior map from an ``.npz`` (module docstring) or a GeoTIFF (``common.geotiff``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"prior file not found: {path}")
    if path.suffix.lower() in (".tif", ".tiff"):
        return _load_geotiff(path, prior_weight)
    with np.load(path, allow_pickle=False) as z:
        if "heights" not in z:
            raise ValueError(f"{path}: prior npz needs 'heights' (has {sorted(z.files)})")
        if "origin" in z:
            o = z["origin"].astype(np.float64).reshape(-1)
            origin = (float(o[0]), float(o[1]))
        elif "x0" in z and "y0" in z:
            origin = (float(z["x0"]), float(z["y0"]))
        else:
            raise ValueError(f"{path}: prior npz needs 'origin' or 'x0'/'y0'")
        if "res" not in z:
            raise ValueError(f"{path}: prior npz needs 'res'")
        conf = z["confidence"] if "confidence" in z else None
        crs = str(z["crs"]) if "crs" in z else ""
        return GridMap.from_prior(z["heights"], origin, float(z["res"]), prior_weight, conf, crs=crs)


def _load_geotiff(path: Path, prior_weight: float) -> GridMap:
    g = read_geotiff(str(path))
    return GridMap.from_prior(g.heights, g.origin, g.res, prior_weight, crs=g.crs)
