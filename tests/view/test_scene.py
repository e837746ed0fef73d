"""The view's scene arrays: the height map as a mesh (pooling, triangles, colours), the flown path."""

from __future__ import annotations

import numpy as np
import pytest

from services.view.scene import (
    UNKNOWN_RGB,
    FlownPath,
    chunk_boxes,
    chunks_touching,
    grid_arrays,
    grid_triangles,
    height_colors,
    height_mesh,
    pool_max,
)


def test_pool_max_keeps_the_highest_cell_of_each_block_and_bounds_the_count():
    rng = np.random.default_rng(3)
    h = rng.uniform(0, 10, (101, 67)).astype(np.float32)
    h[50, 33] = 99.0  # one tall thin obstacle
    h[:10, :10] = np.nan
    pooled, k = pool_max(h, 400)
    assert k == 5 and pooled.shape == (21, 14)  # 21 * 14 = 294 <= 400 blocks; k = 4 makes 26 * 17 = 442
    assert pool_max(h, 442)[1] == 4
    assert np.nanmax(pooled) == 99.0  # an obstacle never vanishes from the picture
    np.testing.assert_array_equal(pooled[2, 2], np.nanmax(h[10:15, 10:15]))
    np.testing.assert_array_equal(pooled[20, 13], np.nanmax(h[100:, 65:]))  # the partial last block
    assert np.isnan(pooled[1, 1]) and np.isfinite(pooled[0, 2])  # NaN only where the whole block is
    same, one = pool_max(h, h.size)
    assert one == 1 and same is h


def test_grid_triangles_cover_each_block_of_four_known_cells_counter_clockwise():
    known = np.ones((3, 4), bool)
    known[0, 0] = False
    tri = grid_triangles(known)
    assert tri.shape == (2 * (2 * 3 - 1), 3)  # 6 blocks, one has an unknown corner
    assert 0 not in tri  # the unknown cell's vertex is in no triangle
    r, c = np.divmod(tri.astype(int), 4)
    xy = np.stack([c, r], -1).astype(float)  # x east = column, y north = row
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    assert (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0).all()  # counter-clockwise: normals up
    assert grid_triangles(np.ones((1, 5), bool)).shape == (0, 3)


def test_height_mesh_vertices_are_the_cell_centres_at_their_heights():
    h = np.array([[0.0, 1.0, 2.0], [3.0, np.nan, 5.0]], np.float32)
    m = height_mesh(h, 100.0, 200.0, 2.0)
    assert m.block == 1 and m.positions.shape == (6, 3)
    np.testing.assert_allclose(m.positions[0], [101.0, 201.0, 0.0])
    np.testing.assert_allclose(m.positions[5], [105.0, 203.0, 5.0])  # row 1 (north), column 2
    assert m.positions[4, 2] == 0.0 and tuple(m.colors[4]) == UNKNOWN_RGB  # unknown: z 0, grey
    assert m.triangles.shape == (0, 3)  # no block of four known cells
    np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1.0, rtol=1e-5)
    flat = height_mesh(np.full((4, 4), 7.0, np.float32), 0.0, 0.0, 1.0)
    np.testing.assert_allclose(flat.normals, np.tile([0.0, 0.0, 1.0], (16, 1)), atol=1e-6)
    big = height_mesh(np.zeros((300, 300), np.float32), 0.0, 0.0, 2.0, max_cells=10000)
    assert big.positions.shape[0] <= 10000 and big.block == 3
    np.testing.assert_allclose(big.positions[0, :2], [3.0, 3.0])  # a 6 m block's centre


def test_height_colors_run_from_dark_to_yellow_and_grey_unknown():
    c = height_colors(np.array([0.0, 10.0, 20.0, np.nan, 50.0]), top=20.0)
    assert tuple(c[0]) == (68, 1, 84) and tuple(c[2]) == (253, 231, 37) and tuple(c[4]) == (253, 231, 37)
    assert tuple(c[3]) == UNKNOWN_RGB and c.dtype == np.uint8


def test_flown_path_skips_hovering_and_stays_bounded():
    p = FlownPath(min_step_m=0.5, max_points=100)
    assert p.add(0.0, 0.0, 20.0) and not p.add(0.1, 0.1, 20.0) and p.add(0.6, 0.0, 20.0)
    assert len(p) == 2
    for i in range(1000):
        p.add(float(i), 0.0, 20.0)
    assert len(p) <= 100
    pts = p.array()
    assert pts.shape[1] == 3 and pts[-1, 0] == 999.0 and pts[0, 0] == 0.0  # newest kept, start kept
    assert (np.diff(pts[:, 0]) > 0).all()  # still in flight order
    with pytest.raises(ValueError):
        FlownPath(min_step_m=-1)


def test_chunks_share_their_edges_and_a_change_touches_its_neighbours_only():
    boxes = chunk_boxes((12, 16), 4)
    assert len(boxes) == 3 * 4
    assert boxes[(0, 0)] == (0, 5, 0, 5) and boxes[(2, 3)] == (8, 12, 12, 16)  # one shared row, column
    quads = sum((b - a - 1) * (d - c - 1) for a, b, c, d in boxes.values())
    assert quads == 11 * 15  # every 2 x 2 block of vertices in exactly one chunk
    assert chunks_touching(boxes, (1, 3), (1, 3)) == [(0, 0)]
    assert sorted(chunks_touching(boxes, (4, 5), (4, 5))) == [(0, 0), (0, 1), (1, 0), (1, 1)]  # a corner
    assert chunk_boxes((1, 1), 64) == {(0, 0): (0, 1, 0, 1)}
    arrays = grid_arrays(np.arange(12 * 16, dtype=np.float32).reshape(12, 16), 0.0, 0.0, 1.0)
    part = arrays.mesh(boxes[(1, 2)])
    np.testing.assert_allclose(part.positions[0], [8.5, 4.5, 4 * 16 + 8])  # row 4, column 8
    assert part.triangles.shape == (2 * 4 * 4, 3)
