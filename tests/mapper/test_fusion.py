"""Map fusion: window cut, model inputs, the blending rule, write-back, tiles, carried state."""

from __future__ import annotations

import numpy as np
import pytest

from common.window import (
    WindowSpec,
    cut_window,
    window_cell_centers,
    window_footprint,
    window_sampled_cells,
    world_to_window,
)
from services.mapper.backends import Backend
from services.mapper.fusion import Fuser, FusionParams, supported_only, visible_only
from services.mapper.gridmap import GridMap, heights_digest
from services.mapper.inputs import pose_from_camera, prepare_depth, prepare_image, select_keypoints
from services.mapper.raycast import CameraView

SPEC = WindowSpec(size=8, cell=2.0)
N = 6


class ConstBackend(Backend):
    """height_out = a constant; offset_out = offset_in + 1; records the inputs it was given."""

    kind = "fake"

    def __init__(self, value: float = 10.0, n: int = N, w: int = SPEC.size) -> None:
        self.value, self.n_keypoints, self.window = value, n, w
        self.seen: list[dict[str, np.ndarray]] = []

    def _run(self, inputs):
        self.seen.append({k: v.copy() for k, v in inputs.items()})
        hm = inputs["height_map"]
        return {
            "height_out": np.full_like(hm, self.value),
            "height_coarse": hm,
            "offset_out": inputs["offset_in"] + 1.0,
        }


class PatternBackend(ConstBackend):
    """height_out[i, j] = 100 * i + j (to check where window cells land)."""

    def _run(self, inputs):
        out = super()._run(inputs)
        W = inputs["height_map"].shape[-1]
        out["height_out"] = (100.0 * np.arange(W)[:, None] + np.arange(W)[None, :])[None, None].astype(
            np.float32
        )
        return out


IMG = np.zeros((224, 224, 3), np.uint8)


def _prior(shape=(40, 40), value=5.0, res=2.0) -> GridMap:
    h = np.full(shape, value, np.float32)
    h[:, :5] = np.nan  # an unknown strip
    return GridMap.from_prior(h, (0.0, 0.0), res)


def test_gridmap_from_prior_sets_weights_and_digest():
    m = _prior()
    assert m.weight[0, 0] == 0 and m.weight[0, 10] == 1.0
    assert m.count.sum() == 0 and m.version == 0
    assert m.prior_digest == heights_digest(m.heights, m.origin, m.res)
    conf = np.full(m.shape, 0.5, np.float32)
    m2 = GridMap.from_prior(m.heights, m.origin, m.res, prior_weight=2.0, confidence=conf)
    assert m2.weight[0, 10] == pytest.approx(1.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"res": 0.0}, "res"), ({"origin": (np.nan, 0.0)}, "origin"), ({"shape": (0, 3)}, "non-empty")],
)
def test_gridmap_rejects_bad_geometry(kwargs, match):
    args = {"shape": (4, 4), "origin": (0.0, 0.0), "res": 1.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        GridMap.empty(**args)


def test_fusion_params_validate():
    with pytest.raises(ValueError, match="weight_cap"):
        FusionParams(obs_weight=2.0, weight_cap=1.0)
    with pytest.raises(ValueError, match="obs_weight"):
        FusionParams(obs_weight=0.0)


def test_inputs_follow_the_contract():
    m = _prior()
    f = Fuser(m, FusionParams(window=SPEC), n_keypoints=N)
    pose = (20.0, 20.0, 0.4)
    inputs, win, _ = f.prepare(pose, IMG, None)
    assert inputs["image"].shape == (1, 3, 224, 224) and inputs["image"].dtype == np.float32
    assert inputs["height_map"].shape == (1, 1, SPEC.size, SPEC.size)
    assert inputs["known"].shape == (1, 1, SPEC.size, SPEC.size)
    assert inputs["keypoints"].shape == (1, N, 3) and inputs["kp_valid"].shape == (1, N)
    assert inputs["offset_in"].shape == (1, 3)
    np.testing.assert_array_equal(win, cut_window(m.heights, m.origin, m.res, pose[:2], pose[2], SPEC))
    # unknown -> 0 with known = 0 (no NaN reaches the model)
    known = inputs["known"][0, 0]
    assert np.isfinite(inputs["height_map"]).all()
    np.testing.assert_array_equal(known, np.isfinite(win))
    assert np.all(inputs["height_map"][0, 0][known == 0] == 0)


def test_keypoints_projected_into_the_window_and_padded():
    pose = (10.0, 10.0, np.pi / 2)  # heading north
    # ahead of the drone: inside; behind it: outside
    world = np.array([[10.0, 14.0, 7.0], [12.0, 12.0, 3.0], [10.0, 2.0, 1.0], [np.nan, 1.0, 1.0]])
    f = Fuser(_prior(), FusionParams(window=SPEC), n_keypoints=N)
    inputs, _, n_used = f.prepare(pose, IMG, world)
    assert n_used == 2
    want = world_to_window(world[:2], pose[:2], pose[2], SPEC)
    np.testing.assert_allclose(inputs["keypoints"][0, :2], want, atol=1e-5)
    np.testing.assert_array_equal(inputs["kp_valid"][0], [1, 1, 0, 0, 0, 0])
    assert np.all(inputs["keypoints"][0, 2:] == 0)
    # straight ahead, 4 m: v = 2 cells, u = W/2
    np.testing.assert_allclose(inputs["keypoints"][0, 0], [SPEC.size / 2, 2.0, 7.0], atol=1e-5)


def test_select_keypoints_keeps_the_most_precise_when_truncating():
    uvh = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4]], float)
    sigma = np.array([0.9, 0.1, 0.5, 0.2])
    kp, valid, n = select_keypoints(uvh, 2, 8, sigma)
    assert n == 2
    np.testing.assert_array_equal(kp[0, :, 2], [2, 4])
    kp, valid, n = select_keypoints(uvh, 10, 8)
    assert n == 4 and valid.sum() == 4 and kp.shape == (1, 10, 3)
    kp, valid, n = select_keypoints(np.zeros((0, 3)), 3, 8)
    assert n == 0 and valid.sum() == 0


