"""VO mode (essential-matrix initialisation, PnP tracking) on real KITTI 06 frames."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.slam_eval import load_kitti, run_vo
from services.slam import geometry as geo
from services.slam.config import TrackerConfig

cv2.setNumThreads(1)
KITTI = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "kitti_06_frames_000_050"


@pytest.mark.slow
@pytest.mark.skipif(not KITTI.exists(), reason="KITTI frames not present")
def test_vo_ate_on_kitti_first_25_frames():
    images, intr, poses = load_kitti(KITTI, 25)
    est, gt, ids = run_vo(images, intr, poses, TrackerConfig(mode="vo", n_features=2000, world_up="-y"))
    assert len(ids) >= 22  # initialised within the first 3 frames, never lost
    # Measured 0.19 m Sim(3) ATE over 26 m (bench/slam.py gives the 51-frame figure).
    assert geo.ate_rmse(est, gt) < 0.5
    # Scale from the first GPS baseline: the SE(3) error stays small too (measured 0.65 m).
    assert geo.ate_rmse(est, gt, with_scale=False) < 1.5
    assert np.allclose(est[0], gt[0], atol=0.5)


def test_vo_needs_vo_config():
    with pytest.raises(ValueError, match="mode='vo'"):
        run_vo([], np.ones(4), np.zeros((0, 4, 4)), TrackerConfig())
