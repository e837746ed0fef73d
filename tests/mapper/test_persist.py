"""Saved maps: round trip, atomic replace, bad files skipped; prior files."""

from __future__ import annotations

import os

import numpy as np
import pytest

import services.mapper.persist as persist
from services.mapper.fusion import GridMap
from services.mapper.persist import MapStore, load_map, load_prior_file, save_map


def _map() -> GridMap:
    rng = np.random.default_rng(0)
    h = rng.uniform(0, 50, (12, 17)).astype(np.float32)
    h[3, :] = np.nan
    m = GridMap.from_prior(h, (-10.0, 25.0), 2.0)
    m.weight[:] = rng.uniform(0, 4, m.shape)
    m.count[:] = rng.integers(0, 9, m.shape)
    m.version = 42
    return m


def test_round_trip_keeps_everything(tmp_path):
    m = _map()
    save_map(tmp_path / "d1.npz", m, "d1", weight_cap=4.0)
    drone, back = load_map(tmp_path / "d1.npz")
    assert drone == "d1"
    np.testing.assert_array_equal(back.heights, m.heights)
    np.testing.assert_array_equal(back.weight, m.weight)
    np.testing.assert_array_equal(back.count, m.count)
    assert (back.origin, back.res, back.version, back.prior_digest) == (m.origin, m.res, 42, m.prior_digest)
    with np.load(tmp_path / "d1.npz") as z:  # readable by anyone with numpy
        np.testing.assert_allclose(z["confidence"], np.clip(m.weight / 4.0, 0, 1))


def test_a_failed_write_leaves_the_previous_save(tmp_path, monkeypatch):
    m = _map()
    target = tmp_path / "d1.npz"
    save_map(target, m, "d1")
    m2 = m.copy()
    m2.version = 43

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(persist.os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        save_map(target, m2, "d1")
    assert load_map(target)[1].version == 42
    assert os.listdir(tmp_path) == ["d1.npz"]  # the temporary file is gone


def test_store_skips_bad_files(tmp_path):
    store = MapStore(tmp_path / "state")
    store.save("d1", _map())
    (store.folder / "junk.npz").write_bytes(b"not a zip")
    save_map(store.folder / "d2.npz", _map(), "d3")  # holds another drone
    (store.folder / ".d1.npz.123.tmp").write_bytes(b"torn")  # a temp file left by a crash
    maps, problems = store.load_all()
    assert list(maps) == ["d1"]
    assert len(problems) == 2 and any("junk" in p for p in problems) and any("d3" in p for p in problems)
    with pytest.raises(ValueError, match="file"):
        store.path_for("../x")


def test_load_prior_file_npz(tmp_path):
    h = np.full((5, 6), 3.0, np.float32)
    h[0, 0] = np.nan
    np.savez(tmp_path / "p.npz", heights=h, origin=np.array([1.0, 2.0]), res=np.float64(2.0))
    m = load_prior_file(tmp_path / "p.npz", prior_weight=2.0)
    assert m.origin == (1.0, 2.0) and m.res == 2.0 and m.weight[1, 1] == 2.0 and m.weight[0, 0] == 0
    np.savez(tmp_path / "q.npz", heights=h, x0=1.0, y0=2.0, res=2.0, confidence=np.full(h.shape, 0.5))
    assert load_prior_file(tmp_path / "q.npz").weight[1, 1] == pytest.approx(0.5)
    np.savez(tmp_path / "bad.npz", heights=h)
    with pytest.raises(ValueError, match="origin"):
        load_prior_file(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError):
        load_prior_file(tmp_path / "none.npz")


def test_unpack_raster_accepts_the_common_shapes():
    h = np.zeros((2, 3))
    assert persist._unpack_raster((h, (1.0, 2.0), 0.5))[1:] == ((1.0, 2.0), 0.5)
    assert persist._unpack_raster({"heights": h, "x0": 1.0, "y0": 2.0, "res": 0.5})[1:] == ((1.0, 2.0), 0.5)
    with pytest.raises(ValueError, match="heights"):
        persist._unpack_raster({"res": 1.0})