def test_replace_blending_takes_the_model_output_and_keeps_the_rest():
    m = _prior(value=4.0)
    f = Fuser(m, FusionParams(window=SPEC, weight_cap=3.0, blend="replace"), n_keypoints=N)
    pose = (20.0, 20.0, 0.0)
    rows, cols, _, _ = window_sampled_cells(m.shape, m.origin, m.res, pose[:2], pose[2], SPEC)
    outside = np.ones(m.shape, bool)
    outside[rows, cols] = False
    before = m.heights.copy()
    f.step(ConstBackend(10.0), pose, IMG, None)
    np.testing.assert_allclose(m.heights[rows, cols], 10.0)  # M^r of this moment is the map of the next
    np.testing.assert_array_equal(m.heights[outside], before[outside])  # never seen: the prior (or NaN)
    f.step(ConstBackend(6.0), pose, IMG, None)
    np.testing.assert_allclose(m.heights[rows, cols], 6.0)
    np.testing.assert_allclose(m.weight[rows, cols], 3.0)  # 1 (prior) + 1 + 1, capped at 3
    assert np.all(m.count[rows, cols] == 2)
    with pytest.raises(ValueError, match="blend"):
        FusionParams(blend="max")


def test_blending_rule_unknown_takes_observation_known_averages():
    m = _prior(value=4.0)
    p = FusionParams(window=SPEC, prior_weight=1.0, obs_weight=1.0, weight_cap=3.0, blend="mean")
    f = Fuser(m, p, n_keypoints=N)
    b = ConstBackend(10.0)
    pose = (20.0, 20.0, 0.0)
    rows, cols, _, _ = window_sampled_cells(m.shape, m.origin, m.res, pose[:2], pose[2], SPEC)
    f.step(b, pose, IMG, None)
    # weighted mean of prior (w=1, 4 m) and observation (a=1, 10 m): 7 m, weight 2
    np.testing.assert_allclose(m.heights[rows, cols], 7.0)
    np.testing.assert_allclose(m.weight[rows, cols], 2.0)
    assert np.all(m.count[rows, cols] == 1)
    f.step(b, pose, IMG, None)  # 7 + (10 - 7) / 3 = 8, weight 3 (= cap)
    np.testing.assert_allclose(m.heights[rows, cols], 8.0, atol=1e-5)
    f.step(b, pose, IMG, None)  # capped weight 3: 8 + 2 / 4 = 8.5
    np.testing.assert_allclose(m.heights[rows, cols], 8.5, atol=1e-5)
    np.testing.assert_allclose(m.weight[rows, cols], 3.0)
    assert m.version == 3
    # cells never observed keep the prior exactly, unknown ones stay NaN
    untouched = np.ones(m.shape, bool)
    untouched[rows, cols] = False
    assert np.all(m.heights[untouched & (m.weight > 0)] == 4.0)
    assert np.isnan(m.heights[:, :5][untouched[:, :5]]).all()
    assert np.all(m.count[untouched] == 0)


