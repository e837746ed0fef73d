"""VO mode (essential-matrix initialisation, PnP tracking) on real KITTI 06 frames."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.slam_eval import load_kitti, run_vo, run_vo_poses, trajectory_metrics
from services.slam import ba
from services.slam import geometry as geo
from services.slam.config import TrackerConfig

cv2.setNumThreads(1)
KITTI = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "kitti_06_frames_000_050"


@pytest.mark.slow
@pytest.mark.skipif(not KITTI.exists(), reason="KITTI frames not present")
def test_vo_ate_on_kitti_first_25_frames():
    images, intr, poses = load_kitti(KITTI, 25)
    est, gt, ids = run_vo(images, intr, poses, TrackerConfig(mode="vo", n_features=2000, world_up="-y"))
    assert len(ids) == 25  # the first frame is the anchor, the second initialises, never lost
    # Measured 0.05 m Sim(3) ATE over 26 m with BA, 0.19 m without.
    assert geo.ate_rmse(est, gt) < 0.5
    # Scale from the first GPS baseline: the SE(3) error stays small too (measured 0.65 m).
    assert geo.ate_rmse(est, gt, with_scale=False) < 1.5
    assert np.allclose(est[0], gt[0], atol=0.5)


@pytest.mark.slow
@pytest.mark.skipif(not KITTI.exists(), reason="KITTI frames not present")
@pytest.mark.skipif(not ba.AVAILABLE, reason="pycolmap not installed (pip install '.[slam]'): no BA")
def test_vo_with_ba_on_kitti_51_frames():
    """Issue 17's target: ATE <= 0.5 m over all 51 frames, every frame tracked, the scale held."""
    images, intr, poses = load_kitti(KITTI)
    est, gt, core = run_vo_poses(
        images, intr, poses, TrackerConfig(mode="vo", n_features=2000, world_up="-y")
    )
    m = trajectory_metrics(est, gt, "sim3")
    assert m["tracked_fraction"] == 1.0 and core.counters["ba_runs"] >= 45
    assert m["ate_rmse_m_all"] < 0.5  # measured 0.066 m (2.0 m without BA)
    assert 0.9 < m["scale_ratio_min"] and m["scale_ratio_max"] < 1.1  # measured 0.99..1.03 (0.45 without)


def test_vo_needs_vo_config():
    with pytest.raises(ValueError, match="mode='vo'"):
        run_vo([], np.ones(4), np.zeros((0, 4, 4)), TrackerConfig())


def test_trajectory_metrics_counts_untracked_and_scale():
    """evo figures on a known answer: a trajectory at 80% scale, one frame lost, one frozen."""
    F = 20
    gt = np.tile(np.eye(4), (F, 1, 1))
    gt[:, 0, 3] = np.arange(F) * 1.0
    gt[:, 1, 3] = 0.1 * np.arange(F) ** 1.5
    est = [None if i in (0, 7) else gt[i].copy() for i in range(F)]
    for e in est:
        if e is not None:
            e[:3, 3] *= 0.8
    m = trajectory_metrics(est, gt, "sim3")
    assert m["alignment"] == "sim3" and m["frames"] == F and m["tracked"] == F - 2
    assert m["untracked"] == [0, 7]
    assert m["ate_rmse_m"] < 1e-9 and m["align_scale"] == pytest.approx(1.25)
    assert m["ate_rmse_m_all"] > 0.1  # frame 7 holds frame 6's pose
    assert m["step_ratio"][0] is None and m["step_ratio"][7] is None and m["step_ratio"][8] is None
    assert m["scale_ratio_min"] == pytest.approx(0.8) and m["scale_ratio_max"] == pytest.approx(0.8)
    se3 = trajectory_metrics(est, gt, "se3")
    assert se3["ate_rmse_m"] > 0.5 and se3["align_scale"] == 1.0
    frozen = [gt[i] if i < 10 else gt[10] for i in range(F)]
    assert trajectory_metrics(frozen, gt)["min_step_ratio"] == 0.0
