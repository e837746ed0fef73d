import cv2
import numpy as np
import pytest

from sim import city as C
from sim import render as R
from tests.sim.scenes import box_city

BOX = (40.0, 50.0, 45.0, 55.0, 12.0)
"""One 12 m box building, x 40-50 m, y 45-55 m, on a 100 m x 100 m ground."""


def _analytic_depth(o, d, box):
    """z-depth of the first hit with the box (AABB) or the ground plane, inf for sky."""
    xa, xb, ya, yb, hb = box
    lo, hi = np.array([xa, ya, 0.0]), np.array([xb, yb, hb])
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - o) / d, (hi - o) / d
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    t_box = np.where((tmax >= tmin) & (tmax > 0), np.maximum(tmin, 0), np.inf)
    with np.errstate(divide="ignore"):
        t_g = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)
    return np.minimum(t_box, t_g)


@pytest.mark.parametrize(
    "eye,yaw,pitch",
    [
        ((20.0, 50.0, 8.0), 0.0, 0.17),
        ((30.0, 30.0, 25.0), 0.7, 0.6),
        ((60.0, 62.0, 5.0), -2.3, -0.05),
        ((45.0, 50.0, 30.0), 0.0, 1.5),
    ],
)
def test_depth_exact_on_a_box(eye, yaw, pitch):
    box = BOX
    city = box_city(100.0, 100.0, [box])
    T = R.camera_pose(*eye, yaw, pitch)
    K = R.camera_intrinsics(64, 48, 80.0)
    rgb, depth = R.render(city, T, K, 64, 48)
    d = R.ray_directions(T, K, 64, 48)
    want = _analytic_depth(T[:3, 3], d, box).reshape(48, 64)
    assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8 and depth.dtype == np.float32
    assert np.array_equal(np.isinf(depth), np.isinf(want))
    fin = np.isfinite(want)
    np.testing.assert_allclose(depth[fin], want[fin], rtol=1e-5, atol=1e-4)


def test_depth_is_z_along_the_optical_axis_and_projects_back():
    city = box_city(100.0, 100.0, [BOX])
    T = R.camera_pose(20.0, 50.0, 6.0, 0.0, 0.0)  # looking east at the box face x = 40
    K = R.camera_intrinsics(65, 65, 60.0)
    _, depth = R.render(city, T, K, 65, 65)
    # the face x = 40 is perpendicular to the optical axis: constant z-depth 20 m where it is seen
    assert depth[32, 32] == pytest.approx(20.0, abs=1e-4)
    assert depth[20, 25] == pytest.approx(20.0, abs=1e-4)
    # a box corner (40, 45, 12) projects with the same intrinsics where the depth edge is
    p_cam = np.linalg.inv(T) @ np.array([40.0, 45.0, 12.0, 1.0])
    u = K[0] * p_cam[0] / p_cam[2] + K[2]
    v = K[1] * p_cam[1] / p_cam[2] + K[3]
    assert 0 < u < 64 and 0 < v < 64
    assert depth[int(np.ceil(v)) + 1, int(np.floor(u)) - 1] == pytest.approx(20.0, abs=1e-4)