def test_raise_blending_takes_a_higher_observation_at_once_and_averages_a_lower_one():
    m = _prior(value=4.0)
    f = Fuser(m, FusionParams(window=SPEC, weight_cap=3.0, blend="raise"), n_keypoints=N)
    pose = (20.0, 20.0, 0.0)
    rows, cols, _, _ = window_sampled_cells(m.shape, m.origin, m.res, pose[:2], pose[2], SPEC)
    f.step(ConstBackend(10.0), pose, IMG, None)  # above the prior: taken at once (mean would give 7)
    np.testing.assert_allclose(m.heights[rows, cols], 10.0)
    np.testing.assert_allclose(m.weight[rows, cols], 2.0)
    f.step(ConstBackend(4.0), pose, IMG, None)  # below: running mean, 10 + (4 - 10) / 3 = 8
    np.testing.assert_allclose(m.heights[rows, cols], 8.0, atol=1e-5)
    f.step(ConstBackend(8.5), pose, IMG, None)  # above again: at once
    np.testing.assert_allclose(m.heights[rows, cols], 8.5, atol=1e-5)
    assert np.all(m.count[rows, cols] == 3)


def test_unknown_prior_cell_takes_the_first_observation():
    m = GridMap.empty((30, 30), (0.0, 0.0), 2.0)
    f = Fuser(m, FusionParams(window=SPEC), n_keypoints=N)
    tile = f.step(ConstBackend(12.5), (30.0, 30.0, 1.0), IMG, None).tile
    rows, cols, _, _ = window_sampled_cells(m.shape, m.origin, m.res, (30.0, 30.0), 1.0, SPEC)
    np.testing.assert_allclose(m.heights[rows, cols], 12.5)
    assert tile is not None and tile.version == 1


def test_write_back_puts_window_cells_where_they_were_cut():
    # axis-aligned headings: the window cells coincide with global cells, so cut(write(x)) == x
    for yaw in (0.0, np.pi / 2, np.pi, -np.pi / 2):
        m = GridMap.empty((40, 40), (0.0, 0.0), 2.0)
        f = Fuser(m, FusionParams(window=SPEC), n_keypoints=N)
        pose = (40.0, 40.0, yaw)
        res = f.step(PatternBackend(), pose, IMG, None)
        back = cut_window(m.heights, m.origin, m.res, pose[:2], yaw, SPEC)
        np.testing.assert_allclose(back, res.window_out, atol=1e-4, err_msg=f"yaw {yaw}")


