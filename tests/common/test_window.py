"""The window on maps of any resolution: cut (max of the finer cells) and write-back coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.window import (
    DEFAULT_WINDOW,
    MAP_RES_RANGE,
    UnsupportedResolution,
    WindowSpec,
    check_map_res,
    cut_window,
    cut_window_any,
    window_footprint,
    window_sampled_cells,
    window_to_map,
)

SIDE_M = 200.0  # map side, metres
XY = (100.0, 60.0)  # the drone, metres: a multiple of every map cell below


def _shape(res: float) -> tuple[int, int]:
    n = int(round(SIDE_M / res))
    return n, n


def test_check_map_res_takes_the_supported_range_and_the_windows_own_cell():
    assert check_map_res(2.0) == 2.0
    assert check_map_res(MAP_RES_RANGE[0]) == 0.5 and check_map_res(MAP_RES_RANGE[1]) == 5.0
    assert check_map_res(0.25, WindowSpec(20, 0.25)) == 0.25  # a map of the window's own cell
    for bad in (0.1, 0.49, 5.5, 0.0, -2.0, float("nan"), float("inf"), "x"):
        with pytest.raises(UnsupportedResolution, match=r"0\.5-5 m"):
            check_map_res(bad)
    assert issubclass(UnsupportedResolution, ValueError)
    with pytest.raises(UnsupportedResolution, match="0.1"):
        cut_window_any(np.zeros((10, 10), np.float32), (0.0, 0.0), 0.1, XY, 0.0, DEFAULT_WINDOW)


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 4, 2.0])
def test_same_resolution_is_the_nearest_cut_and_its_exact_inverse(yaw):
    rng = np.random.default_rng(1)
    heights = rng.uniform(0, 30, _shape(2.0)).astype(np.float32)
    spec = DEFAULT_WINDOW
    win = cut_window_any(heights, (0.0, 0.0), 2.0, XY, yaw, spec)
    np.testing.assert_array_equal(win, cut_window(heights, (0.0, 0.0), 2.0, XY, yaw, spec))
    out = rng.uniform(0, 30, (spec.size, spec.size)).astype(np.float32)
    rows, cols, vals = window_to_map(heights.shape, (0.0, 0.0), 2.0, XY, yaw, spec, out)
    r, c, i, j = window_sampled_cells(heights.shape, (0.0, 0.0), 2.0, XY, yaw, spec)
    np.testing.assert_array_equal(rows, r)
    np.testing.assert_array_equal(cols, c)
    np.testing.assert_array_equal(vals, out[i, j])


@pytest.mark.parametrize(
    ("res", "n_footprint"),
    [(1.0, 1600), (0.5, 6400), (4.0, 100)],  # a 20 x 2 m window = 40 m x 40 m
)
@pytest.mark.parametrize("yaw", [0.0, 0.4, math.pi / 4])
def test_write_back_covers_every_map_cell_under_the_window(res, n_footprint, yaw):
    """Every map cell whose centre lies under the window's footprint is written (~1,600 of ~1,600
    on a 1 m map), where the nearest-cell inverse wrote one in four (~400)."""
    spec, shape = DEFAULT_WINDOW, _shape(res)
    out = np.full((spec.size, spec.size), 7.0, np.float32)
    rows, cols, vals = window_to_map(shape, (0.0, 0.0), res, XY, yaw, spec, out)
    fr, fc, _, _ = window_footprint(shape, (0.0, 0.0), res, XY, yaw, spec)
    written = set(zip(rows.tolist(), cols.tolist(), strict=True))
    assert len(written) == rows.size  # one entry per map cell
    assert set(zip(fr.tolist(), fc.tolist(), strict=True)) <= written  # all of the footprint
    # the footprint is the window's 40 m x 40 m, up to the map cells on its rim (rotated)
    assert fr.size == pytest.approx(n_footprint, abs=2 * 40 / res)
    if res <= 2.0:
        assert rows.size == fr.size  # exactly the footprint
    else:
        assert rows.size <= fr.size * 1.5  # plus the edge cells that hold a window centre
    assert np.all(vals == 7.0)
    if yaw == 0.0:
        assert fr.size == n_footprint
    # the nearest-cell inverse reaches only one map cell per window cell: 400, a quarter at 1 m
    n_sampled = window_sampled_cells(shape, (0.0, 0.0), res, XY, yaw, spec)[0].size
    assert n_sampled <= spec.size**2
    if res < 2.0:
        assert n_sampled == spec.size**2 and rows.size >= 3.9 * n_sampled


def test_finer_map_cut_is_the_max_of_the_cells_under_each_window_cell():
    """A 1 m map max-pooled to 2 m (as the simulator's navigation maps are) gives the 2 m cut."""
    rng = np.random.default_rng(2)
    fine = rng.uniform(0, 30, _shape(1.0)).astype(np.float32)
    fine[rng.random(fine.shape) < 0.1] = np.nan  # unknown cells: the max of the known ones
    H, W = fine.shape
    blocks = fine.reshape(H // 2, 2, W // 2, 2).transpose(0, 2, 1, 3).reshape(H // 2, W // 2, 4)
    known = np.isfinite(blocks).any(axis=2)
    coarse = np.where(known, np.nanmax(np.where(np.isfinite(blocks), blocks, -np.inf), axis=2), np.nan)
    for yaw in (0.0, math.pi / 2, math.pi):  # axis-aligned: each window cell is one 2 x 2 block
        got = cut_window_any(fine, (0.0, 0.0), 1.0, XY, yaw, DEFAULT_WINDOW)
        want = cut_window(coarse.astype(np.float32), (0.0, 0.0), 2.0, XY, yaw, DEFAULT_WINDOW)
        np.testing.assert_array_equal(got, want)
    # a single 1 m wall cell makes its window cell a wall
    flat = np.zeros(_shape(1.0), np.float32)
    flat[70, 101] = 25.0  # 10-11 m ahead, 1-2 m right of the drone: window cell (5, 10)
    win = cut_window_any(flat, (0.0, 0.0), 1.0, XY, math.pi / 2, DEFAULT_WINDOW)
    assert win.max() == 25.0 and np.count_nonzero(win) == 1
    assert np.count_nonzero(cut_window(flat, (0.0, 0.0), 1.0, XY, math.pi / 2, DEFAULT_WINDOW)) == 0


@pytest.mark.parametrize("res", [1.0, 0.5, 4.0])
@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_flat_surface_cut_and_written_back_unchanged_is_the_identity(res, yaw):
    heights = np.full(_shape(res), 12.5, np.float32)
    spec = DEFAULT_WINDOW
    win = cut_window_any(heights, (0.0, 0.0), res, XY, yaw, spec)
    assert np.all(win == 12.5)
    rows, cols, vals = window_to_map(heights.shape, (0.0, 0.0), res, XY, yaw, spec, win)
    after = heights.copy()
    after[rows, cols] = vals
    np.testing.assert_array_equal(after, heights)


def test_coarser_map_cell_takes_the_max_of_its_window_cells_and_skips_unseen_ones():
    spec, res = DEFAULT_WINDOW, 4.0
    shape = _shape(res)
    out = np.full((spec.size, spec.size), 3.0, np.float32)
    out[4, 10] = 20.0  # one window cell of a 4 m map cell: 8-10 m ahead, 0-2 m right (yaw 90 deg)
    out[:, :2] = np.nan  # not seen
    rows, cols, vals = window_to_map(shape, (0.0, 0.0), res, XY, math.pi / 2, spec, out)
    got = dict(zip(zip(rows.tolist(), cols.tolist(), strict=True), vals.tolist(), strict=True))
    assert got[(int((XY[1] + 9) // res), int((XY[0] + 1) // res))] == 20.0
    assert sum(v == 20.0 for v in got.values()) == 1
    assert np.all(np.isfinite(vals))
    # the unseen left columns (2 window cells = 4 m to the drone's left edge) are not written
    assert cols.min() == int((XY[0] - 20 + 4) // res)