def test_sky_is_inf_and_camera_pose_convention():
    city = box_city(100.0, 100.0, [BOX])
    T = R.camera_pose(5.0, 5.0, 5.0, np.pi / 4, -0.8)  # looking up
    K = R.camera_intrinsics(32, 32, 60.0)
    rgb, depth = R.render(city, T, K, 32, 32)
    assert np.isinf(depth).all()
    assert rgb[..., 2].mean() > rgb[..., 0].mean()  # blue sky
    # the camera's z axis is the heading, x to the right, y down
    Tp = R.camera_pose(0, 0, 0, 0.0, 0.0)
    np.testing.assert_allclose(Tp[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(Tp[:3, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(Tp[:3, 1], [0, 0, -1], atol=1e-12)


@pytest.mark.parametrize("eye,yaw,pitch", [((50.0, 50.0, 20.0), 0.3, 0.5), ((5.0, 90.0, 3.0), -0.8, 0.05)])
def test_depth_of_a_flat_ground_plane(eye, yaw, pitch):
    """No buildings: the z-depth is ``-z0 / d_z`` (``d`` scaled to camera-z 1), inside and outside the map."""
    city = box_city(100.0, 100.0, [])
    T = R.camera_pose(*eye, yaw, pitch)
    K = R.camera_intrinsics(80, 60, 90.0)
    _, depth = R.render(city, T, K, 80, 60)
    dz = R.ray_directions(T, K, 80, 60)[:, 2].reshape(60, 80)
    with np.errstate(divide="ignore"):
        want = np.where(dz < 0, -eye[2] / dz, np.inf)
    assert np.array_equal(np.isinf(depth), np.isinf(want)) and np.isfinite(depth).any()
    fin = np.isfinite(want)
    np.testing.assert_allclose(depth[fin], want[fin], rtol=1e-6)
    t, r, c, face, d = R.cast(city, T, K, 80, 60)
    P = T[:3, 3] + d * t[:, None]
    inside = (P[:, 0] >= 0) & (P[:, 0] < 100) & (P[:, 1] >= 0) & (P[:, 1] < 100) & np.isfinite(t)
    assert np.all(face[inside] == R.FACE_TOP) and np.all(face[np.isfinite(t) & ~inside] == R.FACE_OUTSIDE)


def test_city_hits_lie_on_the_height_field_and_rays_reach_them_in_free_space(small_city):
    """Oracle for the block-skipping walk: the hit point is on its cell's column (top or side), and
    points sampled along the ray before it are above the height field."""
    K = R.camera_intrinsics(64, 64)
    city, res = small_city, small_city.res
    H, W = city.shape
    n_hit = 0
    for k, (x, y) in enumerate(city.graph_nodes[:3]):
        T = R.camera_pose(x, y, 15.0 + 5 * k, 0.4 + k, np.deg2rad(30))
        t, r, c, face, d = R.cast(city, T, K, 64, 64)
        o = T[:3, 3]
        grid = (face == R.FACE_TOP) | (face == R.FACE_XWALL) | (face == R.FACE_YWALL)
        n_hit += int(grid.sum())
        P = o + d[grid] * t[grid, None]
        rg, cg = r[grid], c[grid]
        assert np.all(P[:, 2] <= city.heights[rg, cg] + 1e-6)
        assert np.all(np.abs(P[:, 0] - (cg + 0.5) * res) <= 0.5 * res + 1e-6)
        assert np.all(np.abs(P[:, 1] - (rg + 0.5) * res) <= 0.5 * res + 1e-6)
        top = face[grid] == R.FACE_TOP
        np.testing.assert_allclose(P[top, 2], city.heights[rg[top], cg[top]], atol=1e-6)
        s = np.linspace(0.0, 0.995, 200)
        Q = o + (d[grid, None, :] * t[grid, None, None]) * s[None, :, None]  # (N, 200, 3)
        qc, qr = np.floor(Q[..., 0] / res).astype(int), np.floor(Q[..., 1] / res).astype(int)
        on_map = (qr >= 0) & (qr < H) & (qc >= 0) & (qc < W)
        assert np.all(Q[..., 2][on_map] > city.heights[qr[on_map], qc[on_map]] - 1e-6)
    assert n_hit > 3 * 64 * 64 // 2


def test_backend_argument_names_the_one_renderer(small_city):
    T = R.camera_pose(*small_city.graph_nodes[0], 20.0, 0.3, np.deg2rad(30))
    a_rgb, a_d = R.render(small_city, T, width=48, height=48)
    b_rgb, b_d = R.render(small_city, T, width=48, height=48, backend="numba")
    assert np.array_equal(a_rgb, b_rgb) and np.array_equal(a_d, b_d)
    with pytest.raises(ValueError):
        R.render(small_city, T, width=48, height=48, backend="numpy")


def test_a_street_view_looks_like_a_city(small_city):
    x, y = small_city.graph_nodes[len(small_city.graph_nodes) // 2]
    rgb, depth = R.render(small_city, R.camera_pose(x, y, 20.0, 0.3, np.deg2rad(30)))
    assert rgb.shape == (224, 224, 3)
    assert np.isinf(depth).any() and np.isfinite(depth).mean() > 0.5  # some sky, mostly scene
    assert rgb.std() > 20  # texture, not a flat colour
    kp = cv2.ORB_create(500).detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)
    assert len(kp) > 100  # enough corners for an ORB tracker


def test_indoor_render_has_ceiling_not_sky():
    c = C.generate("indoor", 1)
    x, y = c.graph_nodes[0]
    rgb, depth = R.render(c, R.camera_pose(x, y, 0.5, 0.3, -0.3), width=64, height=64)
    assert np.isfinite(depth).all() and depth.max() < 50


def test_bad_pose_is_rejected(small_city):
    with pytest.raises(ValueError):
        R.render(small_city, np.eye(3))
    with pytest.raises(ValueError):
        R.render(small_city, np.eye(4), backend="cuda")