def test_sampled_write_back_is_the_exact_inverse_of_the_cut_at_any_heading():
    """A window cut from a map and written straight back leaves the map as it was when each window cell
    goes to the global cell it was sampled from; the footprint write moves edges when rotated."""
    rng = np.random.default_rng(3)
    truth = np.where(rng.random((40, 40)) < 0.3, 9.0, 0.0).astype(np.float32)
    spec = WindowSpec(size=12, cell=2.0)
    moved = 0
    for yaw in (0.0, 0.4, np.pi / 4, 2.0, -2.7):
        pose = (40.0, 38.0, yaw)
        win = cut_window(truth, (0.0, 0.0), 2.0, pose[:2], yaw, spec)
        m = GridMap.from_prior(truth.copy(), (0.0, 0.0), 2.0)
        Fuser(m, FusionParams(window=spec, blend="replace"), n_keypoints=N).write_back(pose, win)
        np.testing.assert_array_equal(m.heights, truth, err_msg=f"yaw {yaw}")
        # each global cell taking the window cell over its centre instead moves edges
        rows, cols, i, j = window_footprint((40, 40), (0.0, 0.0), 2.0, pose[:2], yaw, spec)
        moved += int(np.sum(win[i, j] != truth[rows, cols]))
        rows, cols, i, j = window_sampled_cells((40, 40), (0.0, 0.0), 2.0, pose[:2], yaw, spec)
        assert len(set(zip(rows.tolist(), cols.tolist()))) == rows.size  # one window cell per global cell
        foot = window_footprint((40, 40), (0.0, 0.0), 2.0, pose[:2], yaw, spec)[0].size
        assert rows.size >= 0.8 * foot  # few global cells of the footprint are left out
    assert moved > 0


def test_tile_is_the_bounding_box_of_changed_cells():
    m = _prior()
    before = m.copy()
    f = Fuser(m, FusionParams(window=SPEC), n_keypoints=N)
    tile = f.step(ConstBackend(9.0), (30.0, 24.0, 0.7), IMG, None).tile
    assert tile is not None
    changed = (m.count != before.count).nonzero()
    assert tile.r0 == changed[0].min() and tile.c0 == changed[1].min()
    h, w = tile.heights.shape
    assert tile.r0 + h == changed[0].max() + 1 and tile.c0 + w == changed[1].max() + 1
    np.testing.assert_array_equal(tile.heights, m.heights[tile.r0 : tile.r0 + h, tile.c0 : tile.c0 + w])
    assert tile.confidence.min() >= 0 and tile.confidence.max() <= 1
    assert tile.map_shape == m.shape and tile.origin == m.origin


def test_window_outside_the_map_changes_nothing():
    m = _prior()
    before = m.copy()
    f = Fuser(m, FusionParams(window=SPEC), n_keypoints=N)
    res = f.step(ConstBackend(), (-500.0, -500.0, 0.0), IMG, None)
    assert res.tile is None
    np.testing.assert_array_equal(m.heights, before.heights)


def test_offset_out_is_carried_to_the_next_offset_in():
    f = Fuser(_prior(), FusionParams(window=SPEC), n_keypoints=N)
    b = ConstBackend()
    for _ in range(3):
        f.step(b, (20.0, 20.0, 0.0), IMG, None)
    np.testing.assert_array_equal([s["offset_in"][0, 0] for s in b.seen], [0.0, 1.0, 2.0])
    f.reset_state()
    f.step(b, (20.0, 20.0, 0.0), IMG, None)
    assert b.seen[-1]["offset_in"][0, 0] == 0.0


def test_the_global_map_is_the_map_memory():
    # what one moment writes is what the next moment reads
    m = GridMap.empty((40, 40), (0.0, 0.0), 2.0)
    f = Fuser(m, FusionParams(window=SPEC), n_keypoints=N)
    b = ConstBackend(6.0)
    f.step(b, (40.0, 40.0, 0.0), IMG, None)
    f.step(b, (42.0, 40.0, 0.0), IMG, None)  # 1 cell forward (east)
    second = b.seen[1]
    assert second["known"][0, 0, :-1].all()  # the window moved 1 cell: all but its far row was written
    np.testing.assert_allclose(second["height_map"][0, 0, :-1], 6.0)


def test_non_finite_model_output_is_not_written():
    class NanBackend(ConstBackend):
        def _run(self, inputs):
            out = super()._run(inputs)
            out["height_out"][0, 0, 0, :] = np.nan
            out["offset_out"][:] = np.inf
            return out

    m = _prior()
    f = Fuser(m, FusionParams(window=SPEC), n_keypoints=N)
    f.step(NanBackend(), (20.0, 20.0, 0.0), IMG, None)
    assert np.isfinite(m.heights[:, 5:]).all()
    np.testing.assert_array_equal(f.offset, 0.0)


