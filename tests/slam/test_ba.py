"""Windowed bundle adjustment (services/slam/ba.py) on a synthetic window with a known answer."""

import numpy as np
import pytest

from services.slam import ba
from services.slam import geometry as geo
from services.slam.config import TrackerConfig
from services.slam.core import SlamCore
from tests.slam.scenes import look_pose

needs_pycolmap = pytest.mark.skipif(not ba.AVAILABLE, reason="pycolmap not installed (pip install '.[slam]')")
K = np.array([[300.0, 0, 320], [0, 300.0, 240], [0, 0, 1]])
SIZE = (640, 480)


def _window(seed=0, F=10, M=400, n_outliers=80):
    rng = np.random.default_rng(seed)
    poses = np.stack([look_pose([i * 1.0, 0, 20.0], 0.0, np.radians(40)) for i in range(F)])
    pts = np.c_[rng.uniform(10, 40, M), rng.uniform(-15, 15, M), rng.uniform(0, 5, M)]
    of, op, ou = [], [], []
    for f in range(F):
        uv, z = geo.project(geo.projection_matrix(K, poses[f]), pts)
        idx = np.flatnonzero((z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480))
        of += [f] * len(idx)
        op += list(idx)
        ou.append(uv[idx] + rng.normal(scale=0.5, size=(len(idx), 2)))
    of, op, ou = np.array(of), np.array(op), np.concatenate(ou)
    bad = rng.choice(len(of), n_outliers, replace=False)
    ou[bad] += rng.choice([-1, 1], size=(n_outliers, 2)) * 30.0
    return poses, pts, of, op, ou, bad, rng


@needs_pycolmap
def test_ba_recovers_shrunk_scale_and_flags_outliers():
    poses, pts, of, op, ou, bad, rng = _window()
    start = poses.copy()
    start[2:, :3, 3] = poses[0, :3, 3] + 0.85 * (poses[2:, :3, 3] - poses[0, :3, 3])  # 15% scale drift
    start[2:, :3, 3] += rng.normal(scale=0.1, size=(len(poses) - 2, 3))
    X0 = pts + rng.normal(scale=0.5, size=pts.shape)
    fixed = np.zeros(len(poses), bool)
    fixed[:2] = True
    r = ba.window_ba(start, K, SIZE, X0, of, op, ou, fixed, iterations=20)
    assert r.iterations > 0 and r.error_after < r.error_before
    assert np.allclose(r.poses[:2], start[:2])  # held
    err = np.linalg.norm(r.poses[:, :3, 3] - poses[:, :3, 3], axis=1)
    assert err.max() < 0.1  # from up to 1.4 m
    assert np.median(np.linalg.norm(r.points - pts, axis=1)) < 0.2  # from 0.75 m (measured 0.16)
    flagged = np.flatnonzero(r.chi2 > geo.CHI2_2DOF_95 * 0.5**2 * 4)  # well outside the 0.5 px noise
    assert set(bad) <= set(flagged)
    assert len(flagged) < 2 * len(bad)


@needs_pycolmap
def test_ba_points_only_with_fixed_poses():
    poses, pts, of, op, ou, _, rng = _window(seed=1, n_outliers=0)
    X0 = pts + rng.normal(scale=0.5, size=pts.shape)
    r = ba.window_ba(poses, K, SIZE, X0, of, op, ou, np.ones(len(poses), bool), iterations=10)
    assert np.allclose(r.poses, poses)
    assert np.median(np.linalg.norm(r.points - pts, axis=1)) < 0.15  # from 0.75 m (measured 0.12)


def test_without_pycolmap_the_core_runs_without_ba(monkeypatch):
    monkeypatch.setattr(ba, "AVAILABLE", False)
    with pytest.raises(ba.BAUnavailable, match="pycolmap"):
        ba.window_ba(
            np.eye(4)[None],
            K,
            SIZE,
            np.zeros((0, 3)),
            *(np.zeros(0, int),) * 2,
            np.zeros((0, 2)),
            np.ones(1, bool),
        )
    core = SlamCore(TrackerConfig(mode="vo"))
    assert not core.ba_enabled
    assert not SlamCore(TrackerConfig(mode="mapping")).ba_enabled
