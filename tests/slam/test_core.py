"""SlamCore in mapping mode (poses given) on a textured ground plane with exact depth."""

import cv2
import numpy as np
import pytest

from pipeline.slam_eval import keypoint_errors, summarize
from services.slam.config import TrackerConfig
from services.slam.core import FrameRejected, SlamCore
from tests.slam.scenes import PlaneScene, intrinsics_for, look_pose, straight_flight

cv2.setNumThreads(1)
WARMUP = 6


@pytest.fixture(scope="module")
def scene():
    return PlaneScene()


def _fly(scene, size, n_frames=24, n_features=1000, poses=None, render_poses=None):
    intr = intrinsics_for(size)
    poses = poses or straight_flight(n_frames, altitude=20.0, speed=1.0)
    render_poses = render_poses or poses
    core = SlamCore(TrackerConfig(n_features=n_features))
    outs, errs = [], []
    for p, rp in zip(poses, render_poses):
        img, depth = scene.render(rp, intr, size)
        o = core.process(img, intr, p)
        outs.append(o)
        errs.append(keypoint_errors(o, depth, intr, rp))
    return core, outs, errs


@pytest.fixture(scope="module")
def run224(scene):
    return _fly(scene, (224, 224))


def test_accuracy_224(run224):
    _, _, errs = run224
    s = summarize(np.concatenate(errs[WARMUP:]))
    # Measured 0.28 / 0.84 m (20 m altitude, 1 m per frame, 224 px, 70 deg hfov, sigma cap 2 m).
    assert s["n_inf"] == 0
    assert s["median"] < 0.6
    assert s["p90"] < 2.0


def test_accuracy_640x480(scene):
    _, _, errs = _fly(scene, (640, 480), n_frames=14, n_features=1500)
    s = summarize(np.concatenate(errs[WARMUP:]))
    # Measured 0.12 / 0.39 m.
    assert s["median"] < 0.3
    assert s["p90"] < 1.0


def test_publishes_n_keypoints_in_window(run224):
    core, outs, _ = run224
    N, W = core.config.n_keypoints, core.config.window.size
    for o in outs[WARMUP:]:
        assert o.count == N
        uvh = o.window[o.valid]
        assert (uvh[:, 0] >= 0).all() and (uvh[:, 0] < W).all()
        assert (uvh[:, 1] >= 0).all() and (uvh[:, 1] < W).all()
        # Window coordinates and world points agree (height is world z).
        assert np.allclose(uvh[:, 2], o.world[o.valid, 2])


def test_keypoints_are_ordered_spread_and_long_tracks(run224):
    core, outs, _ = run224
    gx, gy = core.config.grid
    for o in outs[WARMUP:]:
        v = o.valid
        assert np.all(np.diff(o.sigma[v]) >= 0)  # best triangulated first
        assert (o.n_obs[v] >= core.config.min_obs_publish).all()
        assert (o.sigma[v] <= core.config.max_sigma_publish_m).all()
        assert len(np.unique(o.track[v])) == v.sum()
        buckets = (o.pixel[v, 1] / 224 * gy).astype(int) * gx + (o.pixel[v, 0] / 224 * gx).astype(int)
        assert len(np.unique(buckets)) >= 15
        # Padding is recognisable.
        assert (o.track[~v] == -1).all() and np.isinf(o.sigma[~v]).all()


def test_track_ids_are_stable(run224):
    _, outs, _ = run224
    a, b = outs[10], outs[11]
    common, ia, ib = np.intersect1d(a.track[a.valid], b.track[b.valid], return_indices=True)
    assert len(common) >= 10
    assert np.median(np.linalg.norm(a.world[ia] - b.world[ib], axis=1)) < 0.5


def test_sigma_ranks_errors(run224):
    _, outs, errs = run224
    sig = np.concatenate([o.sigma[o.valid] for o in outs[WARMUP:]])
    err = np.concatenate(errs[WARMUP:])
    lo = sig <= np.median(sig)
    assert np.median(err[lo]) < np.median(err[~lo])
    assert 0.2 < np.median(err) / np.median(sig) < 3.0  # sigma is in metres and of the right size


def test_survives_a_wrong_pose(scene):
    poses = straight_flight(20, altitude=20.0, speed=1.0)
    bad = [p.copy() for p in poses]
    bad[10][:3, 3] += np.array([4.0, 0.0, 0.0])  # one GPS glitch of 4 m
    _, _, errs = _fly(scene, (224, 224), poses=bad, render_poses=poses)
    after = summarize(np.concatenate(errs[12:]))
    assert after["median"] < 0.8


@pytest.mark.parametrize(
    "kwargs, reason",
    [
        ({"image": np.zeros((224, 224), np.float32)}, "uint8"),
        ({"image": np.zeros((224, 224, 4), np.uint8)}, "shape"),
        ({"image": np.zeros((10, 10), np.uint8)}, "size"),
        ({"intrinsics": np.array([-1.0, 100.0, 112.0, 112.0])}, "positive"),
        ({"intrinsics": np.array([100.0, 100.0, 500.0, 112.0])}, "outside"),
        ({"pose": np.diag([1.0, 1.0, 1.0, 2.0])}, "last row"),
        ({"pose": np.diag([1.1, 1.0, 1.0, 1.0])}, "orthonormal"),
        ({"pose": None}, "world_T_camera"),
    ],
)
def test_rejects_bad_frames_and_keeps_state(scene, kwargs, reason):
    size = (224, 224)
    intr = intrinsics_for(size)
    pose = look_pose([0.0, 0.0, 20.0], 0.0, np.radians(45))
    img, _ = scene.render(pose, intr, size)
    core = SlamCore(TrackerConfig(n_features=500))
    core.process(img, intr, pose)
    n_tracks = int(core._t.alive.sum())
    args = {"image": img, "intrinsics": intr, "pose": pose} | kwargs
    with pytest.raises(FrameRejected, match=reason):
        core.process(args["image"], args["intrinsics"], args["pose"])
    assert int(core._t.alive.sum()) == n_tracks
    core.process(img, intr, pose)  # and it keeps going


def test_reset_and_gap(scene):
    size = (224, 224)
    intr = intrinsics_for(size)
    poses = straight_flight(16, altitude=20.0, speed=1.0)
    core = SlamCore(TrackerConfig(n_features=800))
    for p in poses[:6]:
        core.process(scene.render(p, intr, size)[0], intr, p)
    first_ids = set(core._t.tid[core._t.alive])
    core.reset()
    assert core.n_points == 0
    outs = []
    for p in poses[10:]:
        img, depth = scene.render(p, intr, size)
        o = core.process(img, intr, p)
        outs.append((o, depth, p))
    o, depth, p = outs[-1]
    assert o.count > 0
    assert not (set(o.track[o.valid]) & first_ids)  # ids are never reused
    assert summarize(keypoint_errors(o, depth, intr, p))["median"] < 1.0


def test_config_validation():
    with pytest.raises(ValueError, match="mode"):
        TrackerConfig(mode="orb")
    with pytest.raises(ValueError, match="n_keypoints"):
        TrackerConfig(n_keypoints=0)