def test_depth_model_needs_depth():
    f = Fuser(_prior(), FusionParams(window=SPEC), n_keypoints=N, uses_depth=True)
    with pytest.raises(ValueError, match="depth"):
        f.prepare((20.0, 20.0, 0.0), IMG, None)
    d = np.full((120, 160), 30.0, np.float32)
    d[0, 0] = np.inf
    inputs, _, _ = f.prepare((20.0, 20.0, 0.0), IMG, None, depth=d)
    assert inputs["depth"].shape == (1, 1, 224, 224)
    assert prepare_depth(np.array([[np.nan]], np.float32))[0, 0, 0, 0] == np.inf


def test_prepare_image_resizes_and_scales():
    img = np.full((480, 640, 3), 255, np.uint8)
    img[..., 1] = 0
    x = prepare_image(img)
    assert x.shape == (1, 3, 224, 224) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, 0], 1.0)
    np.testing.assert_allclose(x[0, 1], 0.0)
    with pytest.raises(ValueError, match="RGB"):
        prepare_image(np.zeros((4, 4, 2), np.uint8))


def test_pose_from_camera_heading():
    # camera looking east and 30 degrees down: yaw 0
    pitch = np.deg2rad(30)
    z = np.array([np.cos(pitch), 0, -np.sin(pitch)])  # optical axis
    x = np.array([0, -1.0, 0])  # image right = south
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = [5, 6, 30]
    px, py, yaw = pose_from_camera(T)
    assert (px, py) == (5, 6) and yaw == pytest.approx(0.0, abs=1e-9)
    # straight down, image top towards north: yaw = pi / 2
    T2 = np.eye(4)
    T2[:3, :3] = np.stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]], axis=1)
    assert pose_from_camera(T2)[2] == pytest.approx(np.pi / 2)


def test_bad_pose_is_rejected():
    f = Fuser(_prior(), FusionParams(window=SPEC), n_keypoints=N)
    with pytest.raises(ValueError, match="pose"):
        f.prepare((np.nan, 0.0, 0.0), IMG, None)


def test_grid_keypoint_floor_raises_the_global_cell_each_keypoint_lies_in():
    from services.mapper.fusion import grid_keypoint_floor

    kp = np.array([[25.0, 21.0, 12.0], [25.9, 21.5, 6.0], [23.0, 27.0, 0.5], [90.0, 20.0, 30.0]])
    sig = np.array([1.0, 0.5, 0.1, 1.0])
    got = grid_keypoint_floor(kp, sig, 2.0, (0.0, 0.0), 2.0, (16, 40))
    assert got is not None
    box, floor = got
    assert box == (10, 14, 11, 13) and floor.shape == (4, 2)  # the far point is off the 16 x 40 map
    assert floor[10 - 10, 12 - 11] == pytest.approx(10.0)  # cell (10, 12): max(12 - 2, 6 - 1)
    assert floor[13 - 10, 11 - 11] == pytest.approx(0.3)  # cell (13, 11): 0.5 - 2 x 0.1
    assert np.isfinite(floor).sum() == 2
    assert grid_keypoint_floor(kp[2:3], sig[2:3], 6.0, (0.0, 0.0), 2.0, (16, 40)) is None  # bound <= 0
    # through the fuser, after the blend: the cell the keypoint lies in, whatever the window's heading
    for yaw in (0.0, 0.5, np.pi / 4):
        m = _prior(value=0.0)
        f = Fuser(m, FusionParams(window=SPEC, kp_floor=2.0), n_keypoints=N)
        res = f.step(ConstBackend(0.0), (20.0, 20.0, yaw), IMG, kp[:1], sig[:1])
        assert m.heights[10, 12] == pytest.approx(10.0)
        assert np.sum(m.heights > 0) == 1
        assert res.tile is not None and res.tile.box[0] <= 10 < res.tile.box[1]
        assert res.tile.heights[10 - res.tile.r0, 12 - res.tile.c0] == pytest.approx(10.0)
    # a cell already higher is not lowered; an unknown cell stays unknown
    m = _prior(value=15.0)
    m.heights[10, 12] = np.nan
    f = Fuser(m, FusionParams(window=SPEC, kp_floor=2.0), n_keypoints=N)
    assert f.raise_floor(kp[:2], sig[:2]) is None and np.isnan(m.heights[10, 12])


