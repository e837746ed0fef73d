"""SlamCore.process on hostile image sequences: it returns keypoints or raises FrameRejected, nothing else.

Hypothesis generates short sequences of frames of the kinds a camera can send (static, black, constant,
repeated texture, checkerboards, noise, huge rotations between frames, absurd but finite intrinsics,
small and large images within the accepted sizes) in both modes (poses given / VO).
"""

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.slam import geometry as geo
from services.slam import vo
from services.slam.config import TrackerConfig
from services.slam.core import FrameRejected, SlamCore
from tests.slam.scenes import PlaneScene, intrinsics_for, look_pose, straight_flight

cv2.setNumThreads(1)
KINDS = ("black", "constant", "checker", "stripes", "noise", "plane", "same", "dots")
SIZES = ((64, 64), (96, 64), (160, 120), (224, 224), (320, 96))
_SCENE = PlaneScene(size_px=1024, x0=-50.0, y0=-50.0)
_REF = {}


def _image(kind: str, size, seed: int, pose, intr) -> np.ndarray:
    w, h = size
    rng = np.random.default_rng(seed)
    if kind == "black":
        return np.zeros((h, w), np.uint8)
    if kind == "constant":
        return np.full((h, w, 3), int(rng.integers(0, 256)), np.uint8)
    if kind == "checker":
        cell = int(rng.integers(2, 24))
        y, x = np.mgrid[0:h, 0:w]
        return (((x // cell + y // cell) % 2) * 255).astype(np.uint8)
    if kind == "stripes":
        period = int(rng.integers(3, 16))
        x = np.arange(w)
        return np.tile(((x // period) % 2 * 200 + 20).astype(np.uint8), (h, 1))
    if kind == "noise":
        return rng.integers(0, 256, (h, w), dtype=np.uint8)
    if kind == "same":  # a static camera: the same textured image every time
        key = (w, h)
        if key not in _REF:
            _REF[key] = _SCENE.render(look_pose([0.0, 0.0, 15.0], 0.3, 0.8), intrinsics_for(size), size)[0]
        return _REF[key].copy()
    if kind == "dots":  # a few isolated blobs on black: very few features
        img = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(1, 8))):
            cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), 3, 255, -1)
        return img
    # "plane": a textured ground seen from the (possibly wild) pose of this frame.
    return _SCENE.render(pose, intr, size)[0]


def _rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array(
        [
            [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
            [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
            [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
        ]
    )


frame_st = st.fixed_dictionaries(
    {
        "kind": st.sampled_from(KINDS),
        "seed": st.integers(0, 2**16),
        "pose": st.sampled_from(("smooth", "random_rot", "jump", "static", "none")),
    }
)
sequence_st = st.fixed_dictionaries(
    {
        "mode": st.sampled_from(("mapping", "vo")),
        "size": st.sampled_from(SIZES),
        "focal": st.sampled_from((0.06, 0.3, 1.0, 3.0, 20.0, 49.0)),
        "aspect": st.sampled_from((1.0, 0.2, 5.0)),
        "pp": st.sampled_from(("centre", "corner", "edge")),
        "n_features": st.sampled_from((100, 500, 1000)),
        "frames": st.lists(frame_st, min_size=2, max_size=7),
    }
)


def _run(seq) -> dict:
    w, h = seq["size"]
    fx = seq["focal"] * w
    fy = fx * seq["aspect"]
    cx, cy = {"centre": (w / 2, h / 2), "corner": (0.0, 0.0), "edge": (w, h / 3)}[seq["pp"]]
    intr = np.array([fx, fy, cx, cy])
    core = SlamCore(TrackerConfig(mode=seq["mode"], n_features=seq["n_features"]))
    counts = {"ok": 0, "rejected": 0}
    pose = look_pose([0.0, 0.0, 15.0], 0.3, 0.8)
    for i, f in enumerate(seq["frames"]):
        rng = np.random.default_rng(f["seed"])
        if f["pose"] == "smooth":
            pose = pose.copy()
            pose[:3, 3] += pose[:3, 2] * 1.0
        elif f["pose"] == "random_rot":
            pose = pose.copy()
            pose[:3, :3] = _rotation(rng)
        elif f["pose"] == "jump":
            pose = pose.copy()
            pose[:3, 3] += rng.normal(scale=1e3, size=3)
        img = _image(f["kind"], (w, h), f["seed"] + i, pose, intr)
        given_pose = None if f["pose"] == "none" else pose
        try:
            out = core.process(img, intr, given_pose)
        except FrameRejected:
            counts["rejected"] += 1
            continue
        counts["ok"] += 1
        assert out.valid.shape == (core.config.n_keypoints,)
        assert np.all(np.isfinite(out.world[out.valid]))
        if out.world_T_camera is not None:
            assert np.all(np.isfinite(out.world_T_camera))
    return counts


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sequence_st)
def test_process_returns_or_rejects(seq):
    _run(seq)


@pytest.mark.parametrize("mode", ["mapping", "vo"])
def test_static_camera_1000_features(mode):
    """The issue's crash: a static camera, 1,000 features, flow just past the parallax gate."""
    size = (224, 224)
    intr = intrinsics_for(size)
    pose = look_pose([0.0, 0.0, 15.0], 0.3, 0.8)
    img = _SCENE.render(pose, intr, size)[0]
    core = SlamCore(TrackerConfig(mode=mode, n_features=1000))
    rng = np.random.default_rng(0)
    outs = []
    for _ in range(12):
        noisy = np.clip(img.astype(np.int16) + rng.integers(-3, 4, img.shape), 0, 255).astype(np.uint8)
        outs.append(core.process(noisy, intr, pose))
    assert core.counters | {"ba_runs": 0} == {
        "frames": 12,
        "rejected": 0,
        "vo_lost": 0,
        "solver_failed": 0,
        "ba_runs": 0,
        "ba_failed": 0,
    }
    # No baseline, no points: VO waits for parallax, mapping triangulates nothing.
    assert all(o.count == 0 for o in outs)
    if mode == "vo":
        assert np.allclose(outs[0].world_T_camera, pose)  # the anchor
        assert all(o.world_T_camera is None and o.stats.get("vo_init") for o in outs[1:])


def test_essential_motion_on_degenerate_matches():
    """Match sets that made OpenCV's RANSAC five-point solver assert (static camera: zero flow plus
    wrong matches; quantised pixels; one repeated pixel): a motion or a reason, never an exception."""
    K = np.array([[200.0, 0, 112], [0, 200.0, 112], [0, 0, 1]])
    rng = np.random.default_rng(1)
    results = []
    for trial in range(120):
        M = int(rng.integers(80, 600))
        p0 = rng.uniform(0, 224, (M, 2))
        kind = trial % 3
        if kind == 0:  # static camera: exact zero flow, about half the matches wrong
            p1 = p0.copy()
            k = int(M * rng.uniform(0.5, 0.6))
            p1[:k] = rng.uniform(0, 224, (k, 2))
        elif kind == 1:
            p0 = np.round(p0 / 16) * 16
            p1 = np.round((p0 + rng.normal(scale=10, size=p0.shape)) / 16) * 16
        else:
            p0[:] = p0[0]
            p1 = p0 + rng.normal(size=p0.shape)
        results.append(vo.essential_motion(p0, p1, K, 1.0))
    assert all(isinstance(r, str) or len(r) == 3 for r in results)
    assert sum(isinstance(r, str) for r in results[2::3]) == 40  # one repeated pixel: no motion


def _ydown(pose_up: np.ndarray) -> np.ndarray:
    return np.linalg.inv(geo.UP_T_YDOWN) @ pose_up


def test_y_down_world_is_rejected_with_a_hint():
    size = (224, 224)
    intr = intrinsics_for(size)
    pose = look_pose([0.0, 0.0, 15.0], 0.3, 0.8)
    img = _SCENE.render(pose, intr, size)[0]
    for mode in ("mapping", "vo"):
        core = SlamCore(TrackerConfig(mode=mode))
        with pytest.raises(FrameRejected, match="world_up='-y'"):
            core.process(img, intr, np.eye(4))  # KITTI's first pose: level camera of a y-down world
        assert core.counters["rejected"] == 1
    # Any heading of a level camera in a y-down world is caught (looks up, or rolled).
    for yaw in np.radians(np.arange(-85, 90, 5)):
        R = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]  # turn about the y-down world's vertical
        T = np.eye(4)
        T[:3, :3] = R
        assert geo.upright_problem(T) is not None, np.degrees(yaw)
    assert geo.upright_problem(pose) is None


def test_y_down_world_is_converted():
    """The same flight given in a y-down world with world_up='-y' gives the z-up keypoints."""
    size = (224, 224)
    intr = intrinsics_for(size)
    poses = straight_flight(14, altitude=20.0, speed=1.0)
    a = SlamCore(TrackerConfig(n_features=800))
    b = SlamCore(TrackerConfig(n_features=800, world_up="-y"))
    for p in poses:
        img = _SCENE.render(p, intr, size)[0]
        oa, ob = a.process(img, intr, p), b.process(img, intr, _ydown(p))
    assert oa.count == ob.count > 20
    assert np.allclose(oa.world, ob.world, atol=1e-6)
    assert np.allclose(ob.world_T_camera, poses[-1], atol=1e-9)
    with pytest.raises(ValueError, match="world_up"):
        TrackerConfig(world_up="y")


flight_st = st.fixed_dictionaries(
    {
        "size": st.sampled_from(((96, 96), (160, 120))),
        "hfov": st.floats(30.0, 120.0),
        "altitude": st.floats(3.0, 30.0),
        "pitch": st.floats(0.3, 1.5),
        "n_features": st.sampled_from((300, 1000)),
        "steps": st.lists(
            st.tuples(
                st.sampled_from(("fly", "fly", "fly", "static", "spin", "black", "noise")),
                st.floats(0.2, 3.0),
                st.booleans(),  # the frame carries its pose (GPS)
            ),
            min_size=6,
            max_size=14,
        ),
    }
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(flight_st, st.integers(0, 2**16))
def test_vo_flights_with_faults_return_or_reject(fl, seed):
    """Longer VO flights over textured ground, so that tracking, loss, re-initialisation and the bundle
    adjustment run, with static spells, spins, black and noise frames between them."""
    rng = np.random.default_rng(seed)
    size = fl["size"]
    intr = intrinsics_for(size, hfov_deg=fl["hfov"])
    core = SlamCore(TrackerConfig(mode="vo", n_features=fl["n_features"]))
    pose = look_pose([0.0, 0.0, fl["altitude"]], 0.3, fl["pitch"])
    for i, (kind, step, gps) in enumerate(fl["steps"]):
        pose = pose.copy()
        if kind == "spin":
            pose[:3, :3] = _rotation(rng)
        elif kind != "static":
            pose[:3, 3] += pose[:3, 2] * step + rng.normal(scale=0.2, size=3)
        if kind == "black":
            img = np.zeros((size[1], size[0]), np.uint8)
        elif kind == "noise":
            img = rng.integers(0, 256, (size[1], size[0]), dtype=np.uint8)
        else:
            img = _SCENE.render(pose, intr, size)[0]
        try:
            out = core.process(img, intr, pose if (i == 0 or gps) else None)
        except FrameRejected:
            continue
        if out.world_T_camera is not None:
            assert np.all(np.isfinite(out.world_T_camera))
        assert np.all(np.isfinite(out.world[out.valid]))
    assert core.counters["ba_failed"] <= core.counters["ba_runs"]
