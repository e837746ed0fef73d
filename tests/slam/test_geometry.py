"""Geometry of the SLAM core: smoke -> shape -> bad input -> accuracy, on scenes with known answers."""

import numpy as np
import pytest

from services.slam import geometry as geo
from tests.slam.scenes import look_pose

INTR = np.array([300.0, 300.0, 160.0, 120.0])


def _views(n_views=4, seed=0):
    rng = np.random.default_rng(seed)
    K = geo.camera_matrix(INTR)
    poses = [
        look_pose([0.0, i * 3.0, 20.0], 0.0, np.radians(45)) for i in range(n_views)
    ]  # sideways baseline
    P = np.stack([geo.projection_matrix(K, T) for T in poses])
    # Points in the first camera's view, 15-40 m deep.
    zc = rng.uniform(15, 40, 200)
    Xc = np.stack([rng.uniform(-0.4, 0.4, 200) * zc, rng.uniform(-0.3, 0.3, 200) * zc, zc], axis=1)
    X = Xc @ poses[0][:3, :3].T + poses[0][:3, 3]
    return P, poses, X


def _observe(P, X, noise=0.0, seed=1):
    rng = np.random.default_rng(seed)
    M, V = len(X), len(P)
    Pm = np.broadcast_to(P[None], (M, V, 3, 4)).copy()
    uv, z = geo.project(Pm, np.broadcast_to(X[:, None], (M, V, 3)))
    return Pm, uv + rng.normal(0, noise, uv.shape), z


def test_projection_matches_pose():
    T = look_pose([1.0, 2.0, 20.0], 0.4, np.radians(60))
    P = geo.projection_matrix(geo.camera_matrix(INTR), T)
    Xc = np.array([[0.5, -0.2, 10.0]])
    Xw = Xc @ T[:3, :3].T + T[:3, 3]
    uv, z = geo.project(P, Xw)
    assert z[0] == pytest.approx(10.0)
    assert uv[0] == pytest.approx([300 * 0.05 + 160, 300 * -0.02 + 120])


def test_triangulate_exact_and_shapes():
    P, _, X = _views()
    Pm, uv, _ = _observe(P, X)
    mask = np.ones(uv.shape[:2], bool)
    Xe = geo.triangulate_dlt(Pm, uv, mask)
    assert Xe.shape == (200, 3)
    assert np.abs(Xe - X).max() < 1e-6


def test_triangulate_ignores_masked_slots():
    P, _, X = _views()
    Pm, uv, _ = _observe(P, X)
    uv[:, 3] += 50.0  # garbage in the last slot ...
    mask = np.ones(uv.shape[:2], bool)
    mask[:, 3] = False  # ... which is masked out
    assert np.abs(geo.triangulate_dlt(Pm, uv, mask) - X).max() < 1e-6


def test_refine_and_covariance_predict_error():
    P, _, X = _views()
    Pm, uv, _ = _observe(P, X, noise=1.0)
    mask = np.ones(uv.shape[:2], bool)
    sig = np.ones(uv.shape[:2])
    X0 = geo.triangulate_dlt(Pm, uv, mask)
    Xr = geo.refine_points(Pm, uv, sig, mask, X0)
    chi2, z, cov = geo.point_residuals(Pm, uv, sig, mask, Xr)
    chi2_0, _, _ = geo.point_residuals(Pm, uv, sig, mask, X0)
    assert chi2.sum() <= chi2_0.sum() + 1e-9  # Gauss-Newton does not make the fit worse
    assert (z > 0).all()
    err2 = np.sum((Xr - X) ** 2, axis=1)
    pred2 = np.trace(cov, axis1=1, axis2=2)
    # First-order covariance predicts the mean squared error within a factor of 2.
    assert 0.5 < err2.mean() / pred2.mean() < 2.0


def test_chi2_flags_a_wrong_observation():
    P, _, X = _views()
    Pm, uv, _ = _observe(P, X, noise=0.5)
    uv[:10, 2] += 15.0  # a mismatch in view 2 for the first ten points
    mask = np.ones(uv.shape[:2], bool)
    sig = np.ones(uv.shape[:2])
    Xr = geo.refine_points(Pm, uv, sig, mask, geo.triangulate_dlt(Pm, uv, mask))
    chi2, _, _ = geo.point_residuals(Pm, uv, sig, mask, Xr)
    assert (chi2[:10].max(axis=1) > geo.CHI2_2DOF_95).all()
    assert (chi2[10:] > geo.CHI2_2DOF_95).mean() < 0.1


def test_parallax():
    X = np.array([[0.0, 0.0, 100.0]])
    centers = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.1, 0.0, 0.0]]])
    mask = np.ones((1, 3), bool)
    cos = geo.min_parallax_cos(centers, mask, X)
    assert cos[0] == pytest.approx(100 / np.hypot(100, 1))
    mask[0, 1] = False
    assert geo.min_parallax_cos(centers, mask, X)[0] > geo.PARALLAX_COS_MAX  # 0.1 m baseline at 100 m


@pytest.mark.parametrize(
    "T, reason",
    [
        (np.diag([2.0, 2.0, 2.0, 1.0]), "orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "det"),
        (np.full((4, 4), np.nan), "non-finite"),
        (np.eye(3), "4x4"),
    ],
)
def test_pose_problem(T, reason):
    why = geo.pose_problem(T)
    assert why is not None and reason in why


def test_pose_problem_accepts_rigid():
    assert geo.pose_problem(look_pose([1, 2, 3], 0.7, 0.5)) is None


@pytest.mark.parametrize(
    "intr, reason",
    [
        ([0, 300, 160, 120], "positive"),
        ([300, 300, 900, 120], "outside"),
        ([1e6, 1e6, 160, 120], "implausible"),
        ([300, 300, 160], "4 values"),
        ([np.inf, 300, 160, 120], "non-finite"),
    ],
)
def test_intrinsics_problem(intr, reason):
    why = geo.intrinsics_problem(np.array(intr, dtype=float), 320, 240)
    assert why is not None and reason in why
    assert geo.intrinsics_problem(INTR, 320, 240) is None


def test_umeyama_recovers_similarity_and_ate():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3))
    R = look_pose([0, 0, 0], 0.8, 0.3)[:3, :3]
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 3.0])
    s, Re, t = geo.umeyama(src, dst)
    assert s == pytest.approx(2.5)
    assert np.allclose(Re, R, atol=1e-9)
    assert geo.ate_rmse(src, dst) < 1e-9
    noisy = dst + rng.normal(0, 0.1, dst.shape)
    assert 0.05 < geo.ate_rmse(src, noisy) < 0.2
    with pytest.raises(ValueError):
        geo.umeyama(src[:2], dst[:2])


def test_drone_pose_from_camera():
    x, y, yaw = geo.drone_pose_from_camera(look_pose([3.0, 4.0, 20.0], 1.2, np.radians(45)))
    assert (x, y) == pytest.approx((3.0, 4.0))
    assert yaw == pytest.approx(1.2)