def view_at(x: float, y: float, z: float, yaw: float = 0.0, pitch_deg: float = 30.0) -> CameraView:
    """The simulator's camera (224 x 224, 90 degree field of view) at a pose."""
    from sim import render

    T = render.camera_pose(x, y, z, yaw, np.deg2rad(pitch_deg))
    return CameraView(T, tuple(render.camera_intrinsics(224, 224)), 224, 224)


def test_view_mask_writes_only_the_window_cells_the_camera_saw():
    spec = WindowSpec(size=20, cell=2.0)
    pose = (4.0, 41.0, 0.0)
    view = view_at(4.0, 41.0, 10.0)
    win = np.full((20, 20), 20.0, np.float32)
    vis = visible_only(win, pose, view, spec)
    # the near corners (close ahead, far to the side) are outside a 90 degree image; far ahead is in
    assert np.isnan(vis[0, 0]) and np.isnan(vis[0, 19]) and np.isnan(vis[2, 0])
    assert np.all(vis[10:, 5:15] == 20.0) and np.all(vis[1, 7:13] == 20.0)
    assert np.all(np.isnan(vis[0]))  # 1 m ahead is under the camera's lower edge (2.7 m ahead at 10 m)
    assert 0.6 < np.isfinite(vis).mean() < 0.9
    # cell centres projected by hand: in front of the camera and inside the image
    T = view.world_T_camera
    centres = window_cell_centers(pose[:2], pose[2], spec).reshape(-1, 2)
    pc = (np.c_[centres, np.zeros(len(centres))] - T[:3, 3]) @ T[:3, :3]
    fx, fy, cx, cy = view.intrinsics
    u, v = fx * pc[:, 0] / pc[:, 2] + cx, fy * pc[:, 1] / pc[:, 2] + cy
    ground = ((pc[:, 2] > 0.1) & (u >= 0) & (u < 224) & (v >= 0) & (v < 224)).reshape(20, 20)
    assert np.all(np.isfinite(vis)[ground])  # every cell whose ground is in view is kept
    # through the fuser: unseen cells keep the prior, seen ones take the model's 20 m (raise)
    m = _prior(value=0.0)
    f = Fuser(m, FusionParams(window=spec, carve=False, blend="raise"), n_keypoints=N)
    f.step(ConstBackend(20.0, w=20), pose, IMG, None, view=view)
    rows, cols, i, j = window_sampled_cells(m.shape, m.origin, m.res, pose[:2], pose[2], spec)
    keep = np.isfinite(m.heights[rows, cols])
    seen = np.isfinite(vis[i, j])
    assert np.all(m.heights[rows, cols][seen & keep] == 20.0)
    assert np.all(m.heights[rows, cols][~seen & keep] == 0.0) and (~seen & keep).sum() > 10


def test_keypoint_support_writes_only_the_cells_near_a_keypoint():
    """support_m 4 on 2 m cells: a radius of 2 cells around each valid keypoint; without keypoints the
    model writes nothing; the cells left out keep the prior's height."""
    win = np.full((8, 8), 20.0, np.float32)
    kp = np.array([[2.5, 3.5, 9.0], [7.5, 7.5, 0.0]])
    out = supported_only(win, kp, np.array([1.0, 0.0]), 2.0)
    v, u = np.mgrid[0:8, 0:8] + 0.5
    near = (u - 2.5) ** 2 + (v - 3.5) ** 2 <= 4.0
    assert near.sum() == 13 and np.all(out[near] == 20.0) and np.all(np.isnan(out[~near]))
    assert np.all(np.isnan(supported_only(win, kp, np.zeros(2), 2.0)))
    with pytest.raises(ValueError, match="support_m"):
        FusionParams(support_m=-1.0)
    # through the fuser: a keypoint 7 m ahead on the centre line, the model says 20 m everywhere
    m = _prior(value=0.0)
    pose = (20.0, 40.0, 0.0)
    f = Fuser(m, FusionParams(window=SPEC, carve=False, kp_floor=0.0, support_m=4.0), n_keypoints=N)
    f.step(ConstBackend(20.0), pose, IMG, np.array([[27.0, 40.0, 1.0]]))
    raised = m.heights == 20.0
    ys, xs = (np.nonzero(raised)[0] + 0.5) * 2.0, (np.nonzero(raised)[1] + 0.5) * 2.0
    assert 4 <= raised.sum() <= 16 and np.all(np.hypot(xs - 27.0, ys - 40.0) <= 4.0 + 2.0 * np.sqrt(2))
    assert np.nansum(m.heights[~raised]) == 0.0


