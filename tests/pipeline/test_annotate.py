"""The offline annotator writes the contract's sidecar through the live core, resumably."""

import json

import cv2
import numpy as np
import pytest

from common import shards
from pipeline import annotate
from sim import city as simcity
from sim import flight, render

cv2.setNumThreads(1)
T, SUB, SIZE_M = 2, 5, 300.0


def _write_dataset(root, seed_offset=0):
    """One shard of one sequence (the windows left empty: the annotator needs only images and poses)."""
    city = simcity.generate("sprawl_blocks", 5, size_m=SIZE_M)
    fl = flight.fly(city, 3, T * SUB, sub=SUB, altitude=20.0, margin_m=40.0)
    intr = render.camera_intrinsics(224, 224)
    views = [render.render(city, fl.frame_poses[f], intr) for f in fl.moment_frames]
    W = 20
    shard = shards.Shard(
        images=np.stack([v[0] for v in views])[None],
        depths=np.stack([v[1] for v in views]).astype(np.float16)[None],
        world_T_camera=fl.frame_poses[fl.moment_frames][None].astype(np.float32),
        intrinsics=np.tile(intr, (1, T, 1)).astype(np.float32),
        drone_pose=fl.drone_poses[fl.moment_frames][None].astype(np.float32),
        gt_window=np.zeros((1, T, W, W), np.float32),
        prior_window=np.zeros((1, T, W, W), np.float32),
        carry_idx=np.full((1, T, W, W), -1, np.int32),
        frame_poses=fl.frame_poses[None].astype(np.float32),
        disturb_share=np.zeros(1, np.float32),
        style=np.array(["sprawl_blocks"]),
        city_seed=np.array([5 + seed_offset], np.int64),
        disturb_seed=np.zeros(1, np.int64),
    )
    path = shards.write_shard(shards.shard_path(root, "val", 0), shard)
    shards.write_manifest(root, {"T": T, "sub": SUB, "config": {"size_m": SIZE_M}})
    return path


def test_annotate_writes_sidecar_and_resumes(tmp_path):
    shard = _write_dataset(tmp_path)
    assert annotate.main([str(tmp_path), "--splits", "val"]) == 0
    side = annotate.sidecar_path(shard)
    assert side == shard.with_name("shard_00000.kp.npz")
    files = sorted(p.name for p in side.parent.iterdir())
    assert files == ["shard_00000.kp.npz", "shard_00000.npz"]  # renamed into place, no temporary file
    kp = shards.read_sidecar(shard, dims={"S": 1, "T": T})  # checked against the format
    assert list(kp) == list(shards.SIDECAR_KEYS)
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
