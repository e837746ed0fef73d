"""Navigation episodes: outcomes on scenes with known answers, the mapping methods, the Table 3 CLI."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from common.configcli import parse_config
from common.window import WindowSpec
from pipeline import episodes as E
from pipeline import methods as M
from pipeline import navigate
from pipeline import runner as R
from pipeline.keypoints import Sensor
from services.mapper.backends import Backend
from services.mapper.fusion import FusionParams
from services.planner.core import PlannerCore
from services.planner.costmap import build_weights
from sim import city as simcity
from sim.kinematics import Body, Kinematics
from tests.sim.scenes import box_city

ALT = 20.0
WALL = (70.0, 80.0, 16.0, 80.0, 40.0)  # a 40 m wall across the direct line, gaps north and south


START, GOAL = (21.0, 49.0), (141.0, 49.0)


def scene_episode(city, prior: np.ndarray) -> E.Episode:
    """An episode from START to GOAL at ALT on a synthetic ``city`` with a given ``prior``."""
    true = city.height_map()
    cm = E.costmap_for(False, ALT)
    pl = PlannerCore(cm)
    pl.set_map(E.map_msg(0.0, 0.0, 2.0, true))
    pl.set_goal(*GOAL)
    pl.set_pose(*START)
    return E.Episode(
        style="test",
        city_seed=0,
        seed=0,
        altitude=ALT,
        indoor=False,
        origin=(0.0, 0.0),
        res=2.0,
        true_map=true,
        prior=prior,
        prior_share=float(np.mean(np.abs(prior - true) > 1)),
        start=START,
        goal=GOAL,
        shortest_m=float(pl.plan().cost),
        costmap=cm,
    )


def wall_episode(prior_kind: str = "deleted"):
    """A 160 m x 96 m scene; the start and goal are on either side of the wall."""
    city = box_city(160.0, 96.0, [WALL])
    true = city.height_map()
    prior = np.zeros_like(true) if prior_kind == "deleted" else true.copy()
    return city, scene_episode(city, prior)


def test_true_map_reaches_the_goal_along_the_shortest_path():
    city, ep = wall_episode()
    r = R.run_episode(city, ep, M.TrueMapMethod())
    assert r.outcome == "success", r.reason
    assert ep.shortest_m > 120.0 + 10.0  # the wall forces a detour
    assert r.flown_m == pytest.approx(ep.shortest_m, rel=0.06)
    # the drone never entered a blocked cell
    xy = r.trajectory[:, :2]
    rc = np.floor(xy[:, ::-1] / ep.res).astype(int)
    assert not ep.blocked_true()[rc[:, 0], rc[:, 1]].any()


def test_prior_without_the_wall_collides_with_it():
    city, ep = wall_episode()
    r = R.run_episode(city, ep, M.PriorMethod())
    assert r.outcome == "collision"
    assert "40.0 m" in r.reason
    assert 70.0 - 21.0 - 1.0 <= r.flown_m <= 70.0 - 21.0 + 1.0  # it hits the wall's west face


def test_depth_projection_sees_the_wall_and_flies_around_it():
    city, ep = wall_episode()
    m = M.DepthProjection()
    r = R.run_episode(city, ep, m)
    assert r.outcome == "success", r.reason
    # the wall's west face (column 35, rows 8..39) is now an obstacle in the belief
    face = m.belief[10:38, 35]
    assert np.all(face + ep.costmap.clearance >= ALT)
    assert r.map_l1_m < r.prior_l1_m


def test_depth_projection_carves_a_phantom_building():
    city = box_city(160.0, 96.0, [])
    true = city.height_map()
    prior = true.copy()
    prior[20:28, 30:36] = 35.0  # a phantom building 60-72 m east, 40-56 m north
    ep = scene_episode(city, prior)
    m = M.DepthProjection()
    m.reset(ep)
    sensor = Sensor(city, ep, WindowSpec(20, 2.0))
    body = Body(30.0, 48.0, ALT, yaw=0.0)
    kin = Kinematics(pitch=math.radians(30))
    obs = E.Observation(0, 0, body.pose(), ALT, body.camera(kin), sensor.intr)
    box = m.observe(sensor.observe(obs, m.needs))
    assert box is not None
    assert np.all(m.belief[20:28, 30:36] < 2.0)  # carved down to near the ground (35 m before)
    assert np.all(m.belief[:, :14] == prior[:, :14])  # behind the drone (x < 28 m) nothing changed


def test_kp_carve_lowers_a_phantom_building_that_kp_fusion_keeps():
    city = box_city(160.0, 96.0, [])
    prior = city.height_map()
    prior[20:28, 30:36] = 35.0  # a phantom building 60-72 m east, 40-56 m north
    ep = scene_episode(city, prior)
    beliefs = {}
    for m in (M.KeypointFusion(), M.make_method("kp_carve")):
        m.reset(ep)
        # cameras at x = 40 m, 20 m up, every 0.25 m from y = 39 to 57, each with a ground point due east
        # at x = 100 m: the rays cross every 0.5 m sub-cell of the phantom, at 20 (100 - x) / 60 m
        for k, y in enumerate(np.arange(39.0, 57.25, 0.25)):
            T = np.eye(4)
            T[:3, 3] = (40.0, y, ALT)
            obs = E.Observation(k, k, (40.0, y, 0.0), ALT, T, np.zeros(4, np.float32))
            obs.kp_world, obs.kp_sigma = np.array([[100.0, y, 0.0]]), np.array([0.1])
            m.observe(obs)
        beliefs[m.name] = m.belief[20:28, 30:36]
    assert np.all(beliefs["kp_fusion"] == 35.0)  # no keypoint lies in the phantom
    carved = beliefs["kp_carve"]
    west = 60.0 + 2.0 * np.arange(6)  # each cell's bound: the highest ray over it, at its west edge
    np.testing.assert_allclose(carved, np.broadcast_to(20.0 * (100.0 - west) / 60.0, carved.shape), atol=0.2)
    assert np.all(carved + ep.costmap.clearance < ALT)


def test_kp_fusion_takes_the_median_keypoint_height():
    city, ep = wall_episode()
    m = M.KeypointFusion()
    m.reset(ep)
    obs = E.Observation(0, 0, (21.0, 49.0, 0.0), ALT, np.eye(4), np.zeros(4, np.float32))
    obs.kp_world = np.array([[71.0, 41.0, 30.0], [71.5, 41.5, 10.0], [71.2, 40.2, 12.0], [5.0, 5.0, -3.0]])
    box = m.observe(obs)
    assert m.belief[20, 35] == pytest.approx(12.0)
    assert m.belief[2, 2] == 0.0  # clipped at the ground
    assert box == (20, 21, 35, 36)  # the ground point changed nothing


def test_depth_noise_is_monocular_like_and_seeded():
    city, ep = wall_episode()
    sensor = Sensor(city, ep, WindowSpec(20, 2.0))
    T = Body(30.0, 48.0, ALT).camera(Kinematics())
    _, depth = sensor.frame(T, (30.0, 48.0, 0.0), frozenset({"depth"}))
    noise = M.DepthNoise()
    a = noise.apply(depth, np.random.default_rng(1))
    b = noise.apply(depth, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    fin = np.isfinite(depth) & np.isfinite(a)
    ratio = a[fin] / depth[fin]
    assert 0.7 < np.median(ratio) < 1.3
    absrel = np.median(np.abs(ratio - 1))
    assert 0.03 < absrel < 0.4  # a few to tens of per cent, like single-image depth networks
    assert np.median(a[~np.isfinite(depth)]) > 200.0  # the sky stays far (smeared at the horizon)


def test_no_path_and_timeout_are_counted_apart():
    city, ep = wall_episode()
    closed = ep.prior.copy()
    closed[:, 40] = 50.0  # a wall from border to border in the belief
    r = R.run_episode(city, E.Episode(**{**ep.__dict__, "prior": closed}), M.PriorMethod())
    assert r.outcome == "no_path" and r.reason == "goal unreachable"
    r = R.run_episode(city, ep, M.TrueMapMethod(), R.RunConfig(budget_factor=0.2, budget_slack=0))
    assert r.outcome == "timeout"


def test_make_episode_start_and_goal_are_free_and_connected():
    city = simcity.generate("sprawl_blocks", 9001, size_m=256.0)
    ep = E.make_episode(city, 3, ALT, dist_m=(60.0, 150.0))
    again = E.make_episode(city, 3, ALT, dist_m=(60.0, 150.0))
    assert (ep.start, ep.goal) == (again.start, again.goal)
    for grid in (ep.true_map, ep.prior):
        w = build_weights(grid, ep.res, ep.costmap)
        for p in (ep.start, ep.goal):
            assert w[ep.cell(*p)] > 0
    d = math.dist(ep.start, ep.goal)
    assert 60.0 <= d <= 150.0 and ep.shortest_m >= d - ep.res * 1.5
    assert 0.25 <= ep.prior_share <= 0.4


class IdentityBackend(Backend):
    """A stand-in model: returns the map it was given (known cells), records the inputs."""

    kind = "fake"
    n_keypoints = 50
    window = 20

    def __init__(self) -> None:
        self.calls: list[dict] = []

    def _run(self, inputs):
        self.calls.append(inputs)
        hm = inputs["height_map"]
        return {"height_out": hm, "height_coarse": hm, "offset_out": np.zeros((1, 3), np.float32)}


def test_vgf_method_drives_the_mappers_fusion_core():
    city, ep = wall_episode(prior_kind="true")
    fake = IdentityBackend()
    m = M.VgfMethod(backend=fake)
    assert m.needs == {"rgb", "keypoints"} and m.name == "vgf_rgb"
    r = R.run_episode(city, ep, m)
    assert r.outcome == "success", r.reason
    assert len(fake.calls) == r.moments
    first = fake.calls[0]
    assert first["image"].shape == (1, 3, 224, 224) and first["keypoints"].shape == (1, 50, 3)
    assert first["kp_valid"].sum() > 10  # simulated SLAM points inside the window
    # identity model: the map is unchanged up to the nearest-cell resampling of rotated windows at edges
    assert np.mean(np.abs(m.belief - ep.true_map) > 0.5) < 0.03


def test_navigate_cli_writes_table_csv_and_json(tmp_path):
    out = tmp_path / "t3"
    rc = navigate.main(
        [
            "--styles",
            "sprawl_blocks",
            "--altitudes",
            "20",
            "--episodes",
            "2",
            "--cities",
            "1",
            "--methods",
            "true_map",
            "prior",
            "--size-m",
            "256",
            "--out",
            str(out),
            "--json",
            str(out / "t3.json"),
            "--fusion.weight-cap",
            "4",
            "--costmap.margin-m",
            "2",
            "--log-level",
            "WARNING",
        ]
    )
    assert rc == 0
    doc = json.loads((out / "t3.json").read_text())
    assert set(doc) == {"rows", "config"}
    rows = {(r["method"], r["style"], str(r["altitude"])): r for r in doc["rows"]}
    for key in navigate.ROW_KEYS:
        assert all(key in r for r in doc["rows"])
    tm = rows[("true_map", "sprawl_blocks", "20.0")]
    assert tm["episodes"] == 2 and tm["success"] == 2
    pr = rows[("prior", "sprawl_blocks", "20.0")]
    assert pr["success"] + pr["collisions"] + pr["timeouts"] + pr["no_path"] == pr["episodes"] == 2
    assert "| true_map | 100% (n=2)" in (out / "table3.md").read_text()
    assert (out / "episodes.csv").read_text().count("\n") == 1 + 4
    assert doc["config"]["methods"] == ["true_map", "prior"]
    assert doc["config"]["city_seed_base"] == navigate.CITY_SEED_BASE
    fusion = {k: v for k, v in dataclasses.asdict(FusionParams(weight_cap=4.0)).items() if k != "window"}
    assert doc["config"]["fusion"] == fusion and fusion["weight_cap"] == 4.0 and fusion["blend"] == "raise"
    assert doc["config"]["costmap"] == {"margin_m": 2.0} and doc["config"]["margin_m"]["indoor"] == 2.0
    assert doc["config"]["escape_m"] == {"outdoor": 6.0, "indoor": 0.75}
    assert doc["config"]["run"]["sub"] == R.RunConfig.sub


def test_navigate_config_nests_fusion_and_costmap_as_dotted_options():
    cfg = parse_config(
        navigate.NavigateConfig,
        [
            "--fusion.blend",
            "mean",
            "--no-fusion.carve",
            "--costmap.margin-m",
            "1.5",
            "--costmap.standoff-m",
            "4",
        ],
    )
    assert cfg.fusion == FusionParams(blend="mean", carve=False)
    assert cfg.fusion_fields()["blend"] == "mean" and "window" not in cfg.fusion_fields()
    assert cfg.costmap_overrides() == {"margin_m": 1.5}  # the standoff goes to make_episode apart
    assert cfg.costmap.standoff_m == 4.0
    # the README's Table 3 flags
    cfg = parse_config(
        navigate.NavigateConfig,
        "--styles sprawl_blocks indoor --altitudes 20 30 --episodes 3 --cities 1 --city-seed-base 9100 "
        "--methods prior kp_fusion vgf_rgb --keypoints slam --workers 2 --out o --json o/t.json".split(),
    )
    assert (cfg.styles, cfg.altitudes, cfg.episodes, cfg.cities) == (
        ["sprawl_blocks", "indoor"],
        [20.0, 30.0],
        3,
        1,
    )
    assert (cfg.city_seed_base, cfg.methods, cfg.keypoints, cfg.workers) == (
        9100,
        ["prior", "kp_fusion", "vgf_rgb"],
        "slam",
        2,
    )
    quick = parse_config(navigate.NavigateConfig, ["--quick", "--episodes", "5"])
    assert (quick.styles, quick.altitudes, quick.episodes, quick.size_m) == (
        [simcity.TEST_STYLES[0], "indoor"],
        [20.0],
        2,
        384.0,
    )


@pytest.mark.parametrize(
    "argv",
    [
        ["--fusion", "weight_cap=4"],  # the old KEY=VALUE form: ambiguous among --fusion.*
        ["--blend", "mean"],  # now --fusion.blend
        ["--styles", "atlantis"],
        ["--methods", "oracle"],
        ["--dist-m", "60"],
        ["--costmap.flight-altitude", "25"],  # set per episode
        ["--fusion.window.size", "10"],  # the model's
        ["--live", "--methods", "true_map"],  # does not fly live
    ],
)
def test_navigate_rejects_bad_options_with_status_2(argv, tmp_path):
    with pytest.raises(SystemExit) as e:
        navigate.main([*argv, "--quick", "--out", str(tmp_path)])
    assert e.value.code == 2


def test_every_registered_method_is_built_by_name(tmp_path):
    assert M.METHODS[:2] == ("true_map", "prior") and M.LEARNED == ("vgf_rgb", "vgf_rgbd")
    for name in M.METHODS:
        if name in M.LEARNED:
            with pytest.raises(FileNotFoundError, match=name):
                M.make_method(name, models_dir=tmp_path)  # no model there
            continue
        assert M.make_method(name).name == name
    assert M.make_method("kp_carve").carve_sigma == FusionParams().carve_sigma
    assert M.make_method("depth_noisy").noise == M.DepthNoise()
    with pytest.raises(ValueError, match="unknown mapping method"):
        M.make_method("oracle")


def test_plan_tasks_city_seed_base_moves_every_city():
    a = navigate.plan_tasks(["sprawl_blocks"], [20.0], 4, 2, indoor=True)
    b = navigate.plan_tasks(["sprawl_blocks"], [20.0], 4, 2, indoor=True, city_seed_base=9100)
    assert [t[1] for t in a] == [9000, 9001, 9000, 9001] * 2
    assert [t[1] for t in b] == [9100, 9101, 9100, 9101] * 2
    assert [(t[0], t[2], t[3]) for t in a] == [(t[0], t[2], t[3]) for t in b]


def _at_res(ep: E.Episode, k: int) -> E.Episode:
    """``ep`` on a map of cells ``k`` times finer (each 2 m cell split in k x k, same world)."""

    def fine(a: np.ndarray) -> np.ndarray:
        return np.repeat(np.repeat(a, k, axis=0), k, axis=1)

    return dataclasses.replace(ep, res=ep.res / k, true_map=fine(ep.true_map), prior=fine(ep.prior))


def test_vgf_method_keeps_the_models_2m_window_on_a_1m_map():
    """On a 1 m map the model still gets 20 x 2 m cells (not 20 x 1 m), and every 1 m cell under the
    window is written back (the identity model leaves the map as it was, up to rotated edges)."""
    city, ep2 = wall_episode(prior_kind="true")
    ep = _at_res(ep2, 2)
    fake = IdentityBackend()
    m = M.VgfMethod(backend=fake)
    r = R.run_episode(city, ep, m)
    assert r.outcome == "success", r.reason
    assert m.fuser.params.window == WindowSpec(20, 2.0) and m.fuser.map.res == 1.0
    assert fake.calls[0]["height_map"].shape == (1, 1, 20, 20)
    assert max(c["height_map"].max() for c in fake.calls) == ep.true_map.max()  # the wall, seen
    # the moments wrote whole footprints: 48% of the 1 m map (7,376 cells), as on the 2 m map (47%);
    # one 1 m cell per window cell would have reached a quarter of it
    assert np.count_nonzero(m.fuser.map.count) > 0.4 * m.fuser.map.count.size
    assert np.mean(np.abs(m.belief - ep.true_map) > 0.5) < 0.03


def test_an_episode_on_a_map_the_window_is_not_cut_from_is_refused():
    city, ep2 = wall_episode(prior_kind="true")
    ep = _at_res(ep2, 8)  # 0.25 m (the indoor maps): under the supported 0.5-5 m
    m = M.VgfMethod(backend=IdentityBackend())
    r = R.run_episode(city, ep, m)
    assert r.outcome == "skipped" and r.moments == 0 and r.frames == 0
    assert "vgf_rgb" in r.reason and "0.25" in r.reason and "0.5-5 m" in r.reason
    with pytest.raises(ValueError, match=r"0\.5-5 m"):
        m.reset(ep)


def test_an_episode_prior_scaled_to_the_city_adds_no_towers_above_it():
    city = simcity.generate("sprawl_blocks", 9001, size_m=256.0)
    true = city.height_map()
    paper = E.make_episode(city, 5, 20.0, dist_m=(60.0, 80.0))
    scaled = E.make_episode(city, 5, 20.0, dist_m=(60.0, 80.0), disturb_scale="city")
    assert abs(scaled.prior_share - 0.3) < 0.05 and abs(paper.prior_share - 0.3) < 0.05
    assert scaled.prior.max() <= true.max() + 1e-3 < paper.prior.max()