def test_carving_lowers_a_hallucinated_block_under_the_keypoint_rays():
    # the model says 20 m across its whole window; ground keypoints 40 m east seen from 10 m up
    pose = (4.0, 41.0, 0.0)
    view = view_at(4.0, 41.0, 10.0)
    kp = np.array([[44.0, y, 0.0] for y in np.arange(37.0, 45.5, 0.5)])
    sig = np.full(len(kp), 0.1)
    spec = WindowSpec(size=20, cell=2.0)
    runs = {}
    for name, params, v in (  # raise: the model's 20 m is taken at once
        ("carve", FusionParams(window=spec, blend="raise"), view),
        ("off", FusionParams(window=spec, carve=False, blend="raise"), view),
        ("no view", FusionParams(window=spec, blend="raise"), None),
    ):
        m = _prior(value=0.0)
        f = Fuser(m, params, n_keypoints=N)
        res = f.step(ConstBackend(20.0, w=20), pose, IMG, kp, sig, view=v)
        runs[name] = (m.heights.copy(), res.tile)
    hallucinated = runs["off"][0]
    rows, cols, _, _ = window_sampled_cells(hallucinated.shape, (0.0, 0.0), 2.0, pose[:2], pose[2], spec)
    blind = runs["no view"][0][rows, cols]
    assert np.all(blind[np.isfinite(blind)] == 20.0)  # no view: every window cell written, none carved
    h, tile = runs["carve"]
    assert hallucinated[20, 10] == 20.0
    lowered = h < hallucinated
    assert lowered.sum() >= 10
    rows = np.flatnonzero(lowered.any(axis=1))
    assert rows.min() >= 18 and rows.max() <= 22  # only under the fan of rays (y 37..45)
    # each lowered cell is at most as high as the ray over it, give or take the 3 x 3 neighbourhood
    r, c = np.nonzero(lowered)
    x_far = 2.0 * c  # the ray descends 0.25 m per metre east, from 10 m over x = 4
    assert np.all(h[r, c] <= 10.0 - 0.25 * (x_far - 4.0 - 2.0 * 2.0) + 1e-3)
    assert np.all(h[r, c] >= 0.0)
    # the tile covers every changed cell
    assert tile.version == 1  # one moment, one version, carving or not
    th, tw = tile.heights.shape
    assert tile.r0 <= r.min() and r.max() < tile.r0 + th and tile.c0 <= c.min() and c.max() < tile.c0 + tw
    np.testing.assert_array_equal(tile.heights, h[tile.r0 : tile.r0 + th, tile.c0 : tile.c0 + tw])


def test_carving_keeps_the_keypoint_floor_and_the_evidence_resets_with_the_map():
    spec = WindowSpec(size=20, cell=2.0)
    m = _prior(value=0.0)
    f = Fuser(m, FusionParams(window=spec, kp_floor=2.0), n_keypoints=N)
    ground = [[44.0, y, 0.0] for y in np.arange(37.0, 45.5, 0.5)]
    # a 9 m point inside the ray fan: its cell keeps 9 - 2 x 0.2 although rays pass lower beside it
    kp = np.array([*ground, [30.5, 41.0, 9.0]])
    sig = np.array([0.1] * len(ground) + [0.2])
    f.step(ConstBackend(20.0, w=20), (4.0, 41.0, 0.0), IMG, kp, sig, view=view_at(4.0, 41.0, 10.0))
    assert m.heights[20, 15] == pytest.approx(8.6)
    assert f.free is not None and np.isfinite(f.free.evidence).any()
    f.set_map(_prior(value=0.0))
    assert f.free is None


