"""The offline annotator writes the contract's sidecar through the live core, resumably."""

import json

import cv2
import numpy as np
import pytest

from pipeline import annotate

cv2.setNumThreads(1)
T, SUB, SIZE_M = 2, 5, 300.0


def _write_dataset(root, seed_offset=0):
    from sim import city as simcity
    from sim import flight, render

    city = simcity.generate("sprawl_blocks", 5, size_m=SIZE_M)
    fl = flight.fly(city, 3, T * SUB, sub=SUB, altitude=20.0, margin_m=40.0)
    intr = render.camera_intrinsics(224, 224)
    imgs = np.stack([render.render(city, fl.frame_poses[f], intr)[0] for f in fl.moment_frames])
    (root / "val").mkdir(parents=True)
    np.savez(
        root / "val" / "shard_00000.npz",
        images=imgs[None],
        intrinsics=np.tile(intr, (1, T, 1)).astype(np.float32),
        frame_poses=fl.frame_poses[None].astype(np.float32),
        drone_pose=fl.drone_poses[fl.moment_frames][None].astype(np.float32),
        style=np.array(["sprawl_blocks"]),
        city_seed=np.array([5 + seed_offset], np.int64),
    )
    (root / "manifest.json").write_text(json.dumps({"T": T, "sub": SUB, "config": {"size_m": SIZE_M}}))
    return root / "val" / "shard_00000.npz"


def test_annotate_writes_sidecar_and_resumes(tmp_path):
    shard = _write_dataset(tmp_path)
    assert annotate.main([str(tmp_path), "--splits", "val"]) == 0
    side = annotate.sidecar_path(shard)
    kp = np.load(side)
    N = 50
    assert kp["kp_world"].shape == (1, T, N, 3) and kp["kp_world"].dtype == np.float32
    assert kp["kp_window"].shape == (1, T, N, 3)
    assert kp["kp_valid"].shape == (1, T, N) and kp["kp_valid"].dtype == bool
    assert kp["kp_sigma"].shape == (1, T, N) and kp["kp_track"].dtype == np.int64
    valid = kp["kp_valid"]
    assert valid[0, -1].sum() > 10  # keypoints by the last moment (frame 2 * 5 - 1 = 9)
    assert (kp["kp_sigma"][valid] <= 2.0).all()
    assert (kp["kp_track"][~valid] == -1).all()
    uvh = kp["kp_window"][valid]
    assert (uvh[:, :2] >= 0).all() and (uvh[:, :2] < 20).all()
    meta = json.loads(str(kp["kp_meta"]))
    assert meta["slam_size"] == [224, 224] and meta["render_check_max_diff"] < annotate.RENDER_CHECK_MAX
    mtime = side.stat().st_mtime_ns
    assert annotate.main([str(tmp_path), "--splits", "val"]) == 0  # resumable: skipped
    assert side.stat().st_mtime_ns == mtime


def test_annotate_refuses_a_city_that_does_not_regenerate(tmp_path):
    shard = _write_dataset(tmp_path, seed_offset=1)  # wrong seed recorded
    with pytest.raises(RuntimeError, match="differs"):
        annotate.annotate_shard(shard, annotate.TrackerConfig(), city_kwargs={"size_m": SIZE_M})
    assert not annotate.sidecar_path(shard).exists()
    assert annotate.main([str(tmp_path), "--splits", "val"]) == 1  # logged, counted, exit status 1
