"""Reading an ``.rrd`` back in tests: rows and component values per entity (rerun's chunk API)."""

from __future__ import annotations

import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader


def read_rrd(path: str | Path, complete: bool = True) -> dict[str, list[dict[str, Any]]]:
    """``{entity path: [row, ...]}`` of the file's recording, each row a dict of its columns (component
    columns as Python values, e.g. ``row["Points3D:positions"]`` a list of [x, y, z]; timelines as
    ints, ``time`` in nanoseconds); rows of one entity ordered by ``time`` (static rows first).

    ``complete``: the file must be finished (rerun's "no footer" warning fails); False reads a file
    still being written, up to its last complete message."""
    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    with warnings.catch_warnings():
        warnings.simplefilter("error" if complete else "ignore")
        reader = RrdReader(str(path))
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        table = {  # timestamps (ns) as ints: datetime has no nanoseconds
            name: (col.cast(pa.int64()) if pa.types.is_timestamp(col.type) else col).to_pylist()
            for name, col in zip(batch.schema.names, batch.columns)
        }
        n = batch.num_rows
        for i in range(n):
            rows[chunk.entity_path].append({name: table[name][i] for name in table})
    for rs in rows.values():
        rs.sort(key=lambda r: (r.get("time") is not None, r.get("time") or 0))
    return dict(rows)


def with_column(rows: list[dict[str, Any]], column: str) -> list[dict[str, Any]]:
    """The rows that hold ``column`` (a partial update holds only the fields it sets)."""
    return [r for r in rows if r.get(column) is not None]


MAP_PREFIX = "/world/map/"


def map_chunks(rows: dict[str, list[dict[str, Any]]]) -> dict[str, list[dict[str, Any]]]:
    """The rows of the map's chunk entities (``/world/map/<i>_<j>``)."""
    return {e: rs for e, rs in rows.items() if e.startswith(MAP_PREFIX)}


def map_updates(rows: dict[str, list[dict[str, Any]]]) -> list[int]:
    """The distinct ``time`` values of the map's chunk rows: one per mesh update of the view."""
    return sorted({r["time"] for rs in map_chunks(rows).values() for r in rs})


def map_heights(
    rows: dict[str, list[dict[str, Any]]], x0: float, y0: float, step: float, shape: tuple[int, int]
) -> np.ndarray:
    """float32 (h, w) vertex heights of the map as the viewer shows it last (each chunk's newest row,
    unless that is a clear), placed by their x, y (cell centres of ``step`` metres from the corner
    ``x0, y0``); NaN where no chunk has a vertex."""
    out = np.full(shape, np.nan, np.float32)
    for rs in map_chunks(rows).values():
        if rs[-1].get("Mesh3D:vertex_positions") is None:
            continue  # cleared (a chunk of an older grid)
        xyz = np.asarray(rs[-1]["Mesh3D:vertex_positions"])
        c = np.rint((xyz[:, 0] - x0) / step - 0.5).astype(int)
        r = np.rint((xyz[:, 1] - y0) / step - 0.5).astype(int)
        out[r, c] = xyz[:, 2]
    return out
