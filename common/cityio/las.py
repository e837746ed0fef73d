"""LAS / LAZ point clouds -> :class:`common.cityio.CityRaster`.

* Input: one file, a list of files, or a folder (every ``*.las`` / ``*.laz`` in it): tiles are merged
  into one grid. Read with laspy (``lazrs`` for LAZ).
* CRS: from the header (OGC WKT VLR or GeoTIFF keys) via laspy/pyproj; every file must have the same.
  Coordinates in feet (or any non-metre unit of the CRS) are converted to metres, vertically too (by the
  vertical CRS when the file has one, else by the horizontal unit); the CRS kept is the source's
  (``EPSG:<code>`` or its WKT) and a note says the grid is in metres, not in its units.
* Rasterising on ``res`` metres: the DSM is the highest point of each cell (noise classes 7 and 18
  left out); the DTM the mean of the ground points (class 2) per cell, holes filled by linear
  interpolation between ground cells (scipy ``griddata``) and nearest ground cell outside their hull;
  height above ground = DSM - DTM, clipped at 0. Cells without any point are NaN.
* Labels from the class of each cell's highest point where the file has building, vegetation or water
  classes (6 building, 3-5 vegetation, 9 water; other points above
  :data:`common.cityio.labels.VEGETATION_MIN_M` vegetation); else the height rule of
  :mod:`common.cityio.labels`. Buildings: one instance per connected part of building cells (8-connected),
  or per footprint when ``footprints`` (GeoJSON) is given.
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
from pyproj import CRS
from rasterio.transform import Affine
from scipy import ndimage
from scipy.interpolate import griddata

from common.cityio import BUILDING, GROUND, VEGETATION, WATER, CityImportError, CityRaster
from common.cityio.labels import VEGETATION_MIN_M, label_heights
from common.cityio.rasters import footprint_ids
from common.geotiff import crs_string

GROUND_CLASS = 2
NOISE_CLASSES = (7, 18)
BUILDING_CLASSES = (6,)
VEGETATION_CLASSES = (3, 4, 5)
WATER_CLASSES = (9,)


def las_paths(path: str | Path | list[str | Path]) -> list[Path]:
    """The files of ``path``: itself, the list, or a folder's ``*.las``/``*.laz`` (sorted)."""
    if isinstance(path, (list, tuple)):
        paths = [Path(p) for p in path]
    elif Path(path).is_dir():
        paths = sorted(p for p in Path(path).iterdir() if p.suffix.lower() in (".las", ".laz"))
        if not paths:
            raise CityImportError(f"{path}: no .las/.laz file in this folder")
    else:
        paths = [Path(path)]
    for p in paths:
        if not p.exists():
            raise CityImportError(f"{p}: no such file")
    if not paths:
        raise CityImportError("no LAS/LAZ file given")
    return paths


def _crs_of(header: laspy.LasHeader, p: Path) -> CRS | None:
    try:
        return header.parse_crs()
    except Exception as e:  # laspy raises several kinds for malformed keys
        raise CityImportError(f"{p}: the CRS in the header cannot be read ({e})") from e


def _units(crs: CRS) -> tuple[float, float, str]:
    """(horizontal, vertical) metres per unit of ``crs`` and the horizontal unit's name."""
    axis = crs.axis_info[0]
    h = float(axis.unit_conversion_factor or 1.0)
    v = h
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if sub.is_vertical and sub.axis_info:
                v = float(sub.axis_info[0].unit_conversion_factor or 1.0)
    return h, v, axis.unit_name


def _read(paths: list[Path], allow_no_crs: bool) -> tuple[np.ndarray, np.ndarray, CRS | None]:
    """(xyz float64 (N, 3) source units, classification uint8 (N,), the CRS)."""
    xyz, cls, crs = [], [], None
    for i, p in enumerate(paths):
        try:
            las = laspy.read(p)
        except Exception as e:  # laspy.errors.LaspyException and I/O errors
            raise CityImportError(f"{p}: not a readable LAS/LAZ file ({e})") from e
        c = _crs_of(las.header, p)
        if c is None and not allow_no_crs:
            raise CityImportError(
                f"{p}: no CRS in the header (pass allow_no_crs=True to take x, y, z as metres)"
            )
        if i == 0:
            crs = c
        elif (c is None) != (crs is None) or (c is not None and not c.equals(crs)):
            raise CityImportError(f"{p}: its CRS differs from {paths[0]}'s")
        if len(las.points) == 0:
            continue
        xyz.append(np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1))
        cls.append(np.asarray(las.classification, dtype=np.uint8))
    if not xyz:
        raise CityImportError(f"{', '.join(map(str, paths))}: no points")
    return np.concatenate(xyz), np.concatenate(cls), crs


def _fill(dtm: np.ndarray) -> np.ndarray:
    """NaN holes of ``dtm`` filled: linear between known cells, nearest outside their hull."""
    known = np.isfinite(dtm)
    if known.all():
        return dtm
    rr, cc = np.nonzero(known)
    hr, hc = np.nonzero(~known)
    pts, vals = np.stack([rr, cc], 1), dtm[known]
    out = dtm.copy()
    if len(vals) >= 3:
        try:
            out[hr, hc] = griddata(pts, vals, (hr, hc), method="linear")
        except Exception:  # a degenerate (collinear) set of ground cells: nearest below
            pass
    still = ~np.isfinite(out)
    if still.any():
        sr, sc = np.nonzero(still)
        out[sr, sc] = griddata(pts, vals, (sr, sc), method="nearest")
    return out