def test_a_carved_cell_raised_again_by_the_model_is_carved_again():
    spec = WindowSpec(size=20, cell=2.0)
    m = _prior(value=0.0)
    f = Fuser(m, FusionParams(window=spec, blend="raise"), n_keypoints=N)
    pose, view = (4.0, 41.0, 0.0), view_at(4.0, 41.0, 10.0)
    kp = np.array([[44.0, y, 0.0] for y in np.arange(37.0, 45.5, 0.5)])
    f.step(ConstBackend(20.0, w=20), pose, IMG, kp, np.full(len(kp), 0.1), view=view)
    carved = m.heights.copy()
    lowered = carved < 20.0
    lowered &= np.isfinite(carved)
    window = np.zeros(m.shape, bool)
    rows, cols, _, _ = window_sampled_cells(m.shape, m.origin, m.res, pose[:2], pose[2], spec)
    window[rows, cols] = True
    lowered &= window  # cells the model raised to 20 m and the rays took down
    assert lowered.sum() >= 10
    # the next moment sees no keypoints; the model raises its window to 20 m again
    res = f.step(ConstBackend(20.0, w=20), pose, IMG, None, view=view)
    np.testing.assert_array_equal(m.heights[lowered], carved[lowered])
    assert res.tile is not None and res.tile.version == 2
    # without the view nothing is masked or carved: the raise stands
    f.step(ConstBackend(20.0, w=20), pose, IMG, None)
    assert np.all(m.heights[lowered] == 20.0)


@pytest.mark.parametrize(("res", "n_cells"), [(1.0, 1600), (0.5, 6400), (4.0, 100)])
def test_a_prior_of_another_resolution_is_cut_and_written_back_whole(res, n_cells):
    """A 20 x 2 m window on a 1 m prior writes all ~1,600 map cells under it, not ~400 (one in four);
    the window keeps its 2 m cells, the model sees the max of the map cells under each."""
    spec = WindowSpec(size=20, cell=2.0)
    n = int(round(160.0 / res))
    h = np.full((n, n), 5.0, np.float32)
    h[int(round(100.0 / res)), int(round(100.0 / res))] = 30.0  # a 30 m mast 20 m ahead (yaw pi/2)
    m = GridMap.from_prior(h, (0.0, 0.0), res)
    pose = (100.0, 80.0, np.pi / 2)
    backend = ConstBackend(12.5, w=spec.size)
    f = Fuser(m, FusionParams(window=spec, kp_floor=0.0, blend="replace"), n_keypoints=N)
    f.step(backend, pose, IMG, None)
    seen = backend.seen[0]["height_map"][0, 0]
    assert seen.shape == (20, 20) and seen.max() == 30.0  # the mast's window cell, at any map cell
    assert np.count_nonzero(seen == 30.0) == max(1, round(res / 2.0) ** 2)  # a 4 m cell: 2 x 2 window cells
    rows, cols, _, _ = window_footprint(m.shape, m.origin, res, pose[:2], pose[2], spec)
    assert rows.size == n_cells
    assert np.all(m.heights[rows, cols] == 12.5) and np.all(m.count[rows, cols] == 1)
    written = int(np.count_nonzero(m.count))
    assert written == n_cells if res <= 2.0 else n_cells <= written <= n_cells + 2 * 20
    assert np.all(m.heights[m.count == 0] == h[m.count == 0])  # the rest is the prior


def test_a_flat_one_metre_prior_cut_and_written_back_unchanged_is_unchanged():
    h = np.full((160, 160), 7.25, np.float32)
    m = GridMap.from_prior(h.copy(), (0.0, 0.0), 1.0)
    f = Fuser(m, FusionParams(window=WindowSpec(20, 2.0), kp_floor=0.0), n_keypoints=N)
    for yaw in (0.0, 0.6, np.pi / 4, -2.0):
        _, win, _ = f.prepare((80.0, 80.0, yaw), IMG, None)
        f.write_back((80.0, 80.0, yaw), win)
    np.testing.assert_array_equal(m.heights, h)
    assert np.count_nonzero(m.count) > 0.9 * 40 * 40 * 2  # four windows, overlapping
