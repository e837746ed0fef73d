"""Rays through the grid: free-space bounds of keypoint rays, and the FreeSpace evidence of a map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.mapper.raycast import FreeSpace, _ray_bounds_py, ray_bounds
from services.mapper.raycast import keypoint_carve as carve_box

RES = 2.0


def keypoint_carve(camera, points, sigma, origin, res, shape, n_sigma) -> np.ndarray:
    """The bounds of :func:`services.mapper.raycast.keypoint_carve` on the whole grid (+inf elsewhere)."""
    U = np.full(shape, np.inf)
    got = carve_box(camera, points, sigma, origin, res, shape, n_sigma)
    if got is not None:
        sub, (r0, r1, c0, c1) = got
        U[r0:r1, c0:c1] = sub
    return U


def test_keypoint_ray_bounds_follow_the_ray_and_stop_short_of_the_point():
    # camera 10 m up over x = 1, a ground point 20 m east: the ray descends 0.5 m per metre east
    cam = np.array([1.0, 1.0, 10.0])
    pt = np.array([[21.0, 1.0, 0.0]])
    U = keypoint_carve(cam, pt, np.array([0.5]), (0.0, 0.0), RES, (4, 16), n_sigma=2.0)
    rng = math.hypot(20.0, 10.0)
    free = rng - 2.0 * 0.5 - RES  # sampled up to one cell before range - n_sigma * sigma
    x_end = 1.0 + free * 20.0 / rng
    for c in range(16):
        lo, hi = 2.0 * c, 2.0 * c + 2.0
        if hi <= x_end - 1.0:  # a cell the ray crossed whole: bounded by the ray over the cell
            ray = lambda x: 10.0 - 0.5 * (x - 1.0)  # noqa: E731
            assert ray(min(hi, x_end)) - 1e-9 <= U[0, c] <= ray(max(lo, 1.0)) + 0.5, c
        if lo >= x_end:
            assert U[0, c] == np.inf, c  # at and past the point: nothing
    assert np.all(U[1:] == np.inf)  # other rows untouched
    # the bounds come on the box of cells around the camera and the point only
    _, box = carve_box(cam, pt, np.array([0.5]), (0.0, 0.0), RES, (4, 16), 2.0)
    assert box == (0, 2, 0, 12)
    assert np.all(U[:, 12:] == np.inf) and np.all(U[2:] == np.inf)
    # a point closer than its uncertainty carves nothing; NaN points and sigmas are skipped
    near = keypoint_carve(cam, np.array([[2.0, 1.0, 9.0]]), np.array([1.0]), (0.0, 0.0), RES, (4, 16), 3.0)
    assert np.all(near == np.inf)
    bad = keypoint_carve(
        cam,
        np.array([[np.nan, 1.0, 0.0], [21.0, 1.0, 0.0]]),
        np.array([0.5, np.nan]),
        (0.0, 0.0),
        RES,
        (4, 16),
        2.0,
    )
    assert np.all(bad == np.inf)
    with pytest.raises(ValueError, match="sigma"):
        keypoint_carve(cam, pt, np.array([0.5, 0.5]), (0.0, 0.0), RES, (4, 16), 2.0)


def test_upward_and_unbounded_rays_terminate():
    # rays that never reach the ground: an upward keypoint ray, and a hit-less ray of infinite range
    cam = np.array([1.0, 1.0, 10.0])
    U = keypoint_carve(cam, np.array([[30.0, 1.0, 40.0]]), None, (0.0, 0.0), RES, (4, 16), 1.0)
    assert np.isfinite(U[0, 1:5]).all() and np.all(U[0, 1:5] > 10.0)
    d = np.array([[1.0, 0.0, 0.2]])
    L, Uf = ray_bounds(
        cam, d, np.ones(1), np.zeros(1, np.bool_), np.ones(1), 0.0, 0.0, RES, 4, 16, np.inf, np.inf
    )
    assert np.all(np.isinf(L)) and np.all(np.isinf(Uf))


def test_numba_and_python_kernels_agree():
    rng = np.random.default_rng(3)
    o = np.array([20.0, 20.0, 15.0])
    d = rng.normal(size=(40, 3))
    d[:, 2] = -np.abs(d[:, 2])
    t = rng.uniform(2, 30, 40)
    hit = rng.uniform(size=40) < 0.7
    rng_m = t * np.linalg.norm(d, axis=1)
    args = (o, d, t, hit, rng_m, 0.0, 0.0, RES, 24, 24, 60.0, np.inf)
    for a, b in zip(ray_bounds(*args), _ray_bounds_py(*args), strict=True):
        np.testing.assert_allclose(a, b)


def test_free_space_bounds_a_cell_only_with_evidence_over_its_whole_neighbourhood():
    fs = FreeSpace((12, 12), (0.0, 0.0), RES)
    cam = np.array([1.0, 11.0, 10.0])
    # one ray east along row 5: a thin strip of evidence, no cell is bounded yet
    box = fs.add(cam, np.array([[23.0, 11.0, 0.0]]), np.array([0.1]), 2.0)
    assert box is not None
    assert np.isfinite(fs.evidence[5]).sum() >= 6
    assert np.all(fs.bound((0, 12, 0, 12)) == np.inf)
    # rays along rows 4 and 6 as well: the middle row's cells get the highest height of their 3 x 3
    fs.add(np.array([1.0, 9.0, 10.0]), np.array([[23.0, 9.0, 0.0]]), np.array([0.1]), 2.0)
    fs.add(np.array([1.0, 13.0, 10.0]), np.array([[23.0, 13.0, 0.0]]), np.array([0.1]), 2.0)
    b = fs.bound((0, 12, 0, 12))
    inner = np.isfinite(b)
    assert inner.any() and np.all(np.flatnonzero(inner.any(axis=1)) == [5])  # only row 5
    c = np.flatnonzero(inner[5])
    ev = fs.evidence
    for j in c:
        assert b[5, j] == pytest.approx(ev[4:7, j - 1 : j + 2].max())
        assert b[5, j] >= ev[5, j]  # never below the cell's own evidence
    # evidence only ever goes down
    before = fs.evidence.copy()
    fs.add(cam, np.array([[23.0, 11.0, 30.0]]), np.array([0.1]), 2.0)  # a higher ray over the same cells
    assert np.all(fs.evidence <= before)


def test_sub_cell_evidence_bounds_a_cell_once_rays_crossed_all_its_sub_cells():
    fs = FreeSpace((6, 6), (0.0, 0.0), RES, sub=4)
    assert fs.evidence.shape == (24, 24)
    # rays east along y = 4.25, 4.75, 5.25, 5.75: the four sub-cell rows of cell row 2
    for y in (4.25, 4.75, 5.25):
        fs.add(np.array([0.1, y, 3.0]), np.array([[11.9, y, 0.0]]), np.array([0.0]), 0.0)
    assert np.all(fs.bound((0, 6, 0, 6)) == np.inf)  # one sub-cell row of each cell still unseen
    box = fs.add(np.array([0.1, 5.75, 3.0]), np.array([[11.9, 5.75, 0.0]]), np.array([0.0]), 0.0)
    assert box is not None and box[0] <= 2 < box[1]
    b = fs.bound((0, 6, 0, 6))
    assert np.all(np.flatnonzero(np.isfinite(b).any(axis=1)) == [2])
    for j in np.flatnonzero(np.isfinite(b[2])):
        assert b[2, j] == pytest.approx(fs.evidence[8:12, 4 * j : 4 * j + 4].max())
    assert FreeSpace.for_map((6, 6), (0.0, 0.0), RES).sub == 4
    assert FreeSpace.for_map((6, 6), (0.0, 0.0), 0.25).sub == 1  # a fine indoor map: 3 x 3 rule only


@pytest.mark.parametrize("sub", [1, 4])
def test_free_space_never_cuts_a_true_building_where_single_rays_do(sub):
    """Exact keypoints on a rendered scene whose buildings do not line up with the 2 m cells: the raw
    per-ray bounds cut partly built cells (a ray along the street half), the FreeSpace bounds never do
    (the 3 x 3 rule of whole cells, and the rule of 0.5 m sub-cells, the scene's own resolution)."""
    from pipeline import keypoints as E
    from sim import render
    from sim.kinematics import Body, Kinematics
    from tests.sim.scenes import box_city

    boxes = [(31.3, 43.1, 9.5, 30.7, 12.0), (55.5, 61.1, 40.3, 70.9, 9.0), (75.1, 93.7, 13.3, 37.9, 30.0)]
    city = box_city(128.0, 96.0, boxes)
    true = city.height_map()
    intr = render.camera_intrinsics(224, 224)
    exact = E.SimKeypoints(n=400, sigma_a=0.0, sigma_b=0.0)
    rng = np.random.default_rng(0)
    fs = FreeSpace(true.shape, (0.0, 0.0), RES, sub=sub)
    small = FreeSpace(true.shape, (0.0, 0.0), RES, sub=sub)
    small.BLOCK = 7  # many blocks, rays across their edges: the same evidence
    raw_cut = 0
    for k in range(12):
        body = Body(8.0 + 4.0 * (k % 4), 20.0 + 20.0 * (k // 4), 10.0, yaw=float(rng.uniform(-0.6, 0.6)))
        T = body.camera(Kinematics(pitch=math.radians(30)))
        depth = render.render(city, T, intr, 224, 224)[1]
        obs = E.Observation(0, 0, body.pose(), 10.0, T, intr)
        pts, sig = exact.sample(obs, depth, E.WindowSpec(30, RES), rng)
        U = keypoint_carve(T[:3, 3], pts, sig, (0.0, 0.0), RES, true.shape, 0.0)
        raw_cut += int(np.sum(U < true - 0.5))
        assert fs.add(T[:3, 3], pts, sig, 0.0) == small.add(T[:3, 3], pts, sig, 0.0)
    b = fs.bound((0, true.shape[0], 0, true.shape[1]))
    np.testing.assert_array_equal(small.evidence, fs.evidence)
    np.testing.assert_array_equal(small.bound((3, 40, 5, 50)), b[3:40, 5:50])
    assert len(small._blocks) > 4
    assert raw_cut > 0  # single rays do cut partly built cells
    assert np.isfinite(b).sum() > 50  # the neighbourhood rule still bounds many cells
    assert np.all(b >= true - 1e-3)