def load_las(
    path: str | Path | list[str | Path],
    *,
    res: float = 1.0,
    footprints: str | Path | None = None,
    allow_no_crs: bool = False,
) -> CityRaster:
    """The city in one or several LAS/LAZ files (module doc) on a ``res``-metre grid.

    Raises :class:`CityImportError` for a file without CRS (unless ``allow_no_crs``), files whose CRS
    differ, no points, no ground points (class 2).
    """
    if not (res > 0):
        raise CityImportError(f"res must be > 0, got {res}")
    paths = las_paths(path)
    xyz, cls, crs = _read(paths, allow_no_crs)
    notes: list[str] = []
    fh = fv = 1.0
    if crs is None:
        notes.append("no CRS: coordinates taken as metres")
        crs_str = ""
    else:
        if not crs.is_projected:
            raise CityImportError(
                f"{paths[0]}: CRS {crs.name} is not projected (reproject the points to metres)"
            )
        fh, fv, unit = _units(crs)
        crs_str = crs_string(crs)
        if fh != 1.0 or fv != 1.0:
            notes.append(
                f"coordinates converted from {unit} to metres (x, y x{fh:g}, z x{fv:g}"
                + ("" if crs.is_compound else ": no vertical CRS, z taken in the horizontal unit")
                + f"); origin and res are metres, crs is the source's (in {unit})"
            )
        if crs.to_epsg() is None:
            notes.append(f"the CRS has no EPSG code: kept as WKT ({crs.name})")
    keep = ~np.isin(cls, NOISE_CLASSES)
    xyz, cls = xyz[keep] * np.array([fh, fh, fv]), cls[keep]
    if len(xyz) == 0:
        raise CityImportError(f"{paths[0]}: only noise points")
    ground = cls == GROUND_CLASS
    if not ground.any():
        raise CityImportError(
            f"{', '.join(map(str, paths))}: no ground points (class 2): cannot tell height above ground"
        )
    x0 = np.floor(xyz[:, 0].min() / res) * res
    y0 = np.floor(xyz[:, 1].min() / res) * res
    W = max(1, int(np.ceil((xyz[:, 0].max() - x0) / res)))
    H = max(1, int(np.ceil((xyz[:, 1].max() - y0) / res)))
    col = np.minimum(((xyz[:, 0] - x0) / res).astype(np.int64), W - 1)
    row = np.minimum(((xyz[:, 1] - y0) / res).astype(np.int64), H - 1)
    cell = row * W + col
    # DSM: the highest point per cell, and its class
    order = np.lexsort((xyz[:, 2], cell))
    cs = cell[order]
    last = np.r_[cs[1:] != cs[:-1], True]
    dsm = np.full(H * W, np.nan)
    top_cls = np.zeros(H * W, np.uint8)
    dsm[cs[last]] = xyz[order, 2][last]
    top_cls[cs[last]] = cls[order][last]
    n_g = np.bincount(cell[ground], minlength=H * W)
    s_g = np.bincount(cell[ground], weights=xyz[ground, 2], minlength=H * W)
    with np.errstate(invalid="ignore", divide="ignore"):
        dtm = np.where(n_g > 0, s_g / n_g, np.nan).reshape(H, W)
    holes = int((n_g == 0).sum())
    dtm = _fill(dtm)
    notes.append(
        f"DTM from class-2 points; {holes} of {H * W} cells without ground filled (linear, nearest outside)"
    )
    hag = np.maximum(dsm.reshape(H, W) - dtm, 0.0).astype(np.float32)
    top_cls = top_cls.reshape(H, W)
    present = set(np.unique(cls).tolist())
    if present & set(BUILDING_CLASSES + VEGETATION_CLASSES + WATER_CLASSES):
        hz = np.nan_to_num(hag, nan=0.0)
        labels = np.where(hz >= VEGETATION_MIN_M, VEGETATION, GROUND).astype(np.uint8)
        labels[np.isin(top_cls, VEGETATION_CLASSES) & (hz < VEGETATION_MIN_M)] = GROUND
        labels[np.isin(top_cls, WATER_CLASSES)] = WATER
        labels[np.isin(top_cls, BUILDING_CLASSES)] = BUILDING
        building_id, _ = ndimage.label(labels == BUILDING, structure=np.ones((3, 3)))
        notes.append("labels from point classes (6 building, 3-5 vegetation, 9 water)")
    else:
        labels, building_id = label_heights(hag, res)
        notes.append(f"no building/vegetation classes (only {sorted(present)}): labels from the height rule")
    if footprints is not None:
        top = y0 + H * res
        t = Affine(res / fh, 0.0, x0 / fh, 0.0, -res / fh, top / fh)  # the CRS's own units
        ids, note = footprint_ids(footprints, crs.to_wkt() if crs is not None else None, t, (H, W))
        ids = ids[::-1]
        if note:
            notes.append(note)
        labels = labels.copy()
        labels[(labels == BUILDING) & (ids == 0)] = VEGETATION
        labels[ids > 0] = BUILDING
        _, dense = np.unique(np.r_[0, ids.ravel()], return_inverse=True)
        building_id = dense[1:].reshape(H, W)
        notes.append(f"{int(building_id.max())} buildings from footprints")
    return CityRaster(
        hag=hag,
        labels=labels,
        building_id=building_id.astype(np.int32),
        origin=(float(x0), float(y0)),
        res=float(res),
        crs=crs_str,
        sources=[str(p) for p in paths],
        notes=notes,
    )
